# Default synthetic training set: 8 sequences of 40 s (401 frames each, 3208 in all) at 64x192, 10 Hz camera,
# 100 Hz MEMS IMU; car motion (and one handheld-speed free 6-DoF sequence), every hard condition present at least once.
# hybrid-vio generate --config configs/synthetic/default_train.yaml --out data/synthetic/train
camera:
  width: 192
  height: 64
sequences:
  - {name: "00", seed: 100, duration_s: 40.0}
  - {name: "01", seed: 101, duration_s: 40.0, conditions: {light: overcast}}
  - {name: "02", seed: 102, duration_s: 40.0, conditions: {wet_ground: true, light: overcast}}
  - {name: "03", seed: 103, duration_s: 40.0, conditions: {low_texture: true}}
  - {name: "04", seed: 104, duration_s: 40.0, conditions: {motion_blur_exposure_s: 0.03, exposure_flicker: 0.15}}
  - {name: "05", seed: 105, duration_s: 40.0, conditions: {light: low_light, dropped_frame_probability: 0.03}}
  - {name: "06", seed: 106, duration_s: 40.0, conditions: {wet_ground: true, imu_gaps_per_minute: 2.0,
                                                           timestamp_jitter_s: 0.002}}
  - {name: "07", seed: 107, duration_s: 40.0, motion: {kind: free, max_speed_m_s: 2.0}}
