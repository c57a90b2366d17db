# Experiment 2 (docs/experiments.md): convergence speed. Straight path, N = 10..100, the first 200 s.
# The straight mission of Experiment 1 with its path lengthened to 2500 m, so that no vehicle
# reaches the end (and leaves the airspace) within the 200 s: every curve covers the whole
# period. Metrics from t = 0 (no warm-up: the start-up transient is what is measured), window
# "all", no early stop. "Settled" is defined once in sitl_harness/experiment.py: the earliest
# time from which every rolling 10 s window of the 1 s-mean curve has a spread of at most 2 %
# of the curve's range over the 200 s (settle_*_s columns; NaN: not settled by 200 s).
version: 1
name: exp2
description: >-
  Experiment 2: convergence of AMD, AVCR and AVIR over the first 200 s on a straight path,
  one formation of N = 10..100 vehicles; settling time of each metric.
missions: [exp1_straight.yaml]
set:
  guide_paths.0.points_ne_m: [[0, 0], [2500, 0]]
  sim.warmup_s: 0
  sim.window: all
  sim.stop_when_finished: false
duration_s: 200
axes:
  n: [10, 20, 30, 40, 50, 60, 70, 80, 90, 100]
reps: 30
seed: 2
metrics: [settle_AMD_s, settle_AVCR_s, settle_AVIR_s, AMD, AVCR, AVIR]
figures: [time_curves, trajectories]
trajectory_cells: {n: [50]}
quick:
  axes: {n: [10, 50]}
  reps: 2
