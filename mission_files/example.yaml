# The built-in example: one formation of 20 non-uniform vehicles along a 1 km
# straight guide path (Experiment 1's straight case at N = 20).
version: 1
name: example
description: One formation of 20 vehicles on a 1 km straight guide path.
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
rate_hz: 10
guide_paths:
  - name: straight
    points_ne_m: [[0, 0], [1000, 0]]
    trigger_spacing_m: 10
formations:
  - name: alpha
    altitude_m: 30
    guide_path: straight
    end_action: hold
    vehicles:
      count: 20
      vmax_mps: [7, 10]
      amax_mps2: [7, 10]
    spawn:
      center_ne_m: [0, 0]
      radius_m: 40
      speed_mps: [0, 3]
sim:
  duration_s: 300
  warmup_s: 20
  seed: 1
