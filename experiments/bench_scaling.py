"""Throughput against the number of devices: dense training steps/s and MJX rollouts/s (weak scaling).

    python experiments/bench_scaling.py                          # GPUs: 1, 2, 4, 8 (those present)
    python experiments/bench_scaling.py --host-devices 4 --devices 1,2,4   # CPU host devices
    python experiments/bench_scaling.py --newton cuda:0,cuda:1   # also Newton, one process per GPU

For every device count ``n`` (those of ``--devices`` the machine has) it builds a 1-D mesh of the
first ``n`` devices (:func:`smdjax.parallel.make_mesh`) and times, after one compiling call:

* ``train``: the data-parallel dense training step (:func:`smdjax.parallel.make_data_parallel_step`,
  the step of :func:`smdjax.dense.train.run_stage`: L_CD + L_CO + L_C2F, AdamW) on a global batch of
  ``--per-device-batch * n`` synthetic triplets of ``--points`` points, network ``--network``;
* ``rollout``: a forward MJX rollout of ``--worlds-per-device * n`` worlds of a
  ``--resolution``-squared cloth patch over ``--frames`` frames (:func:`smdjax.parallel.make_sharded_rollout`);
* ``newton`` (with ``--newton DEV,DEV,..``): :func:`smdjax.parallel.run_newton_worlds` of
  ``--worlds-per-device * k`` worlds over the first ``k`` listed devices, one process each (wall
  time including process start, model build and Warp module load, so a lower bound of throughput).

The work per device is fixed (weak scaling), so linear scaling means throughput ``n`` times the
1-device value; ``efficiency = throughput(n) / (n * throughput(1))``. ``--out`` writes JSON.

CPU host devices (``--host-devices``, i.e. ``XLA_FLAGS=--xla_force_host_platform_device_count``)
are slices of the same CPU cores, so numbers measured on them are not a scaling result: they only
show that the sharded code runs and what the partitioning costs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--devices", default="1,2,4,8", help="device counts to try (those present are used)")
    p.add_argument("--host-devices", type=int, default=0, help="force this many CPU host devices (CPU only)")
    p.add_argument("--what", default="train,rollout", help="comma list of: train, rollout")
    p.add_argument("--per-device-batch", type=int, default=2, help="triplets per device per training step")
    p.add_argument("--points", type=int, default=256, help="points per cloud")
    p.add_argument("--network", default="tiny", choices=("tiny", "thin", "small"), help="dense network preset")
    p.add_argument("--worlds-per-device", type=int, default=4, help="MJX / Newton worlds per device")
    p.add_argument("--resolution", type=int, default=4, help="cloth particles per side")
    p.add_argument("--frames", type=int, default=10, help="frames per rollout")
    p.add_argument("--substeps", type=int, default=8, help="substeps per frame")
    p.add_argument("--repeats", type=int, default=5, help="timed calls (median reported)")
    p.add_argument("--newton", default="", help="comma list of Warp devices for the Newton launcher (e.g. cpu,cpu)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="", help="write the results as JSON here")
    return p.parse_args(argv)


def _median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_train(n: int, args) -> dict:
    """Median seconds of one data-parallel training step on ``n`` devices (global batch ``per_device * n``)."""
    import jax
    from flax import nnx

    from smdjax import parallel
    from smdjax.dense import train
    from smdjax.dense.network import SMALL_CONFIG, THIN_CONFIG, TINY_CONFIG, make_network

    net = {"tiny": TINY_CONFIG, "thin": THIN_CONFIG, "small": SMALL_CONFIG}[args.network]
    mesh = parallel.make_mesh(n)
    batch_size = args.per_device_batch * n
    stage = train.StageConfig(steps=1000, batch_size=batch_size)
    # the paper's sample counts, capped for small clouds (top_k needs k <= points)
    loss_cfg = train.LossConfig(
        num_queries=min(128, args.points // 2),
        num_negatives=min(150, args.points // 2),
        c2f_num_hard=min(32, args.points // 4),
    )

    def loss_fn(m, b, key, extra):
        return train.triplet_loss(m, b, key, loss_cfg, planar=False, with_c2f=True)

    batch = parallel.synthetic_triplets(batch_size, num_points=args.points, seed=args.seed)
    graphdef, params = nnx.split(make_network(net, seed=args.seed))
    tx = train.make_optimizer(stage)
    step = parallel.make_data_parallel_step(loss_fn, graphdef, tx, mesh, batch)
    state = {"params": parallel.replicate(params, mesh), "opt": None}
    state["opt"] = parallel.replicate(tx.init(state["params"]), mesh)
    batch = parallel.shard_batch(batch, mesh, 1)
    key = jax.random.key(args.seed)

    def run():
        state["params"], state["opt"], loss, _ = step(state["params"], state["opt"], batch, key)
        jax.block_until_ready(loss)

    t0 = time.perf_counter()
    run()
    compile_s = time.perf_counter() - t0
    sec = _median_seconds(run, args.repeats)
    return {
        "devices": n,
        "batch": batch_size,
        "seconds": sec,
        "steps_per_s": 1.0 / sec,
        "samples_per_s": batch_size / sec,
        "first_call_s": compile_s,
    }


def _scene(args):
    from smdjax.sim.mjx import patch_scene

    return patch_scene(resolution=args.resolution, size=0.06, height=0.012, substeps=args.substeps)


def _motion(scene, num_worlds: int, num_frames: int):
    import numpy as np

    f = np.arange(num_frames + 1)
    poses = np.zeros((num_worlds, num_frames + 1, 7), np.float32)
    poses[..., 6] = 1.0
    poses[..., 2] = 0.045 - 0.02 * f / num_frames + np.linspace(0.0, 0.01, num_worlds)[:, None]
    grasp = np.asarray(scene.grasp_indices)
    t = np.concatenate([scene.cloth.vertices[grasp], np.ones((len(grasp), 1))], axis=-1).astype(np.float32)
    return poses, np.broadcast_to(t, (num_worlds, num_frames + 1, len(grasp), 4)).copy()


def bench_rollout(n: int, args) -> dict:
    """Median seconds of one sharded MJX rollout of ``worlds_per_device * n`` worlds on ``n`` devices."""
    import jax

    from smdjax import parallel

    scene = _scene(args)
    mesh = parallel.make_mesh(n)
    num_worlds = args.worlds_per_device * n
    rollout = parallel.make_sharded_rollout(scene, num_worlds, args.frames, mesh, checkpoint=False)
    poses, targets = _motion(scene, num_worlds, args.frames)
    state = rollout.initial_state()
    poses, targets = parallel.shard_batch(poses, mesh), parallel.shard_batch(targets, mesh)
    fn = jax.jit(rollout.__call__)

    def run():
        jax.block_until_ready(fn(state, poses, targets)[1])

    t0 = time.perf_counter()
    run()
    compile_s = time.perf_counter() - t0
    sec = _median_seconds(run, args.repeats)
    return {
        "devices": n,
        "worlds": num_worlds,
        "seconds": sec,
        "rollouts_per_s": num_worlds / sec,
        "first_call_s": compile_s,
    }


def bench_newton(k: int, devices: list[str], args) -> dict:
    """Wall seconds of :func:`smdjax.parallel.run_newton_worlds` over the first ``k`` devices."""
    import numpy as np

    from smdjax import parallel

    scene = _scene(args)
    num_worlds = args.worlds_per_device * k
    poses, targets = _motion(scene, num_worlds, args.frames)
    q = np.broadcast_to(scene.cloth.vertices.astype(np.float32), (num_worlds, scene.num_particles, 3)).copy()
    t0 = time.perf_counter()
    parallel.run_newton_worlds(scene, q, np.zeros_like(q), poses, targets, devices[:k])
    sec = time.perf_counter() - t0
    return {"devices": k, "worlds": num_worlds, "seconds": sec, "rollouts_per_s": num_worlds / sec}


def add_efficiency(rows: list[dict], key: str) -> None:
    """``efficiency = rows[i][key] / (devices_i * rows[0][key] / devices_0)`` (in place)."""
    base = rows[0][key] / rows[0]["devices"]
    for r in rows:
        r["efficiency"] = r[key] / (r["devices"] * base)


def print_table(title: str, rows: list[dict], cols: list[str]) -> None:
    print(f"\n{title}")
    print("  ".join(f"{c:>14}" for c in cols))
    for r in rows:
        print("  ".join(f"{r[c]:>14.4g}" if isinstance(r[c], float) else f"{r[c]:>14}" for c in cols))


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.host_devices:
        # Must happen before JAX is imported (it fixes the device count at first use).
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={args.host_devices}".strip()
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    available = len(jax.devices())
    counts = [n for n in (int(c) for c in args.devices.split(",")) if 1 <= n <= available]
    if not counts:
        raise SystemExit(f"none of --devices {args.devices} available ({available} devices)")
    dev = jax.devices()[0]
    info = {
        "platform": dev.platform,
        "device_kind": dev.device_kind,
        "devices_available": available,
        "cpu_cores": os.cpu_count(),
        "host": platform.node(),
        "jax": jax.__version__,
        "args": vars(args),
    }
    print(json.dumps({k: v for k, v in info.items() if k != "args"}))
    if dev.platform == "cpu":
        print(
            f"NOTE: CPU host devices share the same {os.cpu_count()} cores: these numbers show that the sharded "
            "code runs and what partitioning costs; they are NOT a scaling result."
        )
    results = {"info": info}
    what = set(args.what.split(","))
    if "train" in what:
        rows = [bench_train(n, args) for n in counts]
        add_efficiency(rows, "samples_per_s")
        title = f"dense training ({args.network}, {args.per_device_batch} triplets/device, {args.points} points)"
        print_table(title, rows, ["devices", "batch", "steps_per_s", "samples_per_s", "efficiency", "first_call_s"])
        results["train"] = rows
    if "rollout" in what:
        rows = [bench_rollout(n, args) for n in counts]
        add_efficiency(rows, "rollouts_per_s")
        title = (
            f"MJX rollouts ({args.resolution}x{args.resolution} cloth, {args.frames} frames x {args.substeps} "
            f"substeps, {args.worlds_per_device} worlds/device)"
        )
        print_table(title, rows, ["devices", "worlds", "rollouts_per_s", "efficiency", "first_call_s"])
        results["rollout"] = rows
    if args.newton:
        devices = args.newton.split(",")
        rows = [bench_newton(k, devices, args) for k in range(1, len(devices) + 1)]
        add_efficiency(rows, "rollouts_per_s")
        title = "Newton, one process per device (wall time incl. process start)"
        print_table(title, rows, ["devices", "worlds", "rollouts_per_s", "efficiency", "seconds"])
        results["newton"] = rows
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)
    return results


if __name__ == "__main__":
    main()
