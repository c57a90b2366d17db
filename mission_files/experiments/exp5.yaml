# Experiment 5 (docs/experiments.md): robustness to disturbance on the closed circular track.
# Velocity disturbance maxima 0, 5, 10 and 15 % of Vmax (sim.disturbance), crossed with the two
# variants: PF, parameters fixed; PU, every vehicle's Vmax/Amax redrawn within its range every
# 30 s (sim.param_update_period_s, delivered as a task-controller update). The period is our
# choice (the paper does not give one): several updates per lap (a lap of 628 m takes 65-90 s).
version: 1
name: exp5
description: >-
  Experiment 5: closed circular guide path with a lead-in and vehicles joining over time;
  velocity disturbance of 0, 5, 10, 15 % of Vmax; parameters fixed (PF) or updated (PU).
missions: [exp5_circle.yaml]
axes:
  n: [40]        # 40 vehicles joining one every 5 s: the track fills to about 16 m apart
  sim.disturbance: [0.0, 0.05, 0.10, 0.15]
variants:
  - name: PF
    set: {sim.param_update_period_s: null}
  - name: PU
    set: {sim.param_update_period_s: 30}
reps: 30
seed: 5
metrics: [AMD, AWR, AVIR, collisions, escapes]
figures: [trajectories, time_curves]
trajectory_cells: {sim.disturbance: [0.0, 0.15]}
quick:
  axes: {n: [10], sim.disturbance: [0.0, 0.15]}
  reps: 2
  duration_s: 120
