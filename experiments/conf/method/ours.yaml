# Ours: C_sparse + C_dense, waypoints optimised by gradient through the soft-body rollout (the episode's defaults).
label: Ours
group: baseline
overrides: {}
