# The paper's experiments (smdjax.evaluation):
#   python experiments/evaluate.py task=racket episodes=1 quick=true output_dir=DIR   every method once, quick
#   python experiments/evaluate.py task=hanger eval.methods=[ours,sampling] episodes=20
#   python experiments/evaluate.py suite=paper      the tables of docs/results.md (held-out seeds only)
# Every episode option is the main job's (config.yaml, overridden the same way, e.g. optim.steps=30);
# each method (conf/method/<name>.yaml) overrides only what it changes.
defaults:
  - config
  - method@methods.ours: ours
  - method@methods.rekep: rekep
  - method@methods.unigarment: unigarment
  - method@methods.sampling: sampling
  - method@methods.no_sparse: no_sparse
  - method@methods.no_dense: no_dense
  - method@methods.no_pos: no_pos
  - method@methods.no_ori: no_ori
  - method@methods.no_sim_grad: no_sim_grad
  - method@methods.demo_targets: demo_targets
  - _self_

suite: single        # single: eval.methods on eval.tasks (default: [task]) | paper: the grid under `paper`
episodes: 20         # instances per cell: seeds first_seed .. first_seed + episodes - 1
first_seed: 10000    # held out (>= 10000); development seeds (< 1000) may be used to tune, never for docs tables
quick: false         # true: quick_overrides and quick_task_config (few optimiser steps, a coarse cloth)
output_dir: outputs/evaluation   # episodes/, gifs/, results.json, tables.md, success_rates.png
eval:
  methods: null      # e.g. [ours,sampling]; null: every method above
  tasks: null        # suite=single: null means [task]
  workers: 2         # Ray tasks on the local cores; 0: in-process, one after another
  batch: 1           # > 1: each cell's episodes run this many at a time as one batched episode (smdjax.batched; newton)
  address: null      # a Ray cluster to join (e.g. ray://head:10001 or auto); smdjax must be installed on its nodes
  run: true          # false: only aggregate the episodes already stored
  rerun_stale: false # true: re-run stored episodes made with another config (default: refuse)
  gifs: true         # one success and one failure rollout GIF per cell
  replay_gifs: false # true: cells without their GIFs (run with gifs=false) replay one stored episode of each kind (outputs under replays/; not counted)
  docs: docs/results.md
  write_docs: null   # null: only with suite=paper (refused unless every seed is held out)
paper:
  baseline:
    methods: [ours, rekep, unigarment, sampling]
    tasks: [racket, hanger, book, peanuts]
  ablation:
    methods: [ours, no_sparse, no_dense, no_pos, no_ori, no_sim_grad, demo_targets]
    tasks: [racket, hanger]
quick_overrides:
  optim:
    steps: 2
    replan_steps: 1
  closed_loop:
    horizon_frames: 4
    chunk_frames: 2
    lift_frames: 3
quick_task_config:   # merged into task_config per task (the test suite's tiny settings)
  racket: {cell_size: 0.1, lift_frames: 6, insert_frames: 18}
  hanger: {cell_size: 0.06}
  book: {cell_size: 0.06}
  peanuts: {cell_size: 0.06}
