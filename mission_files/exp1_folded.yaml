# Experiment 1, trapezoidal folded guide path with 60° corners (the paper's "60°" case).
# Choices: a trapezoid wave heading north. Five straight legs of 150 m due north,
# joined by four diagonal legs of 92.38 m that turn 60° off north (alternately to
# the east and back), each shifting the path 80 m east or west and 46.19 m north.
# Every corner is a 60° turn (+60, -60, -60, +60, ...). Total length 1119.5 m,
# north extent 934.75 m, east extent 0..80 m. Vertex coordinates are rounded to
# 0.01 m. Everything else as exp1_straight.yaml: trigger points every 10 m,
# 20 vehicles by default (--n), spawn disc r = 40 m at the path start, min spacing
# 3 m, speeds 0..3 m/s, Vmax/Amax in [7, 10], Table 1 parameters.
version: 1
name: exp1_folded
description: Experiment 1, trapezoidal folded guide path with 60 deg corners, 1119.5 m (60 deg case).
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
rate_hz: 10
guide_paths:
  - name: folded
    points_ne_m:
      - [0, 0]
      - [150, 0]
      - [196.19, 80]
      - [346.19, 80]
      - [392.38, 0]
      - [542.38, 0]
      - [588.56, 80]
      - [738.56, 80]
      - [784.75, 0]
      - [934.75, 0]
    trigger_spacing_m: 10
formations:
  - name: alpha
    altitude_m: 30
    guide_path: folded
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
