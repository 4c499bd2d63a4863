# Sliding-window backend for the project's synthetic sequences: a consumer MEMS IMU (the class of the ADIS16448 /
# BMI-series parts) at 100 Hz (10 rows per 10 Hz frame). Densities and random walks as typical MEMS data sheets
# give them. The IMU-gap threshold follows from the IMU's rate; gravity comes with the sequence.
imu:
  accel_noise_density: 2.0e-3        # m/s^2/sqrt(Hz)
  gyro_noise_density: 1.7e-4         # rad/s/sqrt(Hz)
  accel_bias_random_walk: 3.0e-3     # m/s^3/sqrt(Hz)
  gyro_bias_random_walk: 2.0e-5      # rad/s^2/sqrt(Hz)
  integration_sigma: 1.0e-4
  accel_bias_prior_sigma_m_s2: 0.1
  gyro_bias_prior_sigma_rad_s: 1.0e-3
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
  # 0.2-s means over 1 s, white noise alone at the densities above: about 0.008 m/s^2 and 7e-4 rad/s
  static_accel_spread_m_s2: 0.05
  static_gyro_spread_rad_s: 5.0e-3
  static_gravity_tolerance: 0.03
  static_max_speed_m_s: 0.2
  moving_window_s: 1.0
  moving_max_window_s: 3.0
  moving_gravity_tolerance: 0.1
  moving_min_tilt_sigma_rad: 0.01
  moving_min_vel_sigma_m_s: 0.1
