# Sampling: the same waypoints, rollouts and loss as Ours, optimised by the cross-entropy method
# (a population of 32 worlds in one batched rollout per iteration, no gradients).
label: CEM sampling
group: baseline
overrides:
  optim:
    method: cem
    restarts: 32
