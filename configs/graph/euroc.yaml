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
smoothed_covariance: full
