#!/usr/bin/env bash
# Live throughput: the node with the package's parameter file beside `pointdifformer play BAG --rate 1`
# on the same machine; prints how many of the bag's scans the node published (and its /diagnostics
# counters) and the end-point error against the bag's ground truth. Extra arguments go to the node
# (e.g. -p model_schedule:=every_scan). Usage: scripts/live_rate.sh BAG SECONDS [-p name:=value ...]
set -euo pipefail
cd "$(dirname "$0")/.."
bag=$1 seconds=$2
shift 2
out=$(mktemp -d)
trap 'kill "$node" 2>/dev/null || true; wait 2>/dev/null || true; rm -rf "$out"' EXIT
.venv/bin/odometry_node --ros-args --params-file config/pointdifformer.yaml -r points:=/points \
    -p qos_reliability:=reliable "$@" > "$out/node.log" 2>&1 &
node=$!
sleep 8  # the node and its model process up
.venv/bin/python scripts/live_scans.py record "$seconds" "$out/run.tum" &
recorder=$!
sleep 2
.venv/bin/pointdifformer play "$bag" --rate 1 > /dev/null
wait "$recorder"
.venv/bin/python scripts/live_scans.py error "$bag" "$out/run.tum"
