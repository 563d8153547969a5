# Ours w/o C_sparse (paper Table II): keypoint pairs by generic-feature similarity (FPFH, for DINOv2)
# instead of mutual nearest neighbours closer than tau.
label: Ours w/o C_sparse
group: ablation
overrides:
  sparse:
    selection: generic
