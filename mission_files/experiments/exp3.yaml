# Experiment 3 (docs/experiments.md): two formations meeting. Guide paths crossing at mid-route at
# 0, 60, 90, 120 and 180 deg (one mission file per angle), N = 5..50 vehicles in EACH formation
# (the n axis sets every formation's count). Metric window and geometry: the mission files.
version: 1
name: exp3
description: >-
  Experiment 3: two formations of N = 5..50 vehicles each, guide paths crossing at mid-route
  at 0 (merging side by side), 60, 90, 120 and 180 deg (head-on).
missions: [exp3_angle000.yaml, exp3_angle060.yaml, exp3_angle090.yaml, exp3_angle120.yaml,
           exp3_angle180.yaml]
axes:
  n: [5, 10, 20, 30, 40, 50]
reps: 30
seed: 3
metrics: [AMD, ART_s_per_km, AVCR, AVIR, AWR, AESR, collisions]
figures: [phase_curves, trajectories, size]
trajectory_cells: {n: [20]}     # Fig. 12: the encounter of two formations of 20
quick:
  missions: [exp3_angle090.yaml, exp3_angle180.yaml]
  axes: {n: [5, 20]}
  reps: 2
