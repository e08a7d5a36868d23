#!/usr/bin/env bash
# Rank the snapshots of a training run (RUN_DIR/snapshots/step_N.safetensors, written every
# training.snapshot_every steps) by registration recall on a 96-pair synthetic selection set whose seeds
# (600 000+) are used neither by training (0..steps), validation (500 000+) nor the test sets (>= 1 000 000). The
# run's own 8 validation pairs are too few to choose a checkpoint; this set is the choice, the test sets of
# tools/evaluate_weights.sh are the report.
#
#   tools/select_checkpoint.sh indoor|outdoor RUN_DIR [MIN_STEP] [REFINE]
#
# REFINE (preset | none | kiss_icp | open3d, default preset: the preset's refinement.method) is FLAT's ICP
# refinement. Prints one line per snapshot (step, IR, FMR, RR) and the best (ties go to the later, longer-trained
# one); results in RUN_DIR/selection96_REFINE/, or RUN_DIR/selection96/ for none.
set -euo pipefail
cd "$(dirname "$0")/.."
usage="usage: tools/select_checkpoint.sh indoor|outdoor RUN_DIR [MIN_STEP] [REFINE]"
preset=${1:?$usage}
run=${2:?$usage}
min_step=${3:-0}
refine=${4:-preset}
refine_args=()
[ "$refine" = preset ] || refine_args=(--refine "$refine")
cli=.venv/bin/flat-ros
[ -x "$cli" ] || { echo "run 'make setup' first (no $cli)" >&2; exit 2; }
out=$run/selection96
[ "$refine" = none ] || out=${out}_$refine
case "$preset" in
    outdoor) set_args=(--kind outdoor --min-separation 10 --max-separation 15 --overlap 0.1 0.95) ;;
    indoor) set_args=(--kind indoor --overlap 0.1 0.9) ;;
    *) echo "preset must be indoor or outdoor, got '$preset'" >&2; exit 2 ;;
esac
mkdir -p "$out"
if [ ! -f "$out/set/pairs.json" ]; then
    "$cli" simulate "$out/set" --pairs 96 --seed 600000 "${set_args[@]}" > "$out/set.log" 2>&1 \
        || { tail -5 "$out/set.log" >&2; exit 1; }
fi

best="" best_recall=-1
for weights in $(ls "$run"/snapshots/step_*.safetensors | sort -V); do
    step=$(basename "$weights" .safetensors); step=${step#step_}
    [ "$step" -ge "$min_step" ] || continue
    [ -f "$out/step_$step.json" ] || "$cli" benchmark "$out/set" --preset "$preset" --weights "$weights" \
        "${refine_args[@]}" --out "$out/step_$step.json" > "$out/step_$step.md" 2> "$out/step_$step.log"
    # the summary row of FLAT: | flat | pairs | IR | FMR | RR | ...
    row=$(grep -m1 -E '^\| flat \| [0-9]+ \|' "$out/step_$step.md")
    recall=$(echo "$row" | awk -F'|' '{gsub(/ /, "", $6); print $6}')
    echo "step $step: IR $(echo "$row" | awk -F'|' '{print $4}')% FMR $(echo "$row" | awk -F'|' '{print $5}')% RR $recall%"
    if awk -v a="$recall" -v b="$best_recall" 'BEGIN {exit !(a >= b)}'; then best=$weights best_recall=$recall; fi
done
[ -n "$best" ] || { echo "no snapshot at or after step $min_step in $run/snapshots" >&2; exit 1; }
echo "best: $best (RR $best_recall % on the selection set)"
