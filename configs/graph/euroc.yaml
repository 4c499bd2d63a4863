# Sliding-window backend for EuRoC MAV (ADIS16448 IMU, 200 Hz).
# IMU noise: from mav0/imu0/sensor.yaml (gyro 1.6968e-4, gyro random walk 1.9393e-5, accel 2.0e-3, accel random
# walk 3.0e-3): random walks unchanged, white noise x 10. The data-sheet densities hold for a sensor at rest; in
# flight the rotors' vibration adds to them (OKVIS and VINS-Mono run EuRoC with 7-40 times these densities). On the
# clip's moving segment, with ground-truth-derived measurements, x 1 gave smoothed relative errors 1.7-2.9 times
# those of the measurements alone, x 10 about equal to them.
# Bias priors: the ADIS16448 has gyro biases of up to ~0.1 rad/s and accel biases of ~0.1 m/s^2 (the ground truth
# of V1_01 has 0.077 rad/s and 0.066 m/s^2); after a static start the gyro bias is known to ~1e-3 rad/s.
imu:
  accel_noise_density: 2.0e-2        # 10 x 2.0e-3
  gyro_noise_density: 1.6968e-3       # 10 x 1.6968e-4
  accel_bias_random_walk: 3.0e-3
  gyro_bias_random_walk: 1.9393e-5
  integration_sigma: 1.0e-4
  accel_bias_prior_sigma_m_s2: 0.1
  gyro_bias_prior_sigma_rad_s: 2.0e-3
  gravity_m_s2: 9.81
lag_s: 3.0
relinearize_threshold: 0.1
relinearize_skip: 10
gate_enabled: true
gate_probability: 0.999
gate_max_consecutive: 5
init_rot_sigma_rad: 1.0e-3
init_pos_sigma_m: 1.0e-3
init_vel_sigma_m_s: 0.02
imu_gap_s: 0.015                     # samples are 5 ms apart
gap_noise_inflation: 100.0
frame_time_tolerance_s: 1.0e-3
smoothed_covariance: full
