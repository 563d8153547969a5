# CPU fallback of train_task.yaml (THIN network, 512 points, batch 2) for the shared 2-core CPU.
workdir: ${oc.env:HOME}/.cache/smdjax/dense/runs/task_cpu
data_dir: null
stages: [teacher, distill, finetune]
export: null
progress: true
train:
  seed: 0
  checkpoint_every: 250
  log_every: 20
  data:
    families: [bag, shirt, backpack]
    train_objects: 10
    novel_objects: 3
    flat_per_object: 10
    mild_per_object: 10
    train_per_object: 50
    test_per_object: 4
    num_points: 512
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
  teacher_network: {preset: thin, canonical_frame: false}
  student_network: {preset: thin, canonical_frame: false}
  teacher: {steps: 300, batch_size: 2, learning_rate: 0.001, warmup_steps: 20}
  distill: {steps: 200, batch_size: 2, learning_rate: 0.001, warmup_steps: 20}
  finetune: {steps: 4000, batch_size: 2, learning_rate: 0.001, warmup_steps: 50, max_seconds: 2100}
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
