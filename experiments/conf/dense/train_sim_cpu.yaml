# The committed checkpoint's recipe on a CPU (docs/dense.md "Training"): the previous GPU-trained
# SMALL model fine-tuned on the four task families (their own objects, procedural task-like states
# and states simulated by smdjax.dense.sim_states for task seeds 0-2, seen by the task cameras),
# with the blocked (parallel) FPS sampler. Before running, copy the previous model (git history of
# smdjax/dense/checkpoints/default) to <workdir>/distill/model and set "sampler": "blocked" in its
# model.json network entry; the committed model is two such rounds (the second starting from the
# first's finetune/model; learning rate 3e-4 then 2e-4, max_seconds 1500 then 840).
#   python experiments/train_dense.py --config-name train_sim_cpu
workdir: ${oc.env:HOME}/.cache/smdjax/dense/runs/sim_cpu
data_dir: null
stages: [finetune]
export: null
progress: true
train:
  seed: 0
  checkpoint_every: 100
  log_every: 10
  data:
    families: [racket, peanuts, hanger, book]
    train_objects: 12
    novel_objects: 2
    flat_per_object: 1
    mild_per_object: 1
    train_per_object: 12
    test_per_object: 2
    num_points: 512
    image_width: 64
    image_height: 64
    views: 2
    train_level: task
    test_level: task
    yaw_range_deg: 15.0
    task_yaw_range_deg: 15.0
    bag_puff_range: [0.004, 0.05]
    camera_jitter: 0.05
    occluder_prob: 0.5
    sim_views: 2
  teacher_network: {preset: small, canonical_frame: false}
  student_network: {preset: small, canonical_frame: false, sampler: blocked}
  finetune: {steps: 800, batch_size: 2, learning_rate: 0.0003, warmup_steps: 20, max_seconds: 1500}
  loss: {layer_aware: true, rotation: yaw, rotation_yaw_deg: 15.0, co_mode: skeleton}
