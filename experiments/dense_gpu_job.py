"""One self-contained dense-model job: generate data, train variants side by side, evaluate, time.

Meant for one device call (no Hydra needed; plain YAML config). The data set is generated once
(``--workers`` processes); then each variant (``--variants``: ``normals`` = the config as written,
``xyz`` = the same with ``normal_features: false``, the ablation) trains in its own process on the
same GPU at the same time (the networks are small and latency-bound, so two share a GPU well).
Writes into ``--out``: ``job.log``, ``eval.json`` (the run's own development test sets, every
variant and stage, the xyz baseline), ``speed.json`` (``embed`` of a 4096-point cloud through the
old path, sequential FPS, and the new one, blocked FPS, on the same network, and a batch of 8
clouds) and ``<variant>.tar`` (exported models, histories, loss curves).

    python experiments/dense_gpu_job.py --config experiments/conf/dense/train_sim_gpu.yaml --out OUT
    python experiments/dense_gpu_job.py --config experiments/conf/dense/train_sim_gpu.yaml --out /tmp/smoke --smoke
    python experiments/dense_gpu_job.py --config ... --out OUT --set data.sim_seeds=12 --set finetune.max_seconds=500

``--set KEY=VALUE`` overrides one entry of the config's ``train`` section (dotted path, the value read
as YAML; every variant gets it), ``--variant-set VARIANT:KEY=VALUE`` one variant's only (two of a kind
train side by side under labels, ``--variants offset,offset-w3 --variant-set offset-w3:loss.offset_weight=3``;
the data set stays shared, so not ``data.*``), all checked before any data is made; the full config each variant
trained with is recorded in its checkpoint's metadata. ``--init-from CHECKPOINT`` fine-tunes an
exported model further instead (teacher and distillation skipped; its network must equal every
variant's student network, checked before any data is made), e.g. a committed model on more data:

    python experiments/dense_gpu_job.py --config ... --out OUT --variants offset \
        --init-from smdjax/dense/checkpoints/sim_gpu_offset --set data.sim_seeds=12 --set finetune.learning_rate=0.0003
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tarfile
import time
from pathlib import Path

VARIANTS = ("normals", "xyz", "offset")
#: Weight of the layer-offset loss in the ``offset`` variant (an offset error of 2 cm costs about
#: what L_CD does at the end of fine-tuning).
OFFSET_WEIGHT = 1.0


def _load_config(path: Path) -> dict:
    import yaml

    return yaml.safe_load(path.read_text())


def apply_overrides(train: dict, overrides: list[str]) -> dict:
    """``train`` with each ``"a.b=value"`` of ``overrides`` set (value parsed as YAML; sections created).

    Raises ``ValueError`` naming the override when it has no ``=`` or goes through a value that is
    not a section; unknown keys are caught by :func:`smdjax.dense.train.train_config_from_dict`."""
    import yaml

    train = copy.deepcopy(train)
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. data.sim_seeds=12")
        *parents, leaf = key.split(".")
        node = train
        for i, part in enumerate(parents):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {item!r}: train.{'.'.join(parents[: i + 1])} is a value, not a section")
        node[leaf] = yaml.safe_load(value)
    return train


def variant_base(variant: str) -> str:
    """The kind of ``variant``: its name up to the first ``-`` (``offset-w3`` -> ``offset``), one of :data:`VARIANTS`.

    A label after the ``-`` names a variant of the same kind with its own ``--variant-set`` overrides,
    so that two of a kind train side by side (each in its own work folder)."""
    base = variant.split("-", 1)[0]
    if base not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; known kinds: {VARIANTS} (a label may follow: offset-w3)")
    return base


def variant_overrides(variant: str, variant_sets: list[str]) -> list[str]:
    """The ``KEY=VALUE`` items of the ``NAME:KEY=VALUE`` entries of ``variant_sets`` whose ``NAME`` is ``variant``."""
    out = []
    for item in variant_sets:
        name, sep, override = item.partition(":")
        if not sep or not name:
            raise ValueError(f"--variant-set {item!r}: expected VARIANT:KEY=VALUE, e.g. offset-w3:loss.offset_weight=3")
        if name == variant:
            out.append(override)
    return out


def variant_config(cfg: dict, variant: str, smoke: bool, overrides: list[str] = ()) -> dict:
    """The train config of ``variant`` (kind :func:`variant_base`: ``xyz``: no normal features; ``offset``:
    xyz with the layer-offset head and loss, ``NetworkConfig.layer_offset``, weight :data:`OFFSET_WEIGHT`),
    then ``overrides`` (:func:`apply_overrides`; they win over the kind's settings), shrunk with ``smoke``."""
    base = variant_base(variant)
    train = copy.deepcopy(cfg["train"])
    for net in ("teacher_network", "student_network"):
        if base in ("xyz", "offset"):
            train[net] = {**train[net], "normal_features": False}
    if base == "offset":
        train["student_network"] = {**train["student_network"], "layer_offset": True}
        train["loss"] = {**train.get("loss", {}), "offset_weight": OFFSET_WEIGHT}
    train = apply_overrides(train, list(overrides))
    if smoke:
        train["data"].update(train_objects=1, novel_objects=1, flat_per_object=2, mild_per_object=2,
                             train_per_object=2, test_per_object=2, num_points=128, sim_views=1)  # fmt: skip
        for st in ("teacher", "distill", "finetune"):
            train[st].update(steps=3, batch_size=2, warmup_steps=1, max_seconds=None)
        for net in ("teacher_network", "student_network"):
            train[net] = {**train[net], "preset": "tiny"}
    return train


def train_variant(args) -> None:
    """Child process: train one variant into ``--workdir`` (the data set is already cached)."""
    from smdjax.dense import train as train_lib

    overrides = args.set + variant_overrides(args.variant, args.variant_set)
    train = variant_config(_load_config(args.config), args.variant, args.smoke, overrides)
    stages = list(train_lib.STAGES)
    if args.init_from is not None:  # the trained model stands in for the distilled one
        start = args.workdir / "distill" / "model"
        if not (start / "model.json").is_file():
            shutil.copytree(args.init_from, start, dirs_exist_ok=True)
        stages = ["finetune"]
    t = time.time()
    train_lib.train_from_config({"workdir": str(args.workdir), "stages": stages, "progress": False, "train": train})
    print(f"[{args.variant}] training done in {time.time() - t:.0f} s", flush=True)


def check_init_from(path: Path, configs: dict) -> None:
    """Raise ``ValueError`` unless ``path`` loads (checksum included) with every variant's student network.

    ``configs``: ``{variant: TrainConfig}``; every field of :class:`smdjax.dense.network.NetworkConfig`
    is compared (the checkpoint's network is the one that trains on)."""
    from smdjax.dense.checkpoint import CheckpointError, load_model

    try:
        net = load_model(path).config
    except CheckpointError as e:
        raise ValueError(f"--init-from {path}: {e}") from e
    for variant, cfg in configs.items():
        want = cfg.student_network
        diff = [f.name for f in dataclasses.fields(net) if getattr(net, f.name) != getattr(want, f.name)]
        if diff:
            raise ValueError(f"--init-from {path}: its network differs from variant {variant!r}'s in {diff}")


def speed(model, out: dict) -> None:
    """``embed`` timings of ``model`` with its own sampler and with the sequential FPS (the old path)."""
    import numpy as np
    from flax import nnx

    from smdjax.dense import embed_batch
    from smdjax.dense import evaluate as ev
    from smdjax.dense.checkpoint import flatten_params
    from smdjax.dense.network import make_network

    fps_cfg = dataclasses.replace(model.config, sampler="fps")
    fps_model = nnx.eval_shape(lambda: make_network(fps_cfg))
    graph, state = nnx.split(fps_model)
    nnx.replace_by_pure_dict(state, nnx.to_pure_dict(nnx.split(model)[1]))
    fps_model = nnx.merge(graph, state)
    assert set(flatten_params(fps_model)) == set(flatten_params(model))
    for name, m in (("blocked_fps", model), ("sequential_fps", fps_model)):
        for n in (4096, 1024):
            out[f"{name}_embed_{n}"] = ev.embed_speed(m, n, repeats=20, max_points=None)
    clouds = [np.random.default_rng(i).uniform(-0.3, 0.3, (4096, 3)).astype(np.float32) for i in range(8)]
    embed_batch(model, clouds, max_points=None)
    t = time.perf_counter()
    for _ in range(5):
        embed_batch(model, clouds, max_points=None)
    out["blocked_fps_embed_batch_8x4096_ms_per_cloud"] = 1000 * (time.perf_counter() - t) / 40


def _trained_models(args, variants) -> dict:
    """``{"<variant>/<stage>": model}`` of every stage that exported a model."""
    from smdjax.dense import train as train_lib
    from smdjax.dense.checkpoint import load_model

    models = {}
    for v in variants:
        for s in train_lib.STAGES:
            path = args.workdir / v / s / "model"
            if (path / "model.json").is_file():
                models[f"{v}/{s}"] = load_model(path)
    return models


def dev_eval(args, variants, dataset, trains) -> None:
    """Every stage of every variant and the xyz baseline on the run's own test sets -> ``eval.json``."""
    from smdjax.dense import evaluate as ev

    methods = {"xyz": "xyz", **_trained_models(args, variants)}
    ds = {s: dataset[s] for s in ("test_seen", "test_novel")}
    results = ev.evaluate_methods(methods, ds, progress=False)
    print("== development test sets\n" + ev.results_table(results), flush=True)
    (args.out / "eval.json").write_text(json.dumps({"results": results, "config": trains}, indent=2))


def timings(args, variants) -> None:
    """``embed`` timings of the committed checkpoint and the first variant's fine-tuned model -> ``speed.json``."""
    import jax

    from smdjax.dense import evaluate as ev
    from smdjax.dense.checkpoint import DEFAULT_CHECKPOINT, load_model

    timing = {"device": str(jax.devices()[0])}
    timing["previous_checkpoint_embed_4096"] = ev.embed_speed(load_model(DEFAULT_CHECKPOINT), 4096, 20, None)
    best = _trained_models(args, variants[:1]).get(f"{variants[0]}/finetune")
    if best is not None:
        speed(best, timing)
    print(json.dumps(timing, indent=2), flush=True)
    (args.out / "speed.json").write_text(json.dumps(timing, indent=2))


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--workdir", type=Path, default=Path("/tmp/dense_run"))
    p.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 2))
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--variant", default=None, help=argparse.SUPPRESS)  # child process
    p.add_argument("--smoke", action="store_true", help="tiny data and a few steps (CPU check)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override train.KEY (YAML value)")
    p.add_argument("--variant-set", action="append", default=[], metavar="VARIANT:KEY=VALUE",
                   help="override train.KEY for one variant only (after --set)")  # fmt: skip
    p.add_argument("--dev-eval", action=argparse.BooleanOptionalAction, default=True,
                   help="evaluate every stage on the run's own development test sets")  # fmt: skip
    p.add_argument("--speed", action=argparse.BooleanOptionalAction, default=True, help="time embed after training")
    p.add_argument("--init-from", type=Path, default=None, metavar="CHECKPOINT",
                   help="fine-tune this exported model further (no teacher or distillation stage)")  # fmt: skip
    args = p.parse_args()
    if args.variant is not None:
        return train_variant(args)
    args.out.mkdir(parents=True, exist_ok=True)
    os.environ["SMDJAX_DENSE_WORKERS"] = str(args.workers)
    from smdjax.dense import data as data_lib
    from smdjax.dense import train as train_lib

    t_job = time.time()
    variants = args.variants.split(",")
    try:  # every variant's config checked before any data is made
        if len(set(variants)) != len(variants):
            raise ValueError(f"--variants {args.variants}: a variant named twice (label one: offset,offset-w3)")
        unused = {i.partition(":")[0] for i in args.variant_set} - set(variants)
        if unused:
            raise ValueError(f"--variant-set names {sorted(unused)}, not in --variants {variants}")
        config = _load_config(args.config)
        trains = {}
        for v in variants:
            trains[v] = variant_config(config, v, args.smoke, args.set + variant_overrides(v, args.variant_set))
        data_cfgs = {json.dumps(t["data"], sort_keys=True) for t in trains.values()}
        if len(data_cfgs) != 1:
            raise ValueError("the variants share one data set: --variant-set may not change train.data")
        data_cfg = [train_lib.train_config_from_dict(t) for t in trains.values()][0].data
        if args.init_from is not None:
            check_init_from(args.init_from, {v: train_lib.train_config_from_dict(t) for v, t in trains.items()})
    except (TypeError, ValueError) as e:
        raise SystemExit(f"dense_gpu_job: invalid train config (--config {args.config}, --set {args.set}): {e}") from e
    t = time.time()
    dataset = data_lib.load_dataset(data_cfg, progress=False)
    print(f"data generated in {time.time() - t:.0f} s ({args.workers} workers)", flush=True)
    env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false", "XLA_PYTHON_CLIENT_MEM_FRACTION": "0.4"}
    procs = {
        v: subprocess.Popen(
            [
                sys.executable,
                __file__,
                "--config",
                str(args.config),
                "--out",
                str(args.out),
                "--workdir",
                str(args.workdir / v),
                "--variant",
                v,
            ]
            + (["--smoke"] if args.smoke else [])
            + ([f"--init-from={args.init_from}"] if args.init_from is not None else [])
            + [f"--set={o}" for o in args.set]
            + [f"--variant-set={o}" for o in args.variant_set],
            env=env,
        )  # fmt: skip
        for v in variants
    }
    failed = [v for v, pr in procs.items() if pr.wait() != 0]
    print(f"training of {variants} done in {time.time() - t_job:.0f} s; failed: {failed}", flush=True)
    for v in variants:
        with tarfile.open(args.out / f"{v}.tar", "w") as tar:
            for s in train_lib.STAGES:
                d = args.workdir / v / s
                for f in ("model/params.npz", "model/model.json", "history.json", "loss.png"):
                    if (d / f).exists():
                        tar.add(d / f, arcname=f"{v}/{s}/{f}")

    if args.dev_eval:
        dev_eval(args, variants, dataset, trains)
    if args.speed:
        timings(args, variants)
    print(f"job done in {time.time() - t_job:.0f} s", flush=True)


if __name__ == "__main__":
    main()
