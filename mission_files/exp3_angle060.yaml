# Experiment 3: two formations meeting; guide paths crossing at 60 deg at mid-route.
# Choices the paper leaves open (explained in docs/experiments.md):
# - Geometry. Path A runs 1000 m due north through the crossing point at the origin,
#   from N -500 to N +500. Path B is path A rotated by 60 deg clockwise (towards east)
#   about the origin, i.e. heading 60 deg from north.
# - Both paths are 1000 m long with the crossing (meeting) point at mid-route, 500 m from
#   each start, so two formations started together reach it together (about 60 s in).
# - Same altitude (30 m) for both formations: they share one plane and really interact
#   (separation acts across formations; alignment and cohesion only within one).
# - One formation size N for both: the experiment runner (and `fcs-sitl batch --n N`,
#   `with_count`) sets every formation's vehicles.count to N; 10 + 10 by default.
# - Spawn: a disc of radius 40 m centred on each path start (as in Experiment 1), vehicles
#   at least 3 m apart, random headings, speeds 0..3 m/s; Vmax and Amax drawn per vehicle in
#   [7, 10] m/s and m/s^2; trigger points every 10 m; Table 1 FCM parameters (no fcs section).
# - Metric window: the first 20 s are dropped (the paper's warm-up) and the window ends when
#   the first vehicle finishes its path (until_first_finish, docs/algorithm.md). Both
#   formations are synchronised, so the encounter (around 40-70 % of the run) lies inside the
#   window, while the tail, when finished vehicles leave and the formations thin out, would
#   only inflate AMD. The runner's AMD/AWR-versus-time-phase curves (phase 0.2-0.8 of the
#   run time) are covered: the first vehicle finishes at about 0.9 of the run.
version: 1
name: exp3_angle060
description: >-
  Experiment 3, two formations of N vehicles whose 1000 m guide paths meet at mid-route
  at 60 deg (path B heading 60 deg clockwise from path A).
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
rate_hz: 10
guide_paths:
  - name: path_a
    points_ne_m: [[-500, 0], [500, 0]]
    trigger_spacing_m: 10
  - name: path_b
    points_ne_m: [[-250, -433.012], [250, 433.012]]
    trigger_spacing_m: 10
formations:
  - name: alpha
    altitude_m: 30
    guide_path: path_a
    end_action: hold
    vehicles: {count: 10, vmax_mps: [7, 10], amax_mps2: [7, 10], radius_m: 1}
    spawn: {center_ne_m: [-500, 0], radius_m: 40, min_spacing_m: 3, speed_mps: [0, 3]}
  - name: bravo
    altitude_m: 30            # the same plane as alpha: the formations interact
    guide_path: path_b
    end_action: hold
    vehicles: {count: 10, vmax_mps: [7, 10], amax_mps2: [7, 10], radius_m: 1}
    spawn: {center_ne_m: [-250, -433.012], radius_m: 40, min_spacing_m: 3, speed_mps: [0, 3]}
sim:
  duration_s: 300           # ample: about 140 s/km at 7-10 m/s, plus detours at the crossing
  warmup_s: 20              # the paper drops the first 20 s
  seed: 1
  window: until_first_finish
