# Sliding-window backend for EuRoC MAV (ADIS16448 IMU, 200 Hz).
# IMU noise from mav0/imu0/sensor.yaml: random walks unchanged, white noise x 10 (the rotors' vibration in flight
# adds to the data sheet's at-rest densities); bias priors as the ADIS16448 and a static start allow. How each was
# measured: docs/experiments.md. The IMU-gap threshold follows from the IMU's rate; gravity comes with the sequence.
imu:
  accel_noise_density: 2.0e-2        # 10 x 2.0e-3
  gyro_noise_density: 1.6968e-3       # 10 x 1.6968e-4
  accel_bias_random_walk: 3.0e-3
  gyro_bias_random_walk: 1.9393e-5
  integration_sigma: 1.0e-4
  accel_bias_prior_sigma_m_s2: 0.1
  gyro_bias_prior_sigma_rad_s: 2.0e-3
lag_s: 3.0
marginalize_every_s: 0.5             # states leave in 0.5-s blocks: the newest stays at the root, cheap to read
relinearize_threshold: 0.1
relinearize_skip: 10
gate_enabled: true
gate_probability: 0.999
gate_max_consecutive: 5
init_rot_sigma_rad: 1.0e-3
init_pos_sigma_m: 1.0e-3
init_vel_sigma_m_s: 0.02
gap_noise_inflation: 100.0
frame_time_tolerance_s: 1.0e-3
smoothed_covariance: none           # nothing that run writes uses it; full / pose read it for each leaving state
init:
  static_window_s: 1.0
  static_block_s: 0.2
  # 0.2-s means over 1 s: V1_01 standing with its rotors on, at most 0.08 m/s^2 and 0.009 rad/s (raw samples:
  # about 1 m/s^2, 0.08 rad/s); in flight at least 0.10 m/s^2 and 0.10 rad/s
  static_accel_spread_m_s2: 0.15
  static_gyro_spread_rad_s: 0.03
  static_gravity_tolerance: 0.03
  static_max_speed_m_s: 0.2
  moving_window_s: 1.0
  moving_max_window_s: 3.0
  moving_gravity_tolerance: 0.1
  moving_min_tilt_sigma_rad: 0.01
  moving_min_vel_sigma_m_s: 0.1
