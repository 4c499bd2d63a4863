# VINet-like baseline at paper scale (all-LSTM: LSTM inertial encoder, two-layer LSTM fusion). Unspecified
# dimensions were chosen so that, visual encoder excluded, `hybrid-vio model-stats` lands on the paper's
# 35.695 M parameters and 219.406 M MACs with the same reading as EMA-VIO: one window of 4 frame pairs.
name: vinet_paper
seq_len: 4
visual:
  image_height: 192
  image_width: 640
  image_channels: 3
  conv_channels: [64, 128, 256, 256, 512, 512]
  kernel_sizes: [7, 5, 5, 3, 3, 3]
  strides: [2, 2, 2, 1, 2, 1]
  pool_size: [3, 10]
  feature_dim: 512
inertial:
  kind: lstm
  n_imu: 11
  lstm_hidden: 400
  lstm_layers: 2
fusion:
  kind: lstm
  lstm_hidden: 1536
  lstm_layers: 2
regressor:
  hidden_dim: 256
loss:
  kind: frame
