# Default synthetic validation set: 8 sequences of 40 s (401 frames each), seeds disjoint from train and test, one
# of each of the training set's eight kinds (clear, overcast, wet, low texture, blur + flicker, low light + drops,
# wet + IMU gaps + jitter, free 6-DoF motion). It chooses the best epoch and fits the variance scale, so it has to
# hold every condition the network meets (docs/experiments.md).
# hybrid-vio generate --config configs/synthetic/default_val.yaml --out data/synthetic/val
camera:
  width: 192
  height: 64
sequences:
  - {name: "00", seed: 200, duration_s: 40.0}
  - {name: "01", seed: 201, duration_s: 40.0, conditions: {light: overcast, wet_ground: true}}
  - {name: "02", seed: 202, duration_s: 40.0, conditions: {light: overcast}}
  - {name: "03", seed: 203, duration_s: 40.0, conditions: {low_texture: true}}
  - {name: "04", seed: 204, duration_s: 40.0, conditions: {motion_blur_exposure_s: 0.03, exposure_flicker: 0.15}}
  - {name: "05", seed: 205, duration_s: 40.0, conditions: {light: low_light, dropped_frame_probability: 0.03}}
  - {name: "06", seed: 206, duration_s: 40.0, conditions: {wet_ground: true, imu_gaps_per_minute: 2.0,
                                                           timestamp_jitter_s: 0.002}}
  - {name: "07", seed: 207, duration_s: 40.0, motion: {kind: free, max_speed_m_s: 2.0}}
