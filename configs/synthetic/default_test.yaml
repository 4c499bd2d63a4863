# Default synthetic test set: 3 sequences of 50 s (1503 frames): clear, overcast + wet (the paper's hard case),
# low texture with sensor faults.
# hybrid-vio generate --config configs/synthetic/default_test.yaml --out data/synthetic/test
camera:
  width: 192
  height: 64
sequences:
  - {name: "00", seed: 300, duration_s: 50.0}
  - {name: "01", seed: 301, duration_s: 50.0, conditions: {light: overcast, wet_ground: true}}
  - {name: "02", seed: 302, duration_s: 50.0, conditions: {low_texture: true, dropped_frame_probability: 0.02,
                                                           imu_gaps_per_minute: 2.0, timestamp_jitter_s: 0.002}}
