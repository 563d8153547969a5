# Ours w/o C_dense (paper Table II): keypoints tracked by frame-to-frame generic-feature matching
# (FPFH, for DINOv2) instead of C_dense.
label: Ours w/o C_dense
group: ablation
overrides:
  observation:
    tracker:
      keypoints: generic
