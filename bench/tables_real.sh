#!/usr/bin/env bash
# The paper's Tables 3, 2 and 1 at a budget above --quick, from the stage-1 quality runs.
#
# Stage 1 (M0, M1, M2, the ego-status MLP; 25 epochs on synthetic:60:0 + 6 real nuScenes-mini
# scenes, validation synthetic:6:5000) comes from bench/quality_stage1.py, which is run first
# when OUT/quality has no finished runs (about 23 min on one thread of the shared 2-core machine).
# Then `cordriver experiment` trains every stage-2 run from that M2 (the 8 hard Table III rows and
# the smoothed rows 1s, 7s) and evaluates on the held-out real scenes 0553 and 1077 plus
# synthetic:12:10000, the same test scenes as the quality table.
#
# Usage: bash bench/tables_real.sh [OUT] [STAGE2_EPOCHS]     (default out/real, 3)
set -euo pipefail
OUT=${1:-out/real}
EPOCHS=${2:-3}
D=${CORDRIVER_DATA_DIR:?set CORDRIVER_DATA_DIR to the shared data folder}/nuscenes-mini-scenarionet
Q=$OUT/quality
if [ ! -f "$Q/planner-M2/train.json" ]; then
  python "$(dirname "$0")/quality_stage1.py" -o "$Q" --epochs 25 --threads 1
fi
ckpt() {  # the best checkpoint of a quality run (as quality_stage1.py evaluates it)
  python -c "import json, sys; r = json.load(open(sys.argv[1]))['result']; print(r['best_checkpoint'] or r['last_checkpoint'])" "$Q/$1/train.json"
}
TRAIN=(synthetic:60:0)
TEST=()
for f in "$D"/*.pkl; do
  case "$f" in
    *scene-0553* | *scene-1077*) TEST+=("$f") ;;
    *) TRAIN+=("$f") ;;
  esac
done
TEST+=(synthetic:12:10000)
CK=(--stage1-checkpoint "M0=$(ckpt planner-M0)" --stage1-checkpoint "M1=$(ckpt planner-M1)"
  --stage1-checkpoint "M2=$(ckpt planner-M2)" --stage1-checkpoint "ego-mlp=$(ckpt ego-status-MLP)")
for t in table3 table2 table1; do
  echo "== $t start $(date -u +%T), load $(cut -d' ' -f1-3 /proc/loadavg)"
  cordriver experiment "$t" --data "${TRAIN[@]}" --val-data synthetic:6:5000 --test-data "${TEST[@]}" \
    "${CK[@]}" --stage2-epochs "$EPOCHS" --threads 1 -o "$OUT"
  echo "== $t end $(date -u +%T), load $(cut -d' ' -f1-3 /proc/loadavg)"
done
