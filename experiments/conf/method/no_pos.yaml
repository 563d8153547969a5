# Ours w/o c_pos (paper Table II): the positional keypoint cost removed.
label: Ours w/o c_pos
group: ablation
overrides:
  optim:
    w_pos: 0.0
