# The second shipped checkpoint (hybrid_vio/data/checkpoints/ema_vio_kitti_motion.pt): EMA-VIO at CPU scale, with
# WaveNet's output stack, on KITTI motion (images rendered along the real ground truth, real IMU), the paper's
# split: train on 00-08 without 03 (no IMU) and without 07 (our validation sequence), each trajectory rendered in
# six worlds (NN, NN_w1 ... NN_w5); validate on 07; fit the variance scale on 07 in six worlds and on blocks of the
# training trajectories that train nothing; test on 09 and 10 (one world each, never seen). Reproduce:
#   hybrid-vio generate --kitti-motion ../shared/data/kitti --seqs 00 01 02 04 05 06 07 08 --worlds 6 --out data/kitti_motion_6w
#   hybrid-vio generate --kitti-motion ../shared/data/kitti --seqs 09 10 --out data/kitti_motion_6w
#   hybrid-vio train --config configs/train/kitti_motion_cpu.yaml --data data/kitti_motion_6w --out runs/kitti_motion_cpu
model_config: ../model/ema_vio_cpu_stack.yaml
train_seqs: ["00", "00_w1", "00_w2", "00_w3", "00_w4", "00_w5", "01", "01_w1", "01_w2", "01_w3", "01_w4", "01_w5",
             "02", "02_w1", "02_w2", "02_w3", "02_w4", "02_w5", "04", "04_w1", "04_w2", "04_w3", "04_w4", "04_w5",
             "05", "05_w1", "05_w2", "05_w3", "05_w4", "05_w5", "06", "06_w1", "06_w2", "06_w3", "06_w4", "06_w5",
             "08", "08_w1", "08_w2", "08_w3", "08_w4", "08_w5"]
val_seqs: ["07"]
calibration_seqs: ["07", "07_w1", "07_w2", "07_w3", "07_w4", "07_w5"]  # the variance scale: 07 in six scenes
variance_scale_level: every_sequence  # at least 95% inside in each calibration set, not only over all of them
calibration_holdout_share: 0.1  # a 200-frame block in ten of each training trajectory: its unseen motion calibrates too
epochs: 5
max_steps_per_epoch: 2000      # 32,000 of the 50,616 windows per epoch, a new draw each epoch: 10,000 steps in all
batch_size: 16
lr: 1.0e-3
lr_final_ratio: 0.05
warmup_steps: 100
grad_clip_norm: 10.0
seed: 0
window_stride: 2
checkpoint_every_steps: 500
reverse_probability: 0.25       # a quarter of the windows driven backwards: speed from the images, not a habit
photometric_probability: 0.3    # other camera responses, read noise and defocus
fit_fusion: true                # then the fusion noise model on 07 (as hybrid-vio fit-fusion --grid decades)
fit_fusion_on_blocks: false     # the held-out blocks too: fit-fusion --held-out-blocks after train (keeps train in its hour)
fusion_grid: decades
image_cache: memory             # the 111,042 training frames at 64x192 grey: 1.4 GB in memory
num_workers: 0                  # cached windows cost nothing to read; a worker would take a core from training
