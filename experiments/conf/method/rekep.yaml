# Annot. ReKep (paper Table I, "wholly sparse"): the same C_sparse constraints given as annotation,
# ReKep's solver (dual_annealing maxfun 5000 + SLSQP maxiter 200) over the subgoal pose with the
# deformable keypoints held where last seen (no physics), tracking by generic features (FPFH, for DINOv2).
label: Annot. ReKep
group: baseline
overrides:
  optim:
    method: rekep
  observation:
    tracker:
      keypoints: generic
