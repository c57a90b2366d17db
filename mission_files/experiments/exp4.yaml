# Experiment 4 (docs/experiments.md): separation and combination on a hexagon map, three formations
# of N = 10..50 each (the n axis sets every formation that starts with vehicles; the formations
# that start empty and are filled by the splits stay empty). Splits and merges are mission
# events (exp4_hexagon.yaml) decided per vehicle from the task seed.
version: 1
name: exp4
description: >-
  Experiment 4: three formations of N = 10..50 vehicles on a hexagon map with three splits and
  three combinations; collisions and escape triggers per time phase.
missions: [exp4_hexagon.yaml]
axes:
  n: [10, 20, 30, 40, 50]
reps: 30
seed: 4
metrics: [collisions, escapes, AMD, AWR, AESR, AVIR, run_time_s]
figures: [escape_phases, trajectories, size]
trajectory_cells: {n: [10, 30]}   # Figs. 16/19
quick:
  axes: {n: [5, 10]}
  reps: 2
