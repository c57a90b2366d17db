# Experiment 5: robustness to disturbance on a closed circular track with vehicles joining.
# Choices the paper leaves open (explained in docs/experiments.md):
# - Track. The paper's circle: centre (N 150, E 150) m, radius 100 m, as a closed polyline of
#   120 vertices every 3 deg (628.2 m against 628.3 m for the true circle), flown clockwise
#   as seen from above on a north-up map (west point -> north point -> east point -> south
#   point), lap after lap (loop: true). Its first vertex is the west point (N 150, E 50), where
#   the lead-in ends, so a joining vehicle starts its lap there (a loop only looks half a lap
#   ahead, so the closing points just behind the west point are not consumed on joining).
# - Lead-in. A separate open guide path, 200 m due north from (N -50, E 50) to the west point,
#   ending tangent to the circle in the clockwise direction. The trigger-driven event "join"
#   fires at its last-but-one trigger point (index 19 of 21; consumed about 50 m before the
#   west point) and switches the vehicle to the circle (its trigger state restarts there).
#   The lead-in runs just outside the circle's south-west arc, so joining vehicles merge
#   into the circulating traffic.
# - Vehicles start outside the circle: a spawn disc of radius 20 m at the lead-in start
#   (212 m from the centre). They appear one at a time, every 5 s (spawn.join_interval_s),
#   so new vehicles keep joining while the others circle: with N vehicles the last one
#   appears at 5 (N - 1) s (45 s for N = 10, 145 s for N = 30). N (vehicles.count) is set by
#   the experiment runner or --n.
# - Disturbance (sim.disturbance, 0 / 0.05 / 0.10 / 0.15 x Vmax) and the PF/PU variants
#   (sim.param_update_period_s: null = PF) are set by the experiment runner; 0 / null here.
# - sim.window "all" after a 20 s warm-up: nobody finishes a loop, so the metric window is the
#   whole run; 300 s is about four laps at 7-10 m/s. Trigger points every 10 m (63 on the
#   circle), limits drawn in [7, 10], Table 1 FCM parameters.
version: 1
name: exp5_circle
description: >-
  Experiment 5, clockwise closed circular track (centre N 150 E 150, radius 100 m) flown lap
  after lap; vehicles join one by one through a 200 m lead-in from outside the circle.
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
rate_hz: 10
guide_paths:
  - name: lead_in
    points_ne_m: [[-50, 50], [150, 50]]
    trigger_spacing_m: 10
  - name: circle            # clockwise from the west point; the closing segment is implied
    loop: true
    trigger_spacing_m: 10
    points_ne_m: [
      [150, 50], [155.234, 50.137], [160.453, 50.548], [165.643, 51.231], [170.791, 52.185], [175.882, 53.407],
      [180.902, 54.894], [185.837, 56.642], [190.674, 58.645], [195.399, 60.899], [200, 63.397], [204.464, 66.133],
      [208.779, 69.098], [212.932, 72.285], [216.913, 75.686], [220.711, 79.289], [224.314, 83.087], [227.715, 87.068],
      [230.902, 91.221], [233.867, 95.536], [236.603, 100], [239.101, 104.601], [241.355, 109.326], [243.358, 114.163],
      [245.106, 119.098], [246.593, 124.118], [247.815, 129.209], [248.769, 134.357], [249.452, 139.547], [249.863, 144.766],
      [250, 150], [249.863, 155.234], [249.452, 160.453], [248.769, 165.643], [247.815, 170.791], [246.593, 175.882],
      [245.106, 180.902], [243.358, 185.837], [241.355, 190.674], [239.101, 195.399], [236.603, 200], [233.867, 204.464],
      [230.902, 208.779], [227.715, 212.932], [224.314, 216.913], [220.711, 220.711], [216.913, 224.314], [212.932, 227.715],
      [208.779, 230.902], [204.464, 233.867], [200, 236.603], [195.399, 239.101], [190.674, 241.355], [185.837, 243.358],
      [180.902, 245.106], [175.882, 246.593], [170.791, 247.815], [165.643, 248.769], [160.453, 249.452], [155.234, 249.863],
      [150, 250], [144.766, 249.863], [139.547, 249.452], [134.357, 248.769], [129.209, 247.815], [124.118, 246.593],
      [119.098, 245.106], [114.163, 243.358], [109.326, 241.355], [104.601, 239.101], [100, 236.603], [95.536, 233.867],
      [91.221, 230.902], [87.068, 227.715], [83.087, 224.314], [79.289, 220.711], [75.686, 216.913], [72.285, 212.932],
      [69.098, 208.779], [66.133, 204.464], [63.397, 200], [60.899, 195.399], [58.645, 190.674], [56.642, 185.837],
      [54.894, 180.902], [53.407, 175.882], [52.185, 170.791], [51.231, 165.643], [50.548, 160.453], [50.137, 155.234],
      [50, 150], [50.137, 144.766], [50.548, 139.547], [51.231, 134.357], [52.185, 129.209], [53.407, 124.118],
      [54.894, 119.098], [56.642, 114.163], [58.645, 109.326], [60.899, 104.601], [63.397, 100], [66.133, 95.536],
      [69.098, 91.221], [72.285, 87.068], [75.686, 83.087], [79.289, 79.289], [83.087, 75.686], [87.068, 72.285],
      [91.221, 69.098], [95.536, 66.133], [100, 63.397], [104.601, 60.899], [109.326, 58.645], [114.163, 56.642],
      [119.098, 54.894], [124.118, 53.407], [129.209, 52.185], [134.357, 51.231], [139.547, 50.548], [144.766, 50.137]
    ]
formations:
  - name: alpha
    altitude_m: 30
    guide_path: lead_in
    end_action: hold
    vehicles: {count: 10, vmax_mps: [7, 10], amax_mps2: [7, 10]}
    spawn:
      center_ne_m: [-50, 50]  # the lead-in start, outside the circle
      radius_m: 20
      min_spacing_m: 3
      speed_mps: [0, 3]
      start_s: 0
      join_interval_s: 5      # a new vehicle every 5 s
events:
  - name: join              # onto the circle at the lead-in's last-but-one trigger point
    when: {guide_path: lead_in, trigger_index: 19}
    select: {formation: alpha}
    set: {guide_path: circle}
sim:
  duration_s: 300
  warmup_s: 20
  seed: 1
  window: all
  disturbance: 0              # set by the experiment runner: 0, 0.05, 0.10, 0.15
  param_update_period_s: null # PF; the runner sets a period for PU
