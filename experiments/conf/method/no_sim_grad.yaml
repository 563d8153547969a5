# Ours w/o simulation gradient (beyond the paper): the rollout still runs, but the gradient flows
# only through the rigid keypoints k_r = phi_r(P_ee), not through the simulated deformable ones.
label: Ours w/o sim. gradient
group: ablation
overrides:
  optim:
    through_simulation: false
