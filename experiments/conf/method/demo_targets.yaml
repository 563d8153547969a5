# Ours with demonstrated targets (beyond the paper): C_sparse's pairs keep their offsets and the two keypoint
# planes their relative orientation as at the demonstration's end, instead of the paper's coinciding keypoints
# and parallel planes (smdjax.costs; docs/method.md).
label: Ours + demo. targets
group: ablation
overrides:
  sparse:
    directional_target: demonstration
    positional_target: demonstration
