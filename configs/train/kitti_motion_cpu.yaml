# The second shipped checkpoint (hybrid_vio/data/checkpoints/ema_vio_kitti_motion.pt): EMA-VIO at CPU scale on
# KITTI motion (images rendered along the real ground truth, real IMU), the paper's split: train on 00-08 without
# 03 (no IMU) and without 07 (our validation sequence), validate on 07, test on 09 and 10 (never seen). Reproduce:
#   hybrid-vio generate --kitti-motion ../shared/data/kitti --seqs 00 01 02 04 05 06 07 08 09 10 --out data/kitti_motion
#   hybrid-vio train --config configs/train/kitti_motion_cpu.yaml --data data/kitti_motion --out runs/kitti_motion_cpu
model_config: ../model/ema_vio_cpu.yaml
train_seqs: ["00", "01", "02", "04", "05", "06", "08"]
val_seqs: ["07"]
epochs: 8
batch_size: 16
lr: 1.0e-3
lr_final_ratio: 0.05
warmup_steps: 100
grad_clip_norm: 10.0
seed: 0
window_stride: 2
checkpoint_every_steps: 200
image_cache: memory             # the 18,507 training frames at 64x192 grey: 0.23 GB in memory
num_workers: 0                  # cached windows cost nothing to read; a worker would take a core from training
