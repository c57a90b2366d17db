# Experiment 1, smooth sine guide path (the paper labels it "180°").
# Choices: east = 100 m * sin(2π * north / 400 m) for north = 0..1000 m, i.e. two
# and a half periods with a 100 m amplitude; the vertices below sample it every
# 10 m of north (101 vertices, east rounded to 0.01 m), generated once with
#   [[n, round(100 * math.sin(2 * math.pi * n / 400), 2)] for n in range(0, 1001, 10)]
# The heading swings up to ±57.5° from north; total length about 1463 m. Everything
# else as exp1_straight.yaml: trigger points every 10 m, 20 vehicles by default
# (--n), spawn disc r = 40 m at the path start, min spacing 3 m, speeds 0..3 m/s,
# Vmax/Amax in [7, 10], Table 1 parameters.
version: 1
name: exp1_sine
description: Experiment 1, sine guide path east = 100 sin(2 pi north / 400) over 1000 m north (180 deg case).
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
rate_hz: 10
guide_paths:
  - name: sine
    points_ne_m: [
      [0, 0], [10, 15.64], [20, 30.9], [30, 45.4], [40, 58.78], [50, 70.71],
      [60, 80.9], [70, 89.1], [80, 95.11], [90, 98.77], [100, 100], [110, 98.77],
      [120, 95.11], [130, 89.1], [140, 80.9], [150, 70.71], [160, 58.78], [170, 45.4],
      [180, 30.9], [190, 15.64], [200, 0], [210, -15.64], [220, -30.9], [230, -45.4],
      [240, -58.78], [250, -70.71], [260, -80.9], [270, -89.1], [280, -95.11], [290, -98.77],
      [300, -100], [310, -98.77], [320, -95.11], [330, -89.1], [340, -80.9], [350, -70.71],
      [360, -58.78], [370, -45.4], [380, -30.9], [390, -15.64], [400, -0], [410, 15.64],
      [420, 30.9], [430, 45.4], [440, 58.78], [450, 70.71], [460, 80.9], [470, 89.1],
      [480, 95.11], [490, 98.77], [500, 100], [510, 98.77], [520, 95.11], [530, 89.1],
      [540, 80.9], [550, 70.71], [560, 58.78], [570, 45.4], [580, 30.9], [590, 15.64],
      [600, 0], [610, -15.64], [620, -30.9], [630, -45.4], [640, -58.78], [650, -70.71],
      [660, -80.9], [670, -89.1], [680, -95.11], [690, -98.77], [700, -100], [710, -98.77],
      [720, -95.11], [730, -89.1], [740, -80.9], [750, -70.71], [760, -58.78], [770, -45.4],
      [780, -30.9], [790, -15.64], [800, -0], [810, 15.64], [820, 30.9], [830, 45.4],
      [840, 58.78], [850, 70.71], [860, 80.9], [870, 89.1], [880, 95.11], [890, 98.77],
      [900, 100], [910, 98.77], [920, 95.11], [930, 89.1], [940, 80.9], [950, 70.71],
      [960, 58.78], [970, 45.4], [980, 30.9], [990, 15.64], [1000, 0]
    ]
    trigger_spacing_m: 10
formations:
  - name: alpha
    altitude_m: 30
    guide_path: sine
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
