#!/usr/bin/env bash
# Score a weights file the way the model cards report it: FLAT next to FPFH + RANSAC and ICP from identity (one
# `flat-ros benchmark --baselines` run per set) on fixed synthetic test sets, whose seeds are never used in
# training (training uses seeds 0..steps, validation 500 000+, checkpoint selection 600 000+), on the real
# pairs of ../shared/data/real of the preset's kind and, outdoors, on the 58 real LiDAR validation pairs of
# ../shared/data/real_lidar/val_pairs, also with the heading search off (`--time-budget 0`: the first estimate);
# the real sets are skipped when ../shared is absent.
#
#   tools/evaluate_weights.sh indoor|outdoor [WEIGHTS] [OUT_DIR] [REFINE]
#
# outdoor sets: "kitti" (the KITTI protocol: scans 10-15 m apart, 96 pairs, seeds 1 300 000+), "kitti_b" (the
# same protocol, seeds 1 400 000+: scored only after the heading search's settings were fixed) and "wide"
# (10-60 m apart, overlap 10-90 %, 24 pairs, seeds 1 200 000+, much harder than KITTI).
# indoor sets: "match" (overlap 30-90 %, 96 pairs, seeds 1 000 000+) and "lomatch" (10-30 %, 96 pairs, seeds
# 1 100 000+). Indoors also the rotation benchmark (`--rotations`: each source turned by random rotations,
# recall by rotation angle): the real pairs with 4 rotations each, the first 48 "match" pairs with 1. The sets the targets are read on hold 96 pairs, so that one failure moves the recall by 1 %.
# REFINE (preset | none | kiss_icp | open3d, default preset: the preset's refinement.method) is FLAT's ICP
# refinement (`flat-ros benchmark --refine`).
# Writes OUT_DIR/SET.md (the summary) and OUT_DIR/SET.json (one object per pair and method); the sets are cached
# in OUT_DIR/sets.
set -euo pipefail
cd "$(dirname "$0")/.."
preset=${1:?usage: tools/evaluate_weights.sh indoor|outdoor [WEIGHTS] [OUT_DIR] [REFINE]}
weights=${2:-flat_ros/weights/$preset.safetensors}
out=${3:-out/eval_$preset}
refine=${4:-preset}
refine_args=()
[ "$refine" = preset ] || refine_args=(--refine "$refine")
cli=.venv/bin/flat-ros
case "$preset" in
    indoor|outdoor) ;;
    *) echo "preset must be indoor or outdoor, got '$preset'" >&2; exit 2 ;;
esac
[ -x "$cli" ] || { echo "run 'make setup' first (no $cli)" >&2; exit 2; }
mkdir -p "$out/sets"

simulate() {  # simulate NAME ARGS...: a cached synthetic set (its progress and messages in sets/NAME.log)
    [ -f "$out/sets/$1/pairs.json" ] && return
    "$cli" simulate "$out/sets/$1" "${@:2}" > "$out/sets/$1.log" 2>&1 || { tail -5 "$out/sets/$1.log" >&2; exit 1; }
}

case "$preset" in
    outdoor)
        simulate kitti --kind outdoor --pairs 96 --seed 1300000 --min-separation 10 --max-separation 15 \
            --overlap 0.1 0.95
        simulate kitti_b --kind outdoor --pairs 96 --seed 1400000 --min-separation 10 --max-separation 15 \
            --overlap 0.1 0.95
        simulate wide --kind outdoor --pairs 24 --seed 1200000 --min-separation 10
        sets=(kitti kitti_b wide) ;;
    indoor)
        simulate match --kind indoor --pairs 96 --seed 1000000 --overlap 0.3 0.9
        simulate lomatch --kind indoor --pairs 96 --seed 1100000 --overlap 0.1 0.3
        sets=(match lomatch) ;;
esac

real=../shared/data/real
if [ -f "$real/pairs.json" ]; then
    # the real pairs of this preset's kind, with absolute cloud paths so the list can live in OUT_DIR
    .venv/bin/python - "$real" "$preset" "$out/sets/real" <<'PY'
import json, sys
from pathlib import Path
real, preset, dest = Path(sys.argv[1]).resolve(), sys.argv[2], Path(sys.argv[3])
pairs = [p for p in json.loads((real / "pairs.json").read_text())
         if p["category"].startswith("indoor") == (preset == "indoor")]
for pair in pairs:
    pair["source"], pair["target"] = str(real / pair["source"]), str(real / pair["target"])
dest.mkdir(parents=True, exist_ok=True)
(dest / "pairs.json").write_text(json.dumps(pairs, indent=1))
PY
    sets+=(real)
else
    echo "no $real/pairs.json: real pairs skipped" >&2
fi

val=../shared/data/real_lidar/val_pairs
if [ "$preset" = outdoor ] && [ -f "$val/pairs.json" ]; then
    rm -f "$out/sets/real_lidar_val"
    ln -s "$(cd "$val" && pwd)" "$out/sets/real_lidar_val"
    sets+=(real_lidar_val)
    "$cli" benchmark "$val" --preset "$preset" --weights "$weights" "${refine_args[@]}" --time-budget 0 \
        --out "$out/real_lidar_val_no_search.json" > "$out/real_lidar_val_no_search.md"
    echo "== real_lidar_val, heading search off ($out/real_lidar_val_no_search.md)"
    grep -E '^\| flat \|' "$out/real_lidar_val_no_search.md" | head -1
fi

for set in "${sets[@]}"; do
    "$cli" benchmark "$out/sets/$set" --preset "$preset" --weights "$weights" "${refine_args[@]}" --baselines \
        --out "$out/$set.json" > "$out/$set.md"
    echo "== $set ($out/$set.md)"
    grep -E '^\| (flat|fpfh_ransac|kiss_matcher|icp) \|' "$out/$set.md" | head -4
done

if [ "$preset" = indoor ]; then   # rotation robustness: sources turned by random rotations (recall by angle)
    rotated=("match 1 --limit 48")
    [ -d "$out/sets/real" ] && rotated=("real 4" "${rotated[@]}")
    for spec in "${rotated[@]}"; do
        read -r set count limit <<< "$spec"
        "$cli" benchmark "$out/sets/$set" --preset "$preset" --weights "$weights" "${refine_args[@]}" --baselines \
            --rotations "$count" $limit --out "$out/${set}_rotated.json" > "$out/${set}_rotated.md"
        echo "== $set, $count random rotations per pair ($out/${set}_rotated.md)"
    done
fi
