#!/bin/sh
# Does operator enrolment help a bundle on people it never saw? Development data only: the calibration dataset
# (`simulate --profile calibration_unseen`) split by people into two groups; a bundle of MODEL exported with each
# group's recordings as its calibration data, then `monitor-eval --enrol N` on the development recordings
# (`simulate --profile dev_people`) of the other group's people: false alarms and detection with and without
# enrolment on the same recordings. ~15 min on 2 cores.
#     sh tools/enrolment_folds.sh [MODEL] [N] [CALIBRATION_DATA] [DEV_DATA]
set -e
MODEL=${1:-phase_mass}
N=${2:-3}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PY="$ROOT/.venv/bin/python"
CAL=$(cd "${3:-$ROOT/data/sim_calibration_unseen_seed0}" && pwd)
DEV=${4:-$ROOT/data/sim_dev_people_seed0}
OUT=${TMPDIR:-/tmp}/madri_enrolment_folds
mkdir -p "$OUT"
for fold in "P7 P8:P9 P10" "P9 P10:P7 P8"; do
  group=${fold%%:*}; others=${fold#*:}; name=$(echo "$group" | tr -d ' ')
  part="$OUT/calibration_$name"  # the group's recordings: the episodes linked, the manifest filtered
  rm -rf "$part" && mkdir -p "$part"
  ln -s "$CAL/episodes" "$part/episodes" && cp "$CAL/dataset.json" "$part/"
  "$PY" -c "import sys, pandas as pd; m = pd.read_csv(sys.argv[1], keep_default_na=False, dtype=str); \
m[m.participant.isin(sys.argv[3:])].to_csv(sys.argv[2], index=False)" "$CAL/manifest.csv" "$part/manifest.csv" $group
  MADRI_ALLOW_PATHS_OUTSIDE_DATA=1 "$PY" -m madri_core export --params params/default.yaml --data "$ROOT/data/sim_default_seed0" \
    --model "$MODEL" --calibration-data "$part" --target-fa-per-min 0.02 --out "$OUT/bundle_$name"
  "$PY" -m madri_core monitor-eval --bundle "$OUT/bundle_$name" --data "$DEV" --participants $others --enrol "$N" \
    --out "$OUT/eval_$name" --quiet
done
