# Sampling: the same waypoints, rollouts and loss as Ours, optimised by the cross-entropy method
# (a population of 32 worlds in one batched rollout per iteration, no gradients).
# Sampling std and momentum chosen on development racket seeds 1-2 (docs/performance.md, "Gradient
# vs sampling"): 0.25 m / 0.3 rad per waypoint offset, half of the old mean and std kept per update
# (the first setting, 0.03 m / 0.15 rad and momentum 0.2, collapsed before moving the tool).
label: CEM sampling
group: baseline
overrides:
  optim:
    method: cem
    restarts: 32
    cem_std_position: 0.25
    cem_std_rotation: 0.3
    cem_momentum: 0.5
