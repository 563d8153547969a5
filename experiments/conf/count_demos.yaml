# python experiments/count_demos.py task=racket seeds=20
defaults:
  - _self_
  - task: racket   # conf/task/<name>.yaml (a config group, as in config.yaml): task=peanuts picks another
  - override hydra/job_logging: stdout
seeds: 20
first_seed: 0
backend: newton
task_config: {}   # e.g. +task_config.initial_deformation.kind=none
output_dir: outputs
hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
