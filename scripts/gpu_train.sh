#!/usr/bin/env bash
# One-command GPU run of config/train_global.yaml (about 10 minutes on one H100-class GPU), warm-started
# from the shipped model, bf16 autocast (train.amp=bf16: the attention blocks and feature flow, as in the
# exported bfloat16 programs), then exported:
#   scripts/gpu_train.sh [RUN_DIR]          # default runs/gpu_global; env: PY, BATCH, TRAIN_S, WORKERS,
#                                           # CONFIG, DEVICE (cpu: a dry run of the plumbing on a tiny config)
# 1. builds the data cache on every core, 2. times 40 steps, 3. sizes max_steps to TRAIN_S seconds of
# training at the measured speed (the cosine schedule then ends on time), 4. trains with a checkpoint and
# a validation every fifth of the run, 5. exports RUN_DIR/checkpoints/best.pt to RUN_DIR/global.pt2.
# Interrupted? Re-run step 4 by hand with --resume RUN_DIR/checkpoints/last.pt (bit-exact continuation).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
RUN=${1:-runs/gpu_global}
BATCH=${BATCH:-8}
TRAIN_S=${TRAIN_S:-420}
WORKERS=${WORKERS:-$(nproc)}
CONFIG=${CONFIG:-config/train_global.yaml}
DEVICE=${DEVICE:-cuda}
INIT=pointdifformer_ros/models/pointdifformer.pt2

train() {
  "$PY" -m pointdifformer_ros.cli train --config "$CONFIG" --device "$DEVICE" --no-progress \
    --cache "$RUN/cache" --batch-size "$BATCH" --workers 4 --set train.amp=bf16 \
    --set data.cache_workers="$WORKERS" "$@"
}

[ "$DEVICE" = cpu ] || "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device')"
train --out "$RUN/prepare" --prepare-only
rm -rf "$RUN/timing"
train --out "$RUN/timing" --init "$INIT" --steps 100000 --stop-after 40 --set train.log_every=10 \
  --set train.val_every=0 --set train.checkpoint_every=0
STEPS=$("$PY" - "$RUN/timing/train_log.csv" "$TRAIN_S" "$BATCH" <<'PY'
import csv, statistics, sys
rows = [r for r in csv.DictReader(open(sys.argv[1])) if r["loss"] and r["pairs_per_s"]]
pairs_per_s = statistics.median(float(r["pairs_per_s"]) for r in rows[1:])  # the first holds warm-up
print(max(100, int(float(sys.argv[2]) * pairs_per_s / int(sys.argv[3])) // 50 * 50))
PY
)
EVERY=$((STEPS / 5))
echo "gpu_train: $STEPS steps of batch $BATCH (~${TRAIN_S} s), checkpoint + validation every $EVERY"
train --out "$RUN" --init "$INIT" --steps "$STEPS" --set train.checkpoint_every="$EVERY" \
  --set train.val_every="$EVERY" --set train.log_every=50 --set train.schedule.warmup_steps=$((STEPS / 20))
"$PY" -m pointdifformer_ros.cli export --checkpoint "$RUN/checkpoints/best.pt" --out "$RUN/global.pt2"
echo "gpu_train: model $RUN/global.pt2; learning curve $RUN/train_log.csv, validation $RUN/val/"
