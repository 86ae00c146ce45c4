# The training stages of scripts/chain_release.sh and scripts/finetune_points.sh (sourced, after `cd` to
# the project root and setting OUT): the base pair recipe SMALL, the recipes WIDE and NARROW, and stage().
# TAIL (default empty) is appended to every stage's command.
P=.venv/bin/pointdifformer
CFG=config/train_global_hdl64.yaml
SMALL=(--val-passes 5 --threads 2 --no-progress --set 'data.gaps=[1,2]'
  --set 'data.motion={ratio: 1.0, max_translation: 2.0, z: 0.2, yaw_deg: 5.0, roll_pitch_deg: 2.0, forward_prob: 0.0, forward_cone_deg: 30.0}'
  --set data.reverse_prob=0.5 --set data.pair_yaw_prob=0.5 --set data.src_offset_prob=0.5
  --set train.checkpoint_every=250 --set data.cache_workers=2)
TAIL=()
YAW='data.single_scan={ratio: 0.5, translation: [1.0, 2.0, 0.5], roll_deg: [0.0, 5.0], pitch_deg: [0.0, 5.0], yaw_deg: [0.0, 45.0]}'
NOMOTION='data.motion={ratio: 0.0, max_translation: 2.0, z: 0.2, yaw_deg: 5.0, roll_pitch_deg: 2.0, forward_prob: 0.0, forward_cone_deg: 30.0}'
WIDE=(--set "$YAW" --set 'data.gaps=[1,2,3,5,8]' --set data.src_offset_yaw_deg=20.0 --set "$NOMOTION")
NARROW=(--set "${YAW/ratio: 0.5/ratio: 0.25}" --set "$NOMOTION")
# stage RUN FROM ARGS...: train OUT/RUN from FROM (a .pt2 or a run's name) unless it has finished;
# an unfinished one continues from its last checkpoint (--resume, bit for bit)
stage() {
  local run=$1 from=$2
  shift 2
  [ -f "$OUT/$run/summary.json" ] && return 0
  [ -f "$from" ] || from="$OUT/$from/checkpoints/last.pt"
  local start=(--init "$from")
  [ -f "$OUT/$run/checkpoints/last.pt" ] && start=(--resume "$OUT/$run/checkpoints/last.pt")
  "$P" train --config $CFG --out "$OUT/$run" "${start[@]}" "${SMALL[@]}" "$@" "${TAIL[@]}"
}
