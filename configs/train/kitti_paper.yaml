# EMA-VIO at paper scale on real KITTI (colour images of camera 2, 100 Hz OXTS IMU from KITTI raw), on GPUs.
# The paper's split: train on 00-08 without 03 (its raw drive is not published: no IMU) and without 07, which
# validates (chooses best.pt, fits the variance scale); 09 and 10 are the test sequences, never read here.
# Prepare the data and train (README, "Training on real KITTI with a GPU"):
#   hybrid-vio prepare-kitti --raw RAW --odometry ODOM --seqs 00 01 02 04 05 06 07 08 09 10 --out ODOM
#   hybrid-vio train --config configs/train/kitti_paper.yaml --data ODOM --out runs/kitti_paper
#   torchrun --nproc_per_node N -m hybrid_vio train --config configs/train/kitti_paper.yaml --data ODOM \
#       --out runs/kitti_paper
# Images are camera 2's (image_2, the left colour camera, 6 cm beside camera 0 with the same rectified
# orientation); the targets are camera 0's relative poses (poses/NN.txt) and `run` uses camera 0's extrinsic, so
# the network learns camera 0's motion from camera 2's pictures, consistently in training and at run time.
# The paper names only ADAM, the loss and the split; every number below is this project's choice.
model_config: ../model/ema_vio_paper.yaml     # 192x640 RGB, FlowNetS widths, 14.9 M parameters
train_seqs: ["00", "01", "02", "04", "05", "06", "08"]   # 18,507 frames
val_seqs: ["07"]
epochs: 100                   # ~18,480 windows of 4 pairs per epoch (stride 1); best.pt is the best epoch on 07
batch_size: 16                # windows per optimizer step, all GPUs together (16 / N per GPU under torchrun)
lr: 2.5e-4                    # CPU scale (1/4 of these widths) trains at 1e-3; 4x wider, a 4x smaller Adam step
lr_final_ratio: 0.05          # cosine decay to 1.25e-5 at the last step
warmup_steps: 500             # about half an epoch of linear warm-up
weight_decay: 0.0
grad_clip_norm: 10.0
seed: 0
window_stride: 1              # every window; real images, unlike rendered ones, cannot be made in any number
checkpoint_every_steps: 500   # last.pt about twice an epoch (resume restarts at the exact batch)
blind_probability: 0.2        # as at CPU scale: the learned variance grows on black / overexposed frames
precision: bf16               # visual encoder autocast, for Ampere or newer GPUs (say fp16 on older); fp32 off CUDA
image_cache: disk             # memory stays flat; each frame decoded and resized once, kept as a 192x640 array
                              # in OUT/image_cache (~7 GB for 00-08; image_cache_dir shares one between runs)
num_workers: 8                # per GPU; the first epoch decodes full-size PNGs, 5 per window (benchmarks/gpu_cost.py)
