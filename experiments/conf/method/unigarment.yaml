# UniGarment (paper Table I, "wholly dense"): constraints from all confident dense correspondences
# between the rigid and deformable keypoints in the demonstration's final state, not the sparse subset.
label: UniGarment
group: baseline
overrides:
  sparse:
    selection: dense_all
