# Sliding-window backend for real KITTI (OXTS RT3003 IMU, 100 Hz, bias-compensated output).
# White noise: 5 x the sigmas of gtsam's gtsam/Data/KittiEquivBiasedImu_metadata.txt (those are 4-5 times too
# optimistic over 1 s predictions on this data); bias random walks and the gyro-bias prior as the metadata and the
# bias-compensated output allow; the accelerometer-bias prior 3 x the real OXTS's RMS bias on 00-08 (0.0064 m/s^2).
# How each was measured: docs/experiments.md. The IMU-gap threshold is not set here: it follows from the IMU's rate
# (hybrid_vio.pipeline.with_imu_gap_rule); gravity comes with the sequence.
imu:
  accel_noise_density: 0.05          # m/s^2/sqrt(Hz)  = 5 x 0.01
  gyro_noise_density: 8.75e-4        # rad/s/sqrt(Hz)  = 5 x 1.75e-4
  accel_bias_random_walk: 1.67e-4    # m/s^3/sqrt(Hz)  metadata
  gyro_bias_random_walk: 2.91e-6     # rad/s^2/sqrt(Hz) metadata
  integration_sigma: 1.0e-4          # metadata says 0; a small value keeps the factor well conditioned
  accel_bias_prior_sigma_m_s2: 0.02
  gyro_bias_prior_sigma_rad_s: 1.0e-4
lag_s: 3.0
marginalize_every_s: 0.5             # states leave in 0.5-s blocks: the newest stays at the root, cheap to read
relinearize_threshold: 0.1
relinearize_skip: 10
gate_enabled: true
gate_probability: 0.999
gate_max_consecutive: 5
init_rot_sigma_rad: 1.0e-3
init_pos_sigma_m: 1.0e-3
init_vel_sigma_m_s: 0.05
gap_noise_inflation: 100.0
frame_time_tolerance_s: 1.0e-3
smoothed_covariance: none           # nothing that run writes uses it; full / pose read it for each leaving state
init:
  static_window_s: 1.0
  static_block_s: 0.2
  # 0.2-s means over 1 s: OXTS at rest with the engine running (07 frames 682-703, 05 2341-2365): 0.002-0.02
  # m/s^2, 1e-4-1.2e-3 rad/s; cruising straight at 8.6 m/s (00, frame 0): 0.16 m/s^2, 5.5e-3 rad/s
  static_accel_spread_m_s2: 0.05
  static_gyro_spread_rad_s: 3.0e-3
  static_gravity_tolerance: 0.03
  static_max_speed_m_s: 0.2
  # 20 s of the network's relative poses for the moving start: its tilt needs that much driving to be known to
  # ~0.1 deg (moving/gt t_rel on 07 1.03; 1.09 with 2 s; docs/experiments.md); a stream that ends sooner is aligned
  # at its end if it has at least moving_min_window_s
  moving_window_s: 20.0
  moving_min_window_s: 2.0
  moving_max_window_s: 25.0
  moving_gravity_tolerance: 0.1
  moving_min_tilt_sigma_rad: 0.01
  moving_min_vel_sigma_m_s: 0.1
