# The shipped demo checkpoint (hybrid_vio/data/checkpoints/ema_vio_synthetic.pt): EMA-VIO at CPU scale, trained on
# the synthetic training set, validated (best checkpoint, variance scale) on the synthetic validation set. The test
# set (configs/synthetic/default_test.yaml) is never seen. Reproduce (README):
#   hybrid-vio generate --config configs/synthetic/default_train.yaml --out data/synthetic/train
#   hybrid-vio generate --config configs/synthetic/default_val.yaml --out data/synthetic/val
#   hybrid-vio train --config configs/train/synthetic_cpu.yaml --data data/synthetic/train \
#       --val-data data/synthetic/val --out runs/synthetic_cpu
model_config: ../model/ema_vio_cpu.yaml
train_seqs: ["00", "01", "02", "03", "04", "05", "06", "07", "08", "09", "10", "11", "12", "13", "14", "15",
             "16", "17", "18", "19", "20", "21", "22", "23", "24", "25", "26", "27", "28", "29", "30", "31",
             "32", "33", "34", "35", "36", "37", "38", "39", "40", "41", "42", "43", "44", "45", "46", "47",
             "48", "49", "50", "51", "52", "53", "54", "55", "56", "57", "58", "59", "60", "61", "62", "63",
             "64", "65", "66", "67", "68", "69", "70", "71", "72", "73", "74", "75", "76", "77", "78", "79",
             "80", "81", "82", "83", "84", "85", "86", "87", "88", "89", "90", "91", "92", "93", "94", "95"]
val_seqs: ["00", "01", "02", "03", "04", "05", "06", "07"]
epochs: 6
batch_size: 16
lr: 1.0e-3
lr_final_ratio: 0.05
warmup_steps: 100
grad_clip_norm: 10.0
seed: 0
window_stride: 2
checkpoint_every_steps: 200
blind_probability: 0.2         # blinded frames in 1 of 5 windows: the variance learns to grow on them
image_cache: memory            # the 38,496 training frames at 64x192 grey: 0.47 GB in memory
num_workers: 0                 # cached windows cost nothing to read; a worker would take a core from training
