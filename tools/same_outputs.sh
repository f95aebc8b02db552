#!/bin/sh
# Whether a refactoring changed results: the smoke sweep (params/smoke.yaml, `ablate`) and the smoke study
# (params/smoke_study.yaml) on the smoke dataset, run by the code of revision BASE and by the work tree, each into a
# results folder of its own; the sweep's metrics.csv and the study's claims.csv, pooled.csv and by_kind.csv compared
# byte for byte (a difference: its largest numeric size). ~15 min on 2 cores.
#     sh tools/same_outputs.sh BASE [SMOKE_DATA]
set -e
BASE=${1:?usage: sh tools/same_outputs.sh BASE [SMOKE_DATA]}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PY="$ROOT/.venv/bin/python"
OUT=${TMPDIR:-/tmp}/madri_same_outputs
DATA=${2:-$OUT/smoke}
rm -rf "$OUT/base" "$OUT/new" "$OUT/tree" "$OUT/base.log" "$OUT/new.log"
mkdir -p "$OUT"
test -f "$DATA/manifest.csv" || "$PY" -m madri_core simulate --profile smoke --out "$DATA" --quiet
git -C "$ROOT" worktree add -f --detach "$OUT/tree" "$BASE" >/dev/null
trap 'git -C "$ROOT" worktree remove --force "$OUT/tree"' EXIT
for side in base new; do
  code=$ROOT; [ "$side" = base ] && code=$OUT/tree
  (cd "$code" && export MADRI_RESULTS="$OUT/$side" PYTHONPATH="$code" &&
    "$PY" -m madri_core ablate --params params/smoke.yaml --data "$DATA" >"$OUT/$side.log" 2>&1 &&
    "$PY" -m madri_core study --params params/smoke_study.yaml --data "$DATA" --quiet >>"$OUT/$side.log" 2>&1) ||
    { echo "the $side run failed: $OUT/$side.log"; exit 2; }
done
status=0
for f in smoke/metrics.csv smoke_study/claims.csv smoke_study/pooled.csv smoke_study/by_kind.csv; do
  if cmp -s "$OUT/base/$f" "$OUT/new/$f"; then echo "identical: $f"; continue; fi
  status=1
  "$PY" -c "import sys, pandas as pd; a, b = (pd.read_csv(x) for x in sys.argv[1:3]); n = a.select_dtypes('number').columns
print(f'DIFFERENT: {sys.argv[3]}: same shape {a.shape == b.shape}, largest numeric difference '
      f'{float((a[n] - b[n]).abs().max().max()) if a.shape == b.shape else float(\"nan\"):.3g}')" \
    "$OUT/base/$f" "$OUT/new/$f" "$f"
done
exit $status
