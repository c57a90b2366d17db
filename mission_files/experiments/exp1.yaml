# Experiment 1 (docs/experiments.md): three kinds of guide path, one formation, N = 10..100.
# The paper's Table 4 is the calibration anchor (docs/experiments.md puts our numbers beside it).
# Metrics drop the first 20 s and end when the first vehicle finishes (the missions' sim section).
version: 1
name: exp1
description: >-
  Experiment 1: straight (0 deg), folded (60 deg corners) and sine (180 deg) guide paths,
  one formation of N = 10..100 vehicles, 30 repetitions per cell.
missions: [exp1_straight.yaml, exp1_folded.yaml, exp1_sine.yaml]
axes:
  n: [10, 20, 30, 40, 50, 60, 70, 80, 90, 100]
reps: 30
seed: 1
metrics: [AMD, AVIR, run_time_s, collisions, max_path_deviation_m, ART_s_per_km]
figures: [trajectories, size]
trajectory_cells:       # Fig. 8: one small, one middle and the largest formation per path
  n: [10, 50, 100]
quick:
  axes: {n: [10, 30]}
  reps: 2
