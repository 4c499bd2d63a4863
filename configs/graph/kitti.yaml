# Sliding-window backend for real KITTI (OXTS RT3003 IMU, 100 Hz, bias-compensated output).
# White noise: 5 x the sigmas of gtsam's gtsam/Data/KittiEquivBiasedImu_metadata.txt (accel 0.01, gyro 1.75e-4):
# ../shared/data/kitti/README.md found those 4-5 times too optimistic over 1 s predictions from the true state on
# this data, and 5 times matched. Bias random walks: the metadata's own values (accel 1.67e-4, gyro 2.91e-6); a 1 s
# prediction test does not see bias instability, and 5 x the gyro's let the bias follow the measurement noise: with
# the metadata value `python benchmarks/graph_kitti.py` gave online t_rel 00 0.99 -> 0.77, 02 0.73 -> 0.53,
# 05 0.45 -> 0.40, 08 0.86 -> 0.65 (01, 04, 06, 07 within 0.02).
# Gyro-bias prior 1e-4 rad/s: the OXTS gyro is bias-compensated (fitted residual <= 0.08 mrad/s on 05-08);
# ../shared/notes/gtsam.md shows that 1e-2 rad/s makes the online estimate no better than measurements alone.
imu:
  accel_noise_density: 0.05          # m/s^2/sqrt(Hz)  = 5 x 0.01
  gyro_noise_density: 8.75e-4        # rad/s/sqrt(Hz)  = 5 x 1.75e-4
  accel_bias_random_walk: 1.67e-4    # m/s^3/sqrt(Hz)  metadata
  gyro_bias_random_walk: 2.91e-6     # rad/s^2/sqrt(Hz) metadata
  integration_sigma: 1.0e-4          # metadata says 0; a small value keeps the factor well conditioned
  accel_bias_prior_sigma_m_s2: 0.05
  gyro_bias_prior_sigma_rad_s: 1.0e-4
  gravity_m_s2: 9.81
lag_s: 3.0
relinearize_threshold: 0.1
relinearize_skip: 10
gate_enabled: true
gate_probability: 0.999
gate_max_consecutive: 5
init_rot_sigma_rad: 1.0e-3
init_pos_sigma_m: 1.0e-3
init_vel_sigma_m_s: 0.05
imu_gap_s: 0.03                      # rows are 10.4 ms apart; 3 missing rows make a gap
gap_noise_inflation: 100.0
frame_time_tolerance_s: 1.0e-3
smoothed_covariance: full
