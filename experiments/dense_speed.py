"""Speed of the dense model on this machine: embed() of one cloud, old path beside new, and training.

    python experiments/dense_speed.py [--checkpoint DIR] [--out speed.json] [--no-train]

Embedding: median of 20 calls of :func:`smdjax.dense.embed` on a random 4096 / 2048 / 1024-point
cloud after compilation (every point embedded directly), for the checkpoint's network with the
sequential FPS (the old path) and with the blocked parallel FPS (the new one), side by side in one
process, plus :func:`smdjax.dense.embed_batch` of 8 clouds of 4096 points (per cloud).
Training: steps/s of the fine-tuning
step (L_CD + L_CO + L_C2F, fwd + bwd + AdamW) of the checkpoint's network on random clouds with
template coordinates, for triplet batches of 2 and 8, 512 points per cloud, after compilation.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def train_speed(config, batch: int, points: int, steps: int = 20) -> dict:
    import jax
    import optax
    from flax import nnx

    from smdjax.dense import train as T
    from smdjax.dense.network import make_network

    model = make_network(config, 0)
    graphdef, params = nnx.split(model)
    stage = T.StageConfig(steps=100)
    tx = T.make_optimizer(stage)
    opt = tx.init(params)
    cfg = T.LossConfig(layer_aware=True, rotation="yaw", rotation_yaw_deg=15.0)
    rng = np.random.default_rng(0)
    b = {
        "points": rng.uniform(-0.3, 0.3, (3, batch, points, 3)).astype(np.float32),
        "mask": np.ones((3, batch, points), bool),
        "template": rng.uniform(0, 1, (3, batch, points, 3)).astype(np.float32),
        "skeleton_index": rng.integers(0, points, (3, batch, 80)).astype(np.int32),
        "skeleton_valid": np.ones((3, batch, 80), bool),
    }

    @jax.jit
    def step(params, opt, key):
        def f(p):
            return T.triplet_loss(nnx.merge(graphdef, p), b, key, cfg, planar=False, with_c2f=True)

        (loss, _), g = jax.value_and_grad(f, has_aux=True)(params)
        opt[1].hyperparams["learning_rate"] = 1e-3
        u, opt = tx.update(g, opt, params)
        return optax.apply_updates(params, u), opt, loss

    t = time.perf_counter()
    params, opt, loss = step(params, opt, jax.random.key(0))
    jax.block_until_ready(loss)
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    for i in range(steps):
        params, opt, loss = step(params, opt, jax.random.key(i + 1))
    jax.block_until_ready(loss)
    dt = time.perf_counter() - t
    return {"batch_triplets": batch, "points": points, "steps_per_s": steps / dt, "compile_s": compile_s}


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--checkpoint", default="default")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--no-train", action="store_true")
    args = p.parse_args()
    import dataclasses

    import jax

    from smdjax.dense import embed_batch, load_model
    from smdjax.dense.checkpoint import with_config
    from smdjax.dense.evaluate import embed_speed

    model = load_model(args.checkpoint)
    out = {"device": str(jax.devices()[0]), "embed": {}, "train": []}
    for sampler in ("fps", "blocked"):
        m = with_config(model, dataclasses.replace(model.config, sampler=sampler))
        for n in (4096, 2048, 1024):
            out["embed"][f"{sampler}_{n}"] = embed_speed(m, n, repeats=20, max_points=None)
            print(sampler, n, json.dumps(out["embed"][f"{sampler}_{n}"]), flush=True)
        clouds = [np.random.default_rng(i).uniform(-0.3, 0.3, (4096, 3)).astype(np.float32) for i in range(8)]
        embed_batch(m, clouds, max_points=None)
        t = time.perf_counter()
        for _ in range(3):
            embed_batch(m, clouds, max_points=None)
        out["embed"][f"{sampler}_batch8x4096_ms_per_cloud"] = 1000 * (time.perf_counter() - t) / 24
        print(sampler, "batch of 8 x 4096, ms per cloud", out["embed"][f"{sampler}_batch8x4096_ms_per_cloud"])
    if not args.no_train:
        for batch in (2, 8):
            out["train"].append(train_speed(model.config, batch, 512))
            print(json.dumps(out["train"][-1]), flush=True)
    if args.out:
        args.out.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
