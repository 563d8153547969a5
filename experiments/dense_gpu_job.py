"""One self-contained dense-model job: generate data, train the three stages, evaluate, time.

Meant for one device call (no Hydra needed; plain JSON/YAML config). Writes into ``--out``:
``job.log`` (stdout), ``eval.json`` (table on the task test sets and on the harder ``full`` test
sets, for xyz / teacher / distilled / fine-tuned / the previously committed checkpoint),
``speed.json`` (embed timings on this machine, training steps/s), ``models.tar`` (the three
exported stage models with their histories and loss curves) and ``finetune/`` (the exported
fine-tuned model, the candidate for ``smdjax/dense/checkpoints/default``).

    python experiments/dense_gpu_job.py --config experiments/conf/dense/train_task.yaml --out /tmp/dense_job
    python experiments/dense_gpu_job.py --config experiments/conf/dense/train_task.yaml --out /tmp/smoke --smoke
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import tarfile
import time
from pathlib import Path


def _load_config(path: Path) -> dict:
    import yaml

    cfg = yaml.safe_load(path.read_text())
    return cfg


def test_sets(data_cfg, workers: int, progress: bool) -> dict:
    """Only the two test splits of ``data_cfg`` (no training splits generated)."""
    from smdjax.dense import data as data_lib

    return {s: data_lib.generate_split(data_cfg, s, progress, workers) for s in ("test_seen", "test_novel")}


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--workdir", type=Path, default=Path("/tmp/dense_run"))
    p.add_argument("--cache", type=Path, default=Path("/tmp/dense_cache"))
    p.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 2))
    p.add_argument("--smoke", action="store_true", help="tiny data and a few steps (CPU check)")
    p.add_argument("--skip-previous", action="store_true", help="do not evaluate the committed checkpoint")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("SMDJAX_DENSE_CACHE", str(args.cache))
    os.environ["SMDJAX_DENSE_WORKERS"] = str(args.workers)

    import jax

    from smdjax.dense import evaluate as ev
    from smdjax.dense import train as train_lib
    from smdjax.dense.checkpoint import DEFAULT_CHECKPOINT, load_model

    t_job = time.time()
    cfg = _load_config(args.config)
    train = cfg["train"]
    if args.smoke:
        train["data"].update(train_objects=2, novel_objects=1, flat_per_object=2, mild_per_object=2,
                             train_per_object=3, test_per_object=2, num_points=128)  # fmt: skip
        for st in ("teacher", "distill", "finetune"):
            train[st].update(steps=3, batch_size=2, warmup_steps=1, max_seconds=None)
        for net in ("teacher_network", "student_network"):
            train[net] = {"preset": "tiny", "canonical_frame": False}
    print("devices", jax.devices(), flush=True)
    t = time.time()
    if args.workdir.exists():
        shutil.rmtree(args.workdir)
    out = train_lib.train_from_config(
        {"workdir": str(args.workdir), "stages": list(train_lib.STAGES), "progress": False, "train": train}
    )
    train_s = time.time() - t
    print(f"training done in {train_s:.0f} s", flush=True)

    # evaluation: task test sets (the run's data) and the harder 'full' sets of the same objects
    train_cfg = train_lib.train_config_from_dict(train)
    data_task = train_cfg.data
    data_full = dataclasses.replace(data_task, train_level="full", test_level="full")
    methods = {"xyz": "xyz"}
    for s in train_lib.STAGES:
        methods[s] = load_model(Path(out[s]))
    if not (args.smoke or args.skip_previous):
        methods["previous_committed"] = load_model(DEFAULT_CHECKPOINT)
    results = {}
    for name, dcfg in (("task", data_task), ("full", data_full)):
        t = time.time()
        ds = test_sets(dcfg, args.workers, False)
        results[name] = ev.evaluate_methods(methods, ds, progress=False)
        print(f"== {name} test sets ({time.time() - t:.0f} s)\n" + ev.results_table(results[name]), flush=True)
    (args.out / "eval.json").write_text(json.dumps({"results": results, "config": train}, indent=2))

    # speed on this machine
    model = methods["finetune"]
    speed = {"device": str(jax.devices()[0]), "train_seconds": train_s}
    for n in (4096, 2048, 1024):
        speed[f"embed_{n}"] = ev.embed_speed(model, n, repeats=20, max_points=None)
    hist = {}
    for s in train_lib.STAGES:
        meta = json.loads((Path(out[s]) / "model.json").read_text())["metadata"]
        hist[s] = {k: meta.get(k) for k in ("steps", "seconds", "first_step_seconds", "steps_per_second")}
        hist[s]["final_loss"] = meta.get("final_loss")
    speed["stages"] = hist
    print(json.dumps(speed, indent=2), flush=True)
    (args.out / "speed.json").write_text(json.dumps(speed, indent=2))

    shutil.copytree(out["finetune"], args.out / "finetune")
    with tarfile.open(args.out / "models.tar", "w") as tar:
        for s in train_lib.STAGES:
            d = args.workdir / s
            for f in ("model/params.npz", "model/model.json", "history.json", "loss.png"):
                if (d / f).exists():
                    tar.add(d / f, arcname=f"{s}/{f}")
    print(f"job done in {time.time() - t_job:.0f} s", flush=True)


if __name__ == "__main__":
    main()
