# EMA-VIO at paper scale (GPU). Unspecified dimensions were chosen so that, with the visual encoder excluded as
# in the paper, `hybrid-vio model-stats` lands on the paper's 1.868 M parameters and 11.631 M MACs, MACs read as
# one window of seq_len = 4 frame pairs (5 images, 11 IMU samples per pair).
name: ema_vio_paper
seq_len: 4
visual:
  image_height: 192
  image_width: 640
  image_channels: 3
  conv_channels: [64, 128, 256, 256, 512, 512]   # FlowNetS conv1, conv2, conv3, conv3_1, conv4, conv4_1
  kernel_sizes: [7, 5, 5, 3, 3, 3]
  strides: [2, 2, 2, 1, 2, 1]
  pool_size: [3, 10]
  feature_dim: 512                               # F_V
inertial:
  kind: wavenet
  n_imu: 11
  channels: 64                                   # the paper: 64 kernels; F_I = 64
  kernel_size: 2
  dilations: [1, 2, 4, 8]
  residual_1x1: true
fusion:
  kind: ema
  memory_size: 128                               # rows of each of M_Q1, M_Q2, M_K1, M_K2; token d = 576
regressor:
  hidden_dim: 256
loss:
  kind: frame+seq
