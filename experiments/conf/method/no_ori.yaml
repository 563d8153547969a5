# Ours w/o c_ori (paper Table II): the directional keypoint cost removed.
label: Ours w/o c_ori
group: ablation
overrides:
  optim:
    w_ori: 0.0
