# Keypoint transfer to held-out shapes (smdjax.dense.keypoint_eval.run; docs/dense.md "Results"):
#   python experiments/eval_dense.py
# checkpoint: "default" (the committed one) or a checkpoint folder. The demonstration instance
# (demo_seed, at rest) is transferred to the held-out instances `seeds` in their committed simulated
# states (smdjax/dense/eval_states/); max_states: states per instance, evenly spread over the kinds
# (null: all 16, 48 states a family, about 6 minutes on a 2-core CPU with one view; 6: 18 states).
# hidden: the placement of the
# keypoints hidden in the demonstration, "surface" (the agent's), "lowest", "offset" or "offset_pooled" (a
# model with the layer-offset head, e.g. smdjax/dense/checkpoints/sim_gpu_offset48; docs/dense.md "Results").
# hidden_from: which demonstration keypoints count as hidden: "cloud" (farther than 1.5 cm from the
# demonstration's observed cloud) or "mesh" (behind the demonstration object's own surface from every
# task camera; catches a flat bag's bottom layer 4 mm under the top).
# yaw_views_deg: yaw angles [deg] of the views of every cloud whose embeddings are averaged (e.g.
# [-10, 0, 10]; [] one view; models without normal features).
# views: the cameras, "episode" (the default views plus the task's own, what the agent sees) or "default"
# (the two default views only: the earlier records' protocol). voxel: edge [m] of the voxel filter of the
# deformable's clouds before the dense model (0: none). The best configuration measured:
#   python experiments/eval_dense.py checkpoint=smdjax/dense/checkpoints/sim_gpu_offset48 \
#     hidden=offset_pooled hidden_from=mesh "yaw_views_deg=[-10,0,10]" voxel=0.015
# states_dir: null (the committed held-out states) or "cache" (smdjax.dense.sim_states' cache, simulated
# when missing: for development seeds, e.g. seeds=[500,501]).
checkpoint: default
tasks: [racket, peanuts, hanger, book]
demo_seed: 0
seeds: [10000, 10001, 10002]
max_states: null
output: outputs/dense_eval.json
progress: true
hidden: surface
hidden_from: cloud
yaw_views_deg: []
views: episode
voxel: 0.0
states_dir: null
