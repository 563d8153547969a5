# The GPU recipe on the task families (docs/dense.md "Training"), one device call after the simulated states:
#   python experiments/dense_gpu_job.py --config experiments/conf/dense/train_sim_gpu.yaml --out OUT --workers 14
# (docs/gpu_runs/run_gpu_dense_sim.sh: the states, this job and the held-out evaluation on a lent machine).
# or with Hydra (one variant): python experiments/train_dense.py --config-name train_sim_gpu
# The four task families' own objects (task seeds 0-23; held-out development objects 900-902), in
# procedural task-like states and in states simulated by the project's simulator (task seeds 0-2,
# smdjax.dense.sim_states, cached before the job), seen by the task cameras with the tools in
# the way. Normal features (oriented towards the cameras; dense_gpu_job.py's `xyz` variant turns
# them off) and the blocked (parallel) FPS sampler. Stage wall-time limits 75 / 50 / 300 s.
workdir: ${oc.env:HOME}/.cache/smdjax/dense/runs/sim_gpu
data_dir: null
stages: [teacher, distill, finetune]
export: null
progress: true
train:
  seed: 0
  checkpoint_every: 1000
  log_every: 50
  data:
    families: [racket, peanuts, hanger, book]
    train_objects: 24
    novel_objects: 3
    flat_per_object: 8
    mild_per_object: 8
    train_per_object: 40
    test_per_object: 4
    num_points: 1024
    image_width: 64
    image_height: 64
    views: 2
    depth_noise_std: 0.002
    mesh_spacing: 0.035
    seed: 0
    train_level: task
    test_level: task
    yaw_range_deg: 15.0
    task_yaw_range_deg: 15.0
    bag_puff_range: [0.004, 0.05]
    camera_jitter: 0.05
    occluder_prob: 0.5
    sim_views: 6
    sim_seeds: 3
  teacher_network: {preset: small, canonical_frame: false, normal_features: true, sampler: blocked}
  student_network: {preset: small, canonical_frame: false, normal_features: true, sampler: blocked}
  teacher: {steps: 6000, batch_size: 8, learning_rate: 0.001, warmup_steps: 50, max_seconds: 75}
  distill: {steps: 4000, batch_size: 8, learning_rate: 0.001, warmup_steps: 50, max_seconds: 50}
  finetune: {steps: 30000, batch_size: 8, learning_rate: 0.001, warmup_steps: 100, max_seconds: 300}
  loss:
    temperature: 0.1
    num_queries: 128
    num_negatives: 150
    match_tol: 0.05
    negative_exclusion: 0.05
    c2f_alpha: 0.5
    c2f_beta: 0.15
    c2f_num_hard: 32
    co_weight: 1.0
    c2f_weight: 0.5
    co_mode: skeleton
    layer_aware: true
    rotation: yaw
    rotation_yaw_deg: 15.0
