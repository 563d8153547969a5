# Keypoint transfer to held-out shapes (smdjax.dense.keypoint_eval.run; docs/dense.md "Results"):
#   python experiments/eval_dense.py
# checkpoint: a checkpoint folder or the name of a packaged one (smdjax/dense/checkpoints/): the default is
# the best measured, sim_gpu_offset96 (a model with the layer-offset head); "default" is the one the episodes'
# tracker loads. The demonstration instance (demo_seed, at rest) is transferred to the held-out instances
# `seeds` in their committed simulated states (smdjax/dense/eval_states/); max_states: states per instance,
# evenly spread over the kinds (null: all 16, 48 states a family, about 6 minutes on a 2-core CPU; 6: 18 states).
# hidden, hidden_from, yaw_views_deg, voxel: "auto" (the default) takes the values the checkpoint's
# confidence was calibrated with (its model.json "calibration"; without one: surface, cloud, [], 0).
# hidden: the placement of the keypoints hidden in the demonstration, "surface" (the agent's), "lowest",
# "offset" or "offset_pooled" (models with the layer-offset head). hidden_from: which demonstration
# keypoints count as hidden: "cloud" (farther than 1.5 cm from the demonstration's observed cloud) or
# "mesh" (behind the demonstration object's own surface from every task camera; catches a flat bag's
# bottom layer 4 mm under the top) or "layers" (those and the keypoints whose nearest observed points lie
# on another layer of the demonstration's cloth: a bag's bottom layer at its open edge). yaw_views_deg: yaw angles [deg] of the views of every cloud whose
# embeddings are averaged (e.g. [-10, 0, 10]; [] one view). voxel: edge [m] of the voxel filter of the
# deformable's clouds before the dense model (0: none).
# views: the cameras, "episode" (the default views plus the task's own, what the agent sees) or "default"
# (the two default views only: the earlier records' protocol). The agent's own checkpoint and rule:
#   python experiments/eval_dense.py checkpoint=default hidden=surface hidden_from=cloud "yaw_views_deg=[]" voxel=0
# states_dir: null (the committed held-out states) or "cache" (smdjax.dense.sim_states' cache, simulated
# when missing: for development seeds, e.g. seeds=[500,501]).
checkpoint: sim_gpu_offset96
tasks: [racket, peanuts, hanger, book]
demo_seed: 0
seeds: [10000, 10001, 10002]
max_states: null
output: outputs/dense_eval.json
progress: true
hidden: auto
hidden_from: auto
yaw_views_deg: auto
views: episode
voxel: auto
states_dir: null
