# Dense-model training (smdjax.dense.train.train_all). The values below reproduce the committed
# checkpoint smdjax/dense/checkpoints/default (trained on the shared 2-core CPU, see docs/dense.md):
#   python experiments/train_dense.py --config-name train
# Override anything on the command line, e.g. finetune.steps=2000 student_network.preset=small.
workdir: ${oc.env:HOME}/.cache/smdjax/dense/runs/default
data_dir: null          # null: ~/.cache/smdjax/dense/<data key> (or $SMDJAX_DENSE_CACHE/<key>)
stages: [teacher, distill, finetune]
export: null            # copy the fine-tuned model here when set (e.g. smdjax/dense/checkpoints/default)
progress: true
train:
  seed: 0
  checkpoint_every: 100
  log_every: 10
  data:
    families: [bag, shirt, backpack]
    train_objects: 6
    novel_objects: 2
    flat_per_object: 10
    mild_per_object: 10
    train_per_object: 30
    test_per_object: 4
    num_points: 512
    image_width: 64
    image_height: 64
    views: 2
    depth_noise_std: 0.002
    mesh_spacing: 0.035
    seed: 0
  teacher_network: {preset: thin}
  student_network: {preset: thin}
  teacher: {steps: 400, batch_size: 2, learning_rate: 0.001, warmup_steps: 30}
  distill: {steps: 300, batch_size: 2, learning_rate: 0.001, warmup_steps: 30}
  finetune: {steps: 1200, batch_size: 2, learning_rate: 0.001, warmup_steps: 50}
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
