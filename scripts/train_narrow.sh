#!/usr/bin/env bash
# A narrower PointDifformer trained from scratch with the shipped model's recipe (MODEL_CARD.md, "A narrower
# network"): feature_dim 128 (d), d_model 256 (2d), FFN 256, DGCNN widths 64/64/128/128, about a quarter of
# the attention's FLOPs of the paper's widths. config/train_release.yaml for 4000 steps, then 6000 more with
# offset sources, its best checkpoint exported, then scripts/chain_release.sh's runs with the same widths.
# Resumable: run it again and finished stages are skipped, an unfinished one resumes from its last.pt
# (bit for bit). THREADS (default 2): torch threads and cache workers.
#
#   scripts/train_narrow.sh runs/narrow    # ~2.5 h on 2 cores, then runs/narrow/chain/pointdifformer.pt2
set -euo pipefail
if [ $# -ne 1 ]; then
  echo "usage: $0 OUT_DIR" >&2
  exit 2
fi
OUT=$(realpath -m "$1")
THREADS=${THREADS:-2}
cd "$(dirname "$0")/.."
P=.venv/bin/pointdifformer
WIDTHS=(--set model.feature_dim=128 --set model.d_model=256 --set model.ffn_hidden=256 --set 'model.dgcnn_dims=[64,64,128,128]')
COMMON=(--threads "$THREADS" --no-progress --set data.cache_workers="$THREADS" --cache "$OUT/cache_release")
run() {  # run NAME ARGS...
  local name=$1
  shift
  [ -f "$OUT/$name/summary.json" ] && return 0
  local start=()
  [ -f "$OUT/$name/checkpoints/last.pt" ] && start=(--resume "$OUT/$name/checkpoints/last.pt")
  "$P" train --config config/train_release.yaml --out "$OUT/$name" "${start[@]}" "${COMMON[@]}" "${WIDTHS[@]}" "$@"
}
run stage1 --stop-after 4000
first=()
[ -f "$OUT/stage2/checkpoints/last.pt" ] || [ -f "$OUT/stage2/summary.json" ] || first=(--init "$OUT/stage1/checkpoints/last.pt")
run stage2 "${first[@]}" --set data.src_offset_prob=0.5 --set train.max_steps=6000 --set train.schedule.warmup_steps=100
[ -f "$OUT/previous.pt2" ] || "$P" export --checkpoint "$OUT/stage2/checkpoints/best.pt" --out "$OUT/previous.pt2"
scripts/chain_release.sh "$OUT/previous.pt2" "$OUT/chain" "${WIDTHS[@]}"
