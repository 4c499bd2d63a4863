# Default synthetic training set: 48 sequences of 40 s (401 frames each, 19,248 in all) at 64x192, 10 Hz camera,
# 100 Hz MEMS IMU; car motion (and six handheld-speed free 6-DoF sequences), every hard condition present 6 times.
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
  - {name: "08", seed: 108, duration_s: 40.0}
  - {name: "09", seed: 109, duration_s: 40.0, conditions: {light: overcast}}
  - {name: "10", seed: 110, duration_s: 40.0, conditions: {wet_ground: true, light: overcast}}
  - {name: "11", seed: 111, duration_s: 40.0, conditions: {low_texture: true}}
  - {name: "12", seed: 112, duration_s: 40.0, conditions: {motion_blur_exposure_s: 0.03, exposure_flicker: 0.15}}
  - {name: "13", seed: 113, duration_s: 40.0, conditions: {light: low_light, dropped_frame_probability: 0.03}}
  - {name: "14", seed: 114, duration_s: 40.0, conditions: {wet_ground: true, imu_gaps_per_minute: 2.0, timestamp_jitter_s: 0.002}}
  - {name: "15", seed: 115, duration_s: 40.0, motion: {kind: free, max_speed_m_s: 2.0}}
  - {name: "16", seed: 116, duration_s: 40.0}
  - {name: "17", seed: 117, duration_s: 40.0, conditions: {light: overcast}}
  - {name: "18", seed: 118, duration_s: 40.0, conditions: {wet_ground: true, light: overcast}}
  - {name: "19", seed: 119, duration_s: 40.0, conditions: {low_texture: true}}
  - {name: "20", seed: 120, duration_s: 40.0, conditions: {motion_blur_exposure_s: 0.03, exposure_flicker: 0.15}}
  - {name: "21", seed: 121, duration_s: 40.0, conditions: {light: low_light, dropped_frame_probability: 0.03}}
  - {name: "22", seed: 122, duration_s: 40.0, conditions: {wet_ground: true, imu_gaps_per_minute: 2.0, timestamp_jitter_s: 0.002}}
  - {name: "23", seed: 123, duration_s: 40.0, motion: {kind: free, max_speed_m_s: 2.0}}
  - {name: "24", seed: 124, duration_s: 40.0}
  - {name: "25", seed: 125, duration_s: 40.0, conditions: {light: overcast}}
  - {name: "26", seed: 126, duration_s: 40.0, conditions: {wet_ground: true, light: overcast}}
  - {name: "27", seed: 127, duration_s: 40.0, conditions: {low_texture: true}}
  - {name: "28", seed: 128, duration_s: 40.0, conditions: {motion_blur_exposure_s: 0.03, exposure_flicker: 0.15}}
  - {name: "29", seed: 129, duration_s: 40.0, conditions: {light: low_light, dropped_frame_probability: 0.03}}
  - {name: "30", seed: 130, duration_s: 40.0, conditions: {wet_ground: true, imu_gaps_per_minute: 2.0, timestamp_jitter_s: 0.002}}
  - {name: "31", seed: 131, duration_s: 40.0, motion: {kind: free, max_speed_m_s: 2.0}}
  - {name: "32", seed: 132, duration_s: 40.0}
  - {name: "33", seed: 133, duration_s: 40.0, conditions: {light: overcast}}
  - {name: "34", seed: 134, duration_s: 40.0, conditions: {wet_ground: true, light: overcast}}
  - {name: "35", seed: 135, duration_s: 40.0, conditions: {low_texture: true}}
  - {name: "36", seed: 136, duration_s: 40.0, conditions: {motion_blur_exposure_s: 0.03, exposure_flicker: 0.15}}
  - {name: "37", seed: 137, duration_s: 40.0, conditions: {light: low_light, dropped_frame_probability: 0.03}}
  - {name: "38", seed: 138, duration_s: 40.0, conditions: {wet_ground: true, imu_gaps_per_minute: 2.0, timestamp_jitter_s: 0.002}}
  - {name: "39", seed: 139, duration_s: 40.0, motion: {kind: free, max_speed_m_s: 2.0}}
  - {name: "40", seed: 140, duration_s: 40.0}
  - {name: "41", seed: 141, duration_s: 40.0, conditions: {light: overcast}}
  - {name: "42", seed: 142, duration_s: 40.0, conditions: {wet_ground: true, light: overcast}}
  - {name: "43", seed: 143, duration_s: 40.0, conditions: {low_texture: true}}
  - {name: "44", seed: 144, duration_s: 40.0, conditions: {motion_blur_exposure_s: 0.03, exposure_flicker: 0.15}}
  - {name: "45", seed: 145, duration_s: 40.0, conditions: {light: low_light, dropped_frame_probability: 0.03}}
  - {name: "46", seed: 146, duration_s: 40.0, conditions: {wet_ground: true, imu_gaps_per_minute: 2.0, timestamp_jitter_s: 0.002}}
  - {name: "47", seed: 147, duration_s: 40.0, motion: {kind: free, max_speed_m_s: 2.0}}
