#!/usr/bin/env bash
# The core issue's figures: `carpe run` on PETS09-S2L1 for the three people who leave and come back,
# each picked at first appearance, scored against the ground truth, CARPE-ID and "MOT only" of the same run.
set -euo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
DATA=${CARPE_DATA:-../shared/data}
OUT=${OUT:-out/pets_targets}
mkdir -p "$OUT"
for spec in "box:633,242,42,81@0 1,19" "box:715,283,37,112@16 3,11" "box:499,158,31,75@0 5,9"; do
  set -- $spec
  name=${2/,/+}
  echo "== PETS09-S2L1, gt ids $2, --target $1"
  carpe run "$DATA/pets09-s2l1/vtest.avi" --target "$1" --quiet \
    --decisions "$OUT/$name.jsonl" --baseline-decisions "$OUT/$name.mot_only.jsonl" \
    --gt "$DATA/pets09-s2l1/gt/gt.txt" --target-ids "$2"
done
