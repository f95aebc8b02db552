#!/bin/sh
# Whether a refactoring changed results: the smoke study (params/smoke_study.yaml) on the smoke dataset, run by the
# code of revision BASE and by the work tree, each into a results folder of its own; its claims.csv, pooled.csv and
# by_kind.csv compared byte for byte. ~10 min on 2 cores.
#     sh tools/same_outputs.sh BASE [SMOKE_DATA]
set -e
BASE=${1:?usage: sh tools/same_outputs.sh BASE [SMOKE_DATA]}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PY="$ROOT/.venv/bin/python"
OUT=${TMPDIR:-/tmp}/madri_same_outputs
DATA=${2:-$OUT/smoke}
rm -rf "$OUT/base" "$OUT/new" "$OUT/tree"
mkdir -p "$OUT"
test -f "$DATA/manifest.csv" || "$PY" -m madri_core simulate --profile smoke --out "$DATA" --quiet
git -C "$ROOT" worktree add -f --detach "$OUT/tree" "$BASE" >/dev/null
trap 'git -C "$ROOT" worktree remove --force "$OUT/tree"' EXIT
for side in base new; do
  code=$ROOT; [ "$side" = base ] && code=$OUT/tree
  (cd "$code" && MADRI_RESULTS="$OUT/$side" PYTHONPATH="$code" \
    "$PY" -m madri_core study --params params/smoke_study.yaml --data "$DATA" --quiet >"$OUT/$side.log" 2>&1)
done
status=0
for f in claims.csv pooled.csv by_kind.csv; do
  if cmp -s "$OUT/base/smoke_study/$f" "$OUT/new/smoke_study/$f"; then echo "identical: $f"; else echo "DIFFERENT: $f"; status=1; fi
done
exit $status
