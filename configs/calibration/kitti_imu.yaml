# KITTI IMU timing calibration, written by hybrid-vio calibrate on 2026-12-12T14:24:42+00:00.
# Command: hybrid-vio calibrate --data /work/shared/data/kitti --seqs 05 06 07 08 --out configs/calibration/kitti_imu.yaml
# Fit report:
#   IMU timing fitted on sequence(s) 05 06 07 08 (05: 2747, 06: 1087, 07: 1087, 08: 4057 windows of 10 frames)
#     frame period       0.104124 s (row 10.4124 ms; nominal 0.100000 s)
#     image row offset   6.407 rows (image k at row 10 k + offset)
#     rotation correction -7.93 / -4.30 / 8.49 mrad (rotation vector, IMU data frame = T_cam_imu_nominal @ Exp(c))
#   gyro vs ground truth, per 10-frame window, axes x / y / z of the IMU (fwd / left / up), mrad:
#                          RMS before              RMS after        mean |.| before         mean |.| after
#     seq 05       2.72 / 2.60 / 9.16     1.68 / 0.64 / 3.66     1.67 / 1.93 / 5.13     0.54 / 0.46 / 0.73
#     seq 06       1.46 / 2.61 / 8.79     0.53 / 0.48 / 0.64     1.04 / 1.72 / 3.99     0.30 / 0.36 / 0.38
#     seq 07      2.17 / 2.97 / 10.82     0.54 / 0.56 / 0.96     1.51 / 2.11 / 6.60     0.40 / 0.39 / 0.71
#     seq 08       2.59 / 2.90 / 9.78     0.66 / 0.68 / 1.14     1.93 / 2.13 / 6.02     0.49 / 0.50 / 0.78
#     all          2.48 / 2.78 / 9.61     1.06 / 0.63 / 2.20     1.69 / 2.02 / 5.57     0.47 / 0.45 / 0.71
frame_period_s: 0.10412391803277513
image_row_offset: 6.406637352473454
rows_per_frame: 10
rotation_correction_rad:
- -0.007929469860943127
- -0.004303564330549317
- 0.008491431046497227
source: hybrid-vio calibrate --data /work/shared/data/kitti --seqs 05 06 07 08 --out
  configs/calibration/kitti_imu.yaml
rows_follow_frame_times: false
