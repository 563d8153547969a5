mode: run
# Dense-model evaluation (smdjax.dense.evaluate.evaluate_run): xyz baseline, teacher, distilled,
# fine-tuned, on held-out deformations of seen objects and on held-out objects.
#   python experiments/eval_dense.py --config-name eval_run
# run_dir holds teacher/model, distill/model, finetune/model written by train_dense.py (or by
# experiments/dense_gpu_job.py --workdir); the data config is read from the fine-tuned model's
# metadata, so the test splits match training (level "task" for the committed recipe).
# checkpoint: also evaluate this exported model as "committed" (null: skip; "default": packaged one).
# levels: also evaluate on the same objects' test splits regenerated at these levels ("full":
# free 3D deformations in random poses, seen by random cameras).
run_dir: ${oc.env:HOME}/.cache/smdjax/dense/runs/task_cpu
checkpoint: default
output: ${run_dir}/eval.json
max_pairs: null
progress: true
speed: true            # also time embed() of a 4096-point cloud (see docs/dense.md "Speed")
levels: [full]
