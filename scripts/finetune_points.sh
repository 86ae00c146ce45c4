#!/usr/bin/env bash
# Fine-tune the shipped weights at N points per scan (fewer points: fewer FLOPs), on the recipes of
# scripts/chain_release.sh, validated on config/train_global.yaml's held-out pairs after five passes:
# stage A (run 13's wide pairs, 5000 steps, lr 1e-4 cosine, validated every 1250), then stage B (run 15's
# narrow pairs, 1000 steps at lr 3e-5, validated every 500). Resumable like chain_release.sh.
#
#   OMP_NUM_THREADS=2 scripts/finetune_points.sh 256 runs/n256     # ~35 min on 2 cores with validations
#
# Per-sensor shares: OUT/A/val/step_*.json and OUT/B/val/step_*.json (per_source, rr_5deg_1m).
set -euo pipefail
if [ $# -ne 2 ] || ! [[ $1 =~ ^[0-9]+$ ]]; then
  echo "usage: $0 NUM_POINTS OUT_DIR" >&2
  exit 2
fi
N=$1
OUT=$(realpath -m "$2")
cd "$(dirname "$0")/.."
INIT=pointdifformer_ros/models/pointdifformer.pt2
source scripts/train_stages.sh
TAIL=(--set "preprocess.num_points=$N" --cache "$OUT/cache")
stage A "$INIT" "${WIDE[@]}" --steps 5000 --set train.val_every=1250
stage B A --steps 1000 --set train.val_every=500 "${NARROW[@]}" --set train.lr=3.0e-5 --set train.schedule.min_lr=3.0e-6
echo "validations: $OUT/A/val $OUT/B/val"
