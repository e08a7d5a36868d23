#!/usr/bin/env bash
# Run flat_registration_node without `launch` (only rclpy needed): the shipped parameter file, the inputs
# remapped, and any further ROS arguments passed on.
#
#   launch_scripts/run_node.sh [--source TOPIC] [--target TOPIC] [--namespace NS] [--sim-time] [ROS_ARGS...]
#   e.g. launch_scripts/run_node.sh --source /points -p mode:=sequential -p refinement:=kiss_icp
#
# Environment: FLAT_NODE_PARAMS (parameter file, default config/flat_node.yaml next to this script's folder),
# FLAT_NODE_EXE (the executable, default the one on PATH, else the repository's .venv).
# The executable applies the shipped Fast DDS profile (config/fastdds.xml, docs/dds.md) unless
# FASTRTPS_DEFAULT_PROFILES_FILE or FASTDDS_DEFAULT_PROFILES_FILE is set (empty: Fast DDS's own defaults).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
params="${FLAT_NODE_PARAMS:-$here/../config/flat_node.yaml}"
exe="${FLAT_NODE_EXE:-$(command -v flat_registration_node || echo "$here/../.venv/bin/flat_registration_node")}"
source_topic=/points
target_topic=/submap
extra=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --source) source_topic="$2"; shift 2 ;;
    --target) target_topic="$2"; shift 2 ;;
    --namespace) extra+=(-r "__ns:=$2"); shift 2 ;;
    --sim-time) extra+=(-p use_sim_time:=true); shift ;;
    -h|--help) sed -n '2,11p' "${BASH_SOURCE[0]}" | cut -c3-; exit 0 ;;
    *) extra+=("$1"); shift ;;
  esac
done
exec "$exe" --ros-args --params-file "$params" -r "~/source:=$source_topic" -r "~/target:=$target_topic" \
  ${extra[@]+"${extra[@]}"}
