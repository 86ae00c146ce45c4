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
P=.venv/bin/pointdifformer
CFG=config/train_global_hdl64.yaml
INIT=pointdifformer_ros/models/pointdifformer.pt2
SMALL=(--val-passes 5 --threads 2 --no-progress --set "preprocess.num_points=$N" --set 'data.gaps=[1,2]'
  --set 'data.motion={ratio: 1.0, max_translation: 2.0, z: 0.2, yaw_deg: 5.0, roll_pitch_deg: 2.0, forward_prob: 0.0, forward_cone_deg: 30.0}'
  --set data.reverse_prob=0.5 --set data.pair_yaw_prob=0.5 --set data.src_offset_prob=0.5
  --set train.checkpoint_every=250 --set data.cache_workers=2 --cache "$OUT/cache")
YAW='data.single_scan={ratio: 0.5, translation: [1.0, 2.0, 0.5], roll_deg: [0.0, 5.0], pitch_deg: [0.0, 5.0], yaw_deg: [0.0, 45.0]}'
NOMOTION='data.motion={ratio: 0.0, max_translation: 2.0, z: 0.2, yaw_deg: 5.0, roll_pitch_deg: 2.0, forward_prob: 0.0, forward_cone_deg: 30.0}'
WIDE=(--set "$YAW" --set 'data.gaps=[1,2,3,5,8]' --set data.src_offset_yaw_deg=20.0 --set "$NOMOTION")
NARROW=(--set "${YAW/ratio: 0.5/ratio: 0.25}" --set "$NOMOTION")
stage() {
  local run=$1 from=$2
  shift 2
  [ -f "$OUT/$run/summary.json" ] && return 0
  [ -f "$from" ] || from="$OUT/$from/checkpoints/last.pt"
  local start=(--init "$from")
  [ -f "$OUT/$run/checkpoints/last.pt" ] && start=(--resume "$OUT/$run/checkpoints/last.pt")
  "$P" train --config $CFG --out "$OUT/$run" "${start[@]}" "${SMALL[@]}" "$@"
}
stage A "$INIT" "${WIDE[@]}" --steps 5000 --set train.val_every=1250
stage B A --steps 1000 --set train.val_every=500 "${NARROW[@]}" --set train.lr=3.0e-5 --set train.schedule.min_lr=3.0e-6
echo "validations: $OUT/A/val $OUT/B/val"
