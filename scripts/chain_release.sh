#!/usr/bin/env bash
# The retraining chain of MODEL_CARD.md as one command: from a warm start (the shipped model), runs 9-13
# and the first 250 steps of run 15 on config/train_global_hdl64.yaml, each warm-started from the last
# checkpoint of the one before, then the export. Resumable: run it again after an interruption and a
# finished run is skipped, an unfinished one continues from its last checkpoint (--resume, bit for bit).
#
#   OMP_NUM_THREADS=2 scripts/chain_release.sh pointdifformer_ros/models/pointdifformer.pt2 runs/chain   # ~2 h on 2 cores
#
# Arguments after OUT_DIR go to every run's `pointdifformer train` (scripts/train_narrow.sh passes a
# narrower network's widths this way).
#
# Validation runs once per run, at its last step, with one model pass (five: --val-passes 5 in TAIL);
# it does not touch the training stream, so the weights do not depend on it.
set -euo pipefail
if [ $# -lt 2 ] || [ ! -f "$1" ]; then
  echo "usage: $0 WARM_START.pt2 OUT_DIR [TRAIN ARGS...]" >&2
  exit 2
fi
INIT=$(realpath "$1")
OUT=$(realpath -m "$2")
cd "$(dirname "$0")/.."
source scripts/train_stages.sh
TAIL=(--val-passes 1 --cache "$OUT/cache" "${@:3}")
stage RUN9 "$INIT" --steps 3000 --set train.val_every=3000
stage RUN10 RUN9 --steps 2500 --set train.val_every=2500 --set "$YAW"
stage RUN11 RUN10 --steps 1500 --set train.val_every=1500 "${NARROW[@]}"
stage RUN12 RUN11 --steps 1500 --set train.val_every=1500 "${NARROW[@]}"
stage RUN13 RUN12 "${WIDE[@]}" --steps 3000 --set train.val_every=3000
stage RUN15 RUN13 --steps 500 --set train.val_every=250 "${NARROW[@]}" \
  --set train.lr=3.0e-5 --set train.schedule.min_lr=3.0e-6 --stop-after 250
"$P" export --checkpoint "$OUT/RUN15/checkpoints/last.pt" --out "$OUT/pointdifformer.pt2"
echo "exported $OUT/pointdifformer.pt2"
