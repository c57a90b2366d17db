# Experiment 4: separation and combination on a hexagon map.
# Choices the paper leaves open (explained in docs/experiments.md):
# - Map. A regular hexagon of circumradius 200 m (edges 200 m) centred on the origin, with
#   vertices W (N 0, E -200), NW (173, -100), NE (173, 100), E (0, 200), SE (-173, 100)
#   and SW (-173, -100). Traffic flows west to east. Three start points lie outside the
#   west half on the spokes through W, NW and SW: S1 150 m west of W, S2 350 m out from NW
#   and S3 350 m out from SW. Three targets lie 150 m out on the spokes through NE (T1),
#   E (T2) and SE (T3). Every edge of the hexagon is flown.
# - Formations. alpha starts at S1, bravo at S2, charlie at S3 (N vehicles each, set by the
#   experiment runner or --n). alpha_low, delta and echo start empty (count: 0, kept at 0 by
#   --n): they are the destinations of the splits and are filled in flight by the events.
# - Splits and merges are trigger-driven events: each fires for a vehicle at the tick it
#   consumes the trigger point at that vertex (Rtp = 50 m, so about 50 m before it), and
#   changes its formation and guide path, the task controller's update (FCS_FORM, FCS_PATH).
#   1 split_W   (left separation point): each alpha vehicle moves to alpha_low and the lower
#               edge W-SW with probability 1/2 (two halves, equal probability).
#   2 merge_NW  the rest of alpha joins bravo at NW and follows bravo's path NW-NE-T1.
#   3 merge_SW  alpha_low joins charlie at SW and follows charlie's path SW-SE-T3.
#   4 split_NE  each bravo vehicle goes toward target 2 (formation delta, NE-E-T2) with
#               probability 1/3; the others go on to T1.
#   5 split_SE  each charlie vehicle goes toward target 2 (formation echo, SE-E) with
#               probability 1/3; the others go on to T3.
#   6 merge_E   echo joins delta at E, and both fly E-T2.
#   Three splits, three combinations. On average 1.5 N vehicles reach NE and SE, and each
#   target receives N vehicles (T2: N/2 + N/2).
# - Timing. S1-W-NW (150 + 200 m) equals S2-NW (350 m), and the same holds for charlie, so
#   the groups that merge at NW and SW arrive there together; the geometry is symmetric about
#   the west-east axis, so the two streams toward target 2 also meet at E together.
# - Same altitude (30 m) for all formations: merges and splits happen in one plane.
# - Spawn discs of radius 40 m at S1, S2, S3 (as in Experiment 1); limits drawn in [7, 10];
#   trigger points every 10 m; Table 1 FCM parameters.
# - Metric window "all" after a 20 s warm-up: the first vehicles finish (at T1 and T3,
#   700 m) while the target-2 streams are still merging at E (900 m), so a window ending at
#   the first finish would cut off the third combination. Collisions and escapes are counted
#   over the whole run anyway.
version: 1
name: exp4_hexagon
description: >-
  Experiment 4, hexagon map (edges 200 m): three formations from S1, S2, S3 split at W, NE and
  SE and merge at NW, SW and E on their way to targets T1, T2, T3.
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
rate_hz: 10
guide_paths:
  - name: a_upper           # S1 -> W -> NW (alpha); W is trigger point 15, NW point 35 (last)
    points_ne_m: [[0, -350], [0, -200], [173.205, -100]]
    trigger_spacing_m: 10
  - name: a_lower           # W -> SW (alpha_low); SW is point 20 (last)
    points_ne_m: [[0, -200], [-173.205, -100]]
    trigger_spacing_m: 10
  - name: b_to_t1           # S2 -> NW -> NE -> T1 (bravo); NW point 35, NE point 55
    points_ne_m: [[476.313, -275], [173.205, -100], [173.205, 100], [303.108, 175]]
    trigger_spacing_m: 10
  - name: c_to_t3           # S3 -> SW -> SE -> T3 (charlie); SW point 35, SE point 55
    points_ne_m: [[-476.313, -275], [-173.205, -100], [-173.205, 100], [-303.108, 175]]
    trigger_spacing_m: 10
  - name: ne_to_t2          # NE -> E -> T2 (delta); E is point 20
    points_ne_m: [[173.205, 100], [0, 200], [0, 350]]
    trigger_spacing_m: 10
  - name: se_to_e           # SE -> E (echo); E is point 20 (last)
    points_ne_m: [[-173.205, 100], [0, 200]]
    trigger_spacing_m: 10
formations:
  - name: alpha
    altitude_m: 30
    guide_path: a_upper
    vehicles: {count: 10, vmax_mps: [7, 10], amax_mps2: [7, 10]}
    spawn: {center_ne_m: [0, -350], radius_m: 40, min_spacing_m: 3, speed_mps: [0, 3]}
  - name: bravo
    altitude_m: 30
    guide_path: b_to_t1
    vehicles: {count: 10, vmax_mps: [7, 10], amax_mps2: [7, 10]}
    spawn: {center_ne_m: [476.313, -275], radius_m: 40, min_spacing_m: 3, speed_mps: [0, 3]}
  - name: charlie
    altitude_m: 30
    guide_path: c_to_t3
    vehicles: {count: 10, vmax_mps: [7, 10], amax_mps2: [7, 10]}
    spawn: {center_ne_m: [-476.313, -275], radius_m: 40, min_spacing_m: 3, speed_mps: [0, 3]}
  - name: alpha_low         # empty at start: alpha's lower half after split_W
    altitude_m: 30
    guide_path: a_lower
    vehicles: {count: 0}
    spawn: {center_ne_m: [0, -200], radius_m: 0}
  - name: delta             # empty at start: bravo's share toward target 2 after split_NE
    altitude_m: 30
    guide_path: ne_to_t2
    vehicles: {count: 0}
    spawn: {center_ne_m: [173.205, 100], radius_m: 0}
  - name: echo              # empty at start: charlie's share toward target 2 after split_SE
    altitude_m: 30
    guide_path: se_to_e
    vehicles: {count: 0}
    spawn: {center_ne_m: [-173.205, 100], radius_m: 0}
events:
  - name: split_W           # the left separation point: two halves with equal probability
    when: {guide_path: a_upper, trigger_index: 15}
    select: {formation: alpha, probability: 0.5}
    set: {formation: alpha_low, guide_path: a_lower}
  - name: merge_NW
    when: {guide_path: a_upper, trigger_index: 35}
    select: {formation: alpha}
    set: {formation: bravo, guide_path: b_to_t1}
  - name: merge_SW
    when: {guide_path: a_lower, trigger_index: 20}
    select: {formation: alpha_low}
    set: {formation: charlie, guide_path: c_to_t3}
  - name: split_NE          # toward target 2 with probability 1/3
    when: {guide_path: b_to_t1, trigger_index: 55}
    select: {formation: bravo, probability: 0.3333333333333333}
    set: {formation: delta, guide_path: ne_to_t2}
  - name: split_SE          # toward target 2 with probability 1/3
    when: {guide_path: c_to_t3, trigger_index: 55}
    select: {formation: charlie, probability: 0.3333333333333333}
    set: {formation: echo, guide_path: se_to_e}
  - name: merge_E
    when: {guide_path: se_to_e, trigger_index: 20}
    select: {formation: echo}
    set: {formation: delta, guide_path: ne_to_t2}
sim:
  duration_s: 300           # ample: the longest route (S to T2) is 900 m, about 130 s
  warmup_s: 20
  seed: 1
  window: all
