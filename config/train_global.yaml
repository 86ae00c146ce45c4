# PointDifformer as a global registrar (issue 12): large and abrupt motion, every simulator sensor,
# real scans never seen in training, validation or checkpoint selection.
#
# The CPU release run (2 shared cores, 1 thread; warm-started from the shipped model; resumable):
#   OMP_NUM_THREADS=1 pointdifformer train --config config/train_global.yaml --out /work/train_run \
#       --init pointdifformer_ros/models/pointdifformer.pt2 --threads 1 --no-progress
#   # after an interruption, the same command with --resume /work/train_run/checkpoints/last.pt instead of --init
#   pointdifformer export --checkpoint /work/train_run/checkpoints/best.pt --out global.pt2
# On a GPU (about 10 minutes, bf16 autocast): scripts/gpu_train.sh (see MODEL_CARD.md).
#
# Data: simulated only (pointdifformer simulate), 30 segments x 32 scans along real KITTI / Boreas
# trajectories (their real speeds and turns), each with its own procedural scene (seed), on all six
# sensors: hdl64, alpha128, os1-64, vlp16 (spinning) and avia, mid360 (solid-state, non-repetitive).
# Trajectory KITTI 07 (frames 600-799 are the model card's held-out test), Boreas 2021-09-02 and seeds
# >= 9000 are never used for training. Pairs:
#   - scans (i, i + gap) for gaps 1..15, src = the later scan (motion as driven: not reversed, not
#     re-centred), dropping pairs that move more than 10 m (highway gaps above ~4);
#   - synthetic relative motions (data.motion): |t| <= 10 m in the ground plane (mostly forward), z +-0.5 m,
#     yaw +-45 deg, roll/pitch +-5 deg, between two samplings of one scan; 6 per scan (~40 % of pairs).
# No pair augmentation re-centres the motion on zero (reverse_prob, pair_yaw_prob, src_offset_prob: 0).
# Validation (RUN/val/step_*.json, per source = per sensor): held-out simulated segments, gaps 1, 5, 10, 15
# and one synthetic motion per scan; logged: basin share rr_5deg_1m (<= 1 m and <= 5 deg), tx_bias_cm and
# its split by motion per pair (tx_bias_by_motion_cm). best.pt is the checkpoint with the highest basin share.
seed: 2025

model:
  preset: default            # the shipped model's architecture (needed for --init from it)

preprocess:
  num_points: 512
  voxel_size: 0.3
  min_range: 2.0
  max_range: 80.0

data:
  variants: 3
  gaps: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]
  max_pair_translation: 10.0
  single_scan: {ratio: 0.0}  # the paper's small single-scan transforms: replaced by data.motion
  motion: {ratio: 6.0, max_translation: 10.0, z: 0.5, yaw_deg: 45.0, roll_pitch_deg: 5.0,
           forward_prob: 0.8, forward_cone_deg: 30.0}
  reverse_prob: 0.0
  pair_yaw_prob: 0.0
  src_offset_prob: 0.0
  cache_workers: 1           # the CPU is shared: one process
  train:
    # urban: 16 segments
    - sim: {preset: urban, sensor: hdl64, trajectory: "kitti:00", frames: 32, seed: 1000, starts: [0, 2000]}
    - sim: {preset: urban, sensor: hdl64, trajectory: "kitti:05", frames: 32, seed: 1010, starts: [700, 2400]}
    - sim: {preset: urban, sensor: avia, trajectory: "kitti:00", frames: 32, seed: 1100, starts: [1500, 3500]}
    - sim: {preset: urban, sensor: avia, trajectory: "kitti:09", frames: 32, seed: 1110, starts: [800]}
    - sim: {preset: urban, sensor: mid360, trajectory: "kitti:02", frames: 32, seed: 1200, starts: [900, 2700]}
    - sim: {preset: urban, sensor: mid360, trajectory: "kitti:08", frames: 32, seed: 1210, starts: [3000]}
    - sim: {preset: urban, sensor: os1-64, trajectory: "kitti:08", frames: 32, seed: 1300, starts: [1000, 2000]}
    - sim: {preset: urban, sensor: vlp16, trajectory: "kitti:10", frames: 32, seed: 1400, starts: [0, 600]}
    - sim: {preset: urban, sensor: alpha128, trajectory: "kitti:02", frames: 32, seed: 1500, starts: [0, 4000]}
    # highway (KITTI 01 and 04 are highway drives; Boreas is suburban arterial roads): 7 segments
    - sim: {preset: highway, sensor: hdl64, trajectory: "kitti:01", frames: 32, seed: 2000, starts: [0]}
    - sim: {preset: highway, sensor: hdl64, trajectory: "boreas:boreas-2021-08-05-13-34", frames: 32, seed: 2010,
            starts: [3000]}
    - sim: {preset: highway, sensor: avia, trajectory: "kitti:01", frames: 32, seed: 2100, starts: [700]}
    - sim: {preset: highway, sensor: mid360, trajectory: "boreas:boreas-2021-08-05-13-34", frames: 32, seed: 2200,
            starts: [6000]}
    - sim: {preset: highway, sensor: os1-64, trajectory: "kitti:04", frames: 32, seed: 2300, starts: [0]}
    - sim: {preset: highway, sensor: alpha128, trajectory: "boreas:boreas-2021-08-05-13-34", frames: 32,
            seed: 2400, starts: [9000]}
    - sim: {preset: highway, sensor: vlp16, trajectory: "kitti:01", frames: 32, seed: 2500, starts: [1050]}
    # corridor (long walls, tunnel): 5 segments
    - sim: {preset: corridor, sensor: hdl64, trajectory: "kitti:03", frames: 32, seed: 3000, starts: [0]}
    - sim: {preset: corridor, sensor: avia, trajectory: "kitti:06", frames: 32, seed: 3100, starts: [500]}
    - sim: {preset: corridor, sensor: mid360, trajectory: "kitti:03", frames: 32, seed: 3200, starts: [400]}
    - sim: {preset: corridor, sensor: os1-64, trajectory: "kitti:06", frames: 32, seed: 3300, starts: [0]}
    - sim: {preset: corridor, sensor: vlp16, trajectory: random, frames: 32, seed: 3400}
    # rain: 2 segments
    - sim: {preset: rain, sensor: hdl64, trajectory: "kitti:05", frames: 32, seed: 4000, starts: [0]}
    - sim: {preset: rain, sensor: os1-64, trajectory: random, frames: 32, seed: 4100}
  val:                       # held out: other trajectories, other seeds; simulated only
    - sim: {preset: urban, sensor: hdl64, trajectory: "kitti:07:0", frames: 25, seed: 9000}
    - sim: {preset: urban, sensor: avia, trajectory: "kitti:07:400", frames: 25, seed: 9010}
    - sim: {preset: highway, sensor: mid360, trajectory: "boreas:boreas-2021-09-02-11-42:2000", frames: 25,
            seed: 9100}
    - sim: {preset: corridor, sensor: vlp16, trajectory: random, frames: 25, seed: 9200}
    # the other sensors in the urban scene too, so that a per-sensor share compares sensors, not scenes
    - sim: {preset: urban, sensor: os1-64, trajectory: "kitti:07:200", frames: 25, seed: 9020}
    - sim: {preset: urban, sensor: alpha128, trajectory: "kitti:07:300", frames: 25, seed: 9030}
    - sim: {preset: urban, sensor: mid360, trajectory: "kitti:07:850", frames: 25, seed: 9040}
    - sim: {preset: urban, sensor: vlp16, trajectory: "kitti:07:950", frames: 25, seed: 9050}
  val_gaps: [1, 5, 10, 15]
  val_motion_ratio: 1.0
  val_motion: {max_translation: 10.0, z: 0.5, yaw_deg: 45.0, roll_pitch_deg: 5.0, forward_prob: 0.8,
               forward_cone_deg: 30.0}   # issue 12's range, whatever --set data.motion=... a run uses

augment:                     # as config/train_release.yaml
  noise: {prob: 0.5, sigma: [0.0, 0.3]}
  crop: {prob: 0.15}
  dropout: {prob: 0.2, rate: [0.0, 0.3]}
  rain: {prob: 0.1, clutter: [0.005, 0.03], max_range: 8.0, dropout: [0.0, 0.1]}

train:
  batch_size: 1
  epochs: 10                 # max_steps wins
  max_steps: 4000            # sized for the CPU run (see the header); scripts/gpu_train.sh sizes its own
  lr: 1.0e-4                 # fine-tuning from the shipped weights
  schedule: {name: cosine, warmup_steps: 100, min_lr: 1.0e-5}
  grad_clip: 1.0
  num_workers: 0
  checkpoint_every: 500
  val_every: 500
  log_every: 25
  val_batch_size: 8
  keep_epoch_checkpoints: false
  select: basin
  # BatchNorm keeps the --init model's statistics: on a sensor mix, batch statistics of one pair (used in
  # training) and the mixed running ones (used in inference) differ (MODEL_CARD.md, runs 6 and 7)
  freeze_batchnorm: true

loss:
  matching_weight: 1.0
  matching_sigma: 0.5
  matching_radius: 1.5
  virtual_weight: 1.0
