# EMA-VIO (EA + WaveNet + MC), small enough to train on a 2-core CPU.
# CPU scale: 64x192 grey images, FlowNetS layout at 1/4 width, F_V = 128, F_I = 64, window of 4 pairs.
name: ema_vio_cpu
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
fusion:
  kind: ema
  memory_size: 32
  lstm_hidden: 192
  lstm_layers: 2
regressor:
  hidden_dim: 128
loss:
  kind: frame+seq
