# EMA-VIO at CPU scale (configs/model/ema_vio_cpu.yaml) with WaveNet's own output stack after the skip sum
# (ReLU -> 1x1 conv -> ReLU -> 1x1 conv), which the paper leaves out; docs/experiments.md has the inertial probe
# and the ablation that chose it. The KITTI-motion checkpoint's model.
name: ema_vio_cpu_stack
seq_len: 4
visual:
  image_height: 64
  image_width: 192
  image_channels: 1
  conv_channels: [16, 32, 64, 64, 128, 128]
  kernel_sizes: [7, 5, 5, 3, 3, 3]
  strides: [2, 2, 2, 1, 2, 1]
  pool_size: [2, 3]
  feature_dim: 128
inertial:
  kind: wavenet
  n_imu: 11
  channels: 64
  lstm_hidden: 64
  lstm_layers: 2
  output_stack: true
fusion:
  kind: ema
  memory_size: 32
  lstm_hidden: 192
  lstm_layers: 2
regressor:
  hidden_dim: 128
loss:
  kind: frame+seq
