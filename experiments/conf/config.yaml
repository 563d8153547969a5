# Main job: python experiments/optimize.py task=racket [dotted overrides, e.g. optim.steps=30]
defaults:
  - _self_
  - task: racket   # conf/task/<name>.yaml: sets `task` and that task's defaults (task=hanger picks another)
  - override hydra/job_logging: stdout

seed: 0          # execution instance (task.seed)
demo:
  seed: 0        # demonstration instance; differs from seed for one-shot transfer
  # keypoints on a novel instance (seed != demo.seed): dense (C_dense matches on the observed clouds;
  # low-confidence ones take the agent's own template order) | template (the agent's template order)
  transfer: dense
# overrides of the task's DEFAULT_CONFIG (new keys take a leading +, e.g. +task_config.subtype=badminton).
# Each instance draws its initial deformation (default pinch_drag) and its physics (physics_mismatch:
# +-30% around nominal; +task_config.physics_mismatch=false switches it off); the agent's model keeps nominal.
task_config: {}
sim:
  backend: newton
planner: offline
observation:
  seed: 0          # sensor noise / subsampling
  cameras: {}      # overrides of smdjax.observe.DEFAULT_CAMERA_CONFIG (intrinsics, views, depth_noise_std)
  tracker: {}      # overrides of smdjax.tracking.TrackerConfig (iterations, w_edge, dense: anchor|report|off, ...)
dense:
  checkpoint: null   # folder of a dense-model checkpoint (smdjax.dense.save_model); null: the committed one
sparse:
  num_rigid_keypoints: 40
  tau: 0.05
  num_pairs: 4
  selection: c_sparse   # c_sparse (the paper's) | generic (FPFH similarity, an ablation) | dense_all (every pair under tau)
closed_loop:
  horizon_frames: 30
  chunk_frames: 15
  lift_frames: 10
optim:
  steps: 40               # first plan of the interaction stage
  replan_steps: 10        # each warm-started re-plan of the closed loop
  learning_rate: 0.05
  final_learning_rate: 0.005
  num_waypoints: 3
  restarts: 2             # worlds per rollout: smoothing samples of the gradient
  smoothing_std: 0.01
  w_pos: 1.0
  w_ori: 0.1
  w_smooth: 0.05
  w_table: 50.0
  table_clearance: 0.015
  clip_norm: 1.0
  initial_guess: stay     # stay (all waypoints at the current pose) | kabsch
  through_simulation: true
  reachability: false     # add the arm's differentiable reachability cost of the waypoints (smdjax.arm)
  w_reach: 0.01
  arm_base_pose: null     # [px, py, pz, qx, qy, qz, qw] world pose of robot B's arm base; null: placed where the demonstration is reachable (smdjax.arm.place_arm_base)
  seed: 0
output_dir: outputs
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
