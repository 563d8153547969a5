# One-shot transfer sweep: python experiments/transfer_sweep.py task=racket instances=10
# Every episode option is the main job's (config.yaml, overridden the same way, e.g. optim.steps=30);
# the demonstration runs on demo.seed and the plan is executed on task seeds first_seed .. first_seed + instances - 1.
defaults:
  - config
  - _self_
instances: 10
first_seed: 1
batch: 1          # > 1: instances run this many at a time as one batched episode (same outcomes, smdjax.batched)
sweep_dir: null   # default: <output_dir>/transfer-<task>-demo<demo.seed>; reruns skip the instances already there
