#!/usr/bin/env bash
# Run the ROS tests N times and report each run's result, with core dumps on and Python's
# faulthandler in every node: a node that crashes at its stop fails its test
# (stopped_cleanly) and leaves its traceback in its log and a core in the run's folder.
# docs/benchmarks.md ("A lean executor") counts the lean-executor stops this made.
#
#   bench/ros_stop_loop.sh [N] [OUT_DIR]       (in the ROS environment: scripts/ros_env.sh)
#   CRAFT_ROS_EXECUTOR=lean bench/ros_stop_loop.sh 4     every node on lean
set -u
N=${1:-3}
OUT=${2:-runs/ros_stop_loop}
REPO=$(cd "$(dirname "$0")/.." && pwd)
ulimit -c unlimited
export PYTHONFAULTHANDLER=1
mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
failed=0
for i in $(seq 1 "$N"); do
  d="$OUT/run_$i"; rm -rf "$d"; mkdir -p "$d"
  # From the run's folder, so that a node's core lands there.
  (cd "$d" && python -m pytest -q -p no:cacheprovider --rootdir "$REPO" \
     -c "$REPO/pyproject.toml" --basetemp="$d/tmp" "$REPO"/tests/test_ros_*.py \
     > "$d/pytest.log" 2>&1)
  rc=$?
  lean=$(grep -rh "executor: lean" "$d/tmp" --include=*.log 2>/dev/null | wc -l)
  echo "run $i: exit $rc, $lean nodes on lean, $(tail -1 "$d/pytest.log")"
  grep -rl -E "Segmentation fault|Fatal Python error" "$d/tmp" --include=*.log 2>/dev/null
  [ "$rc" -eq 0 ] || failed=$((failed + 1))
done
echo "$failed of $N runs failed"
[ "$failed" -eq 0 ]
