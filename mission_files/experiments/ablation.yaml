# Ablation (docs/experiments.md): Experiment 5's setting, four systems switched by the core's flags.
# Noise level: 10 % of Vmax (sim.disturbance 0.10, parameters fixed), the middle of Experiment
# 5's range: strong enough that separation, escape and local interaction all have work to do,
# and the level at which the MAVLink swarm test flies Experiment 5.
version: 1
name: ablation
description: >-
  Ablation in Experiment 5's setting (disturbance 10 % of Vmax, parameters fixed): the full FCM,
  without the linear separation factor (a_i = 1), without the escape system, and without local
  interaction (no alignment, no cohesion).
missions: [exp5_circle.yaml]
axes:
  n: [40]        # as Experiment 5
set:
  sim.disturbance: 0.10
  sim.param_update_period_s: null
variants:
  - name: full
    set: {}
  - name: no_linear_separation
    set: {fcs.linear_separation: false}
  - name: no_escape
    set: {fcs.escape: false}
  - name: no_local_interaction
    set: {fcs.local_interaction: false}
reps: 30
seed: 6
metrics: [AMD, AVIR, AWR, ACR, collisions, escapes]
figures: [trajectories]
quick:
  axes: {n: [20]}
  reps: 2
  duration_s: 120
