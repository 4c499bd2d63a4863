# Default synthetic validation set: 2 sequences of 40 s (802 frames), seeds disjoint from train and test.
# hybrid-vio generate --config configs/synthetic/default_val.yaml --out data/synthetic/val
camera:
  width: 192
  height: 64
sequences:
  - {name: "00", seed: 200, duration_s: 40.0}
  - {name: "01", seed: 201, duration_s: 40.0, conditions: {light: overcast, wet_ground: true}}
