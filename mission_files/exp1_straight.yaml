# Experiment 1, straight guide path (the paper's "0°" case).
# Choices: a 1000 m straight line due north from the origin; trigger points every
# 10 m (101 points); one formation, 20 vehicles by default (run N = 10..100 with
# --n); spawn disc of radius 40 m centred on the path start, vehicles at least 3 m
# apart with random headings and speeds 0..3 m/s; Vmax and Amax drawn per vehicle
# in [7, 10] m/s and m/s^2; Table 1 FCM parameters (no fcs section). Origin as in
# example.yaml. Metrics drop the first 20 s and stop when the first vehicle finishes.
version: 1
name: exp1_straight
description: Experiment 1, straight 1000 m guide path along north (0 deg case).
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
      count: 20           # N = 10..100 in Experiment 1: override with --n
      vmax_mps: [7, 10]   # drawn per vehicle (Table 1)
      amax_mps2: [7, 10]
      radius_m: 1
    spawn:
      center_ne_m: [0, 0] # the path start
      radius_m: 40
      min_spacing_m: 3
      speed_mps: [0, 3]
sim:
  duration_s: 400         # ample: ART is about 140 s/km at 7-10 m/s
  warmup_s: 20            # the paper drops the first 20 s
  seed: 1
  window: until_first_finish
