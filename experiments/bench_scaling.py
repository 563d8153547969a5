"""Throughput against problem size: devices (weak scaling), cloth resolution and horizon, worlds.

    python experiments/bench_scaling.py                          # GPUs: 1, 2, 4, 8 (those present)
    python experiments/bench_scaling.py --host-devices 4 --devices 1,2,4   # CPU host devices
    python experiments/bench_scaling.py --newton cuda:0,cuda:1   # also Newton, one process per GPU
    python experiments/bench_scaling.py --what growth            # Newton fwd+bwd vs particles and substeps
    python experiments/bench_scaling.py --what batched --worlds 1,16,64,256   # heterogeneous worlds
    python experiments/bench_scaling.py --what render --worlds 1,4,16          # Warp vs numpy depth camera

Problem-size tables (one device, the Warp device that follows JAX's default backend):

* ``growth``: one Newton rollout's forward+backward (``jax.value_and_grad`` through the bridge)
  against cloth resolution (``--growth-resolutions``: ``n x n`` flat cloth at a fixed 1 cm particle
  spacing, a capsule as wide as the cloth pressing and sliding over it, ``--frames`` frames) and
  against the horizon (``--growth-frames`` at ``--resolution``), each with the time ratio to the
  smallest size and the fitted exponent ``k`` of ``time ~ size^k`` (least squares in log-log; 1 is
  linear). Measured side by side in one process, so ratios hold under load.
* ``batched``: ``B`` instances of ``--task`` (seeds 0..B-1: different meshes, particle and grasp
  counts) as the worlds of one :meth:`NewtonBackend.make_batched_rollout`, forward and
  forward+backward rollouts/s, beside ``B`` copies of the seed-0 scene (``make_rollout``).
* ``render``: the default cameras on ``B`` instances' meshes, :func:`smdjax.observe.render` per
  world and camera (numpy) vs one :class:`smdjax.sim.newton_camera.WarpDepthCamera` call.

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
    p.add_argument("--what", default="train,rollout", help="comma list of: train, rollout, growth, batched, render")
    p.add_argument("--per-device-batch", type=int, default=2, help="triplets per device per training step")
    p.add_argument("--points", type=int, default=256, help="points per cloud")
    p.add_argument("--network", default="tiny", choices=("tiny", "thin", "small"), help="dense network preset")
    p.add_argument("--worlds-per-device", type=int, default=4, help="MJX / Newton worlds per device")
    p.add_argument("--resolution", type=int, default=4, help="cloth particles per side")
    p.add_argument("--frames", type=int, default=10, help="frames per rollout")
    p.add_argument("--substeps", type=int, default=8, help="substeps per frame")
    p.add_argument("--repeats", type=int, default=5, help="timed calls (median reported)")
    p.add_argument("--newton", default="", help="comma list of Warp devices for the Newton launcher (e.g. cpu,cpu)")
    p.add_argument("--growth-resolutions", default="8,16,32,48", help="growth: cloth particles per side")
    p.add_argument("--growth-frames", default="5,10,20,40", help="growth: horizons [frames]")
    p.add_argument("--worlds", default="1,16,64", help="batched / render: numbers of worlds")
    p.add_argument("--task", default="hanger", help="batched / render: task whose instances are the worlds")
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


# growth: particle spacing of the flat cloth [m] (resolution changes the size, not the physics)
GROWTH_SPACING = 0.01


def _value_and_grad_timer(rollout, poses, targets, repeats: int) -> tuple[float, float, float]:
    """``(first call [s], median forward [s], median forward+backward [s])`` of a rollout."""
    import jax
    import jax.numpy as jnp

    state = rollout.initial_state()
    poses, targets = jnp.asarray(poses), jnp.asarray(targets)
    forward = jax.jit(lambda p: rollout(state, p, targets)[1])
    loss = jax.jit(jax.value_and_grad(lambda p: jnp.mean(rollout(state, p, targets)[1][:, -1, :, 2])))
    t0 = time.perf_counter()
    jax.block_until_ready(loss(poses))
    first = time.perf_counter() - t0
    jax.block_until_ready(forward(poses))  # compile the forward-only function too
    t_fwd = _median_seconds(lambda: jax.block_until_ready(forward(poses)), repeats)
    t_grad = _median_seconds(lambda: jax.block_until_ready(loss(poses)), repeats)
    return first, t_fwd, t_grad


def fit_exponent(sizes, seconds) -> float:
    """``k`` of ``seconds ~ c * sizes^k`` (least squares in log-log)."""
    import numpy as np

    return float(np.polyfit(np.log(sizes), np.log(seconds), 1)[0])


def bench_growth(args) -> dict:
    """Newton forward+backward seconds against cloth particles and against substeps (one world)."""
    from smdjax.sim.mjx import patch_scene
    from smdjax.sim.newton import NewtonBackend

    backend = NewtonBackend()

    def run(resolution: int, frames: int) -> dict:
        scene = patch_scene(
            resolution=resolution, size=GROWTH_SPACING * (resolution - 1), height=0.012, substeps=args.substeps
        )
        poses, targets = _motion(scene, 1, frames)
        first, t_fwd, t_grad = _value_and_grad_timer(
            backend.make_rollout(scene, 1, frames), poses, targets, args.repeats
        )
        return {
            "particles": scene.num_particles,
            "substeps": frames * scene.substeps,
            "forward_s": t_fwd,
            "forward_backward_s": t_grad,
            "first_call_s": first,
        }

    tables = {}
    for name, sizes, make, key in (
        ("particles", [int(r) for r in args.growth_resolutions.split(",")], lambda r: run(r, args.frames), "particles"),
        ("substeps", [int(f) for f in args.growth_frames.split(",")], lambda f: run(args.resolution, f), "substeps"),
    ):
        rows = [make(n) for n in sizes]
        for r in rows:
            r["ratio_to_smallest"] = r["forward_backward_s"] / rows[0]["forward_backward_s"]
            r["size_ratio"] = r[key] / rows[0][key]
        x = [r[key] for r in rows]
        tables[name] = {
            "rows": rows,
            "exponent_forward_backward": fit_exponent(x, [r["forward_backward_s"] for r in rows]),
            "exponent_forward": fit_exponent(x, [r["forward_s"] for r in rows]),
            "exponent_upper_half": fit_exponent(
                x[len(x) // 2 :], [r["forward_backward_s"] for r in rows][len(x) // 2 :]
            )
            if len(x) >= 4
            else None,
        }
    return tables


def _task_worlds(task: str, num_worlds: int, frames: int):
    """Scenes of ``num_worlds`` instances (seeds 0..B-1) and a motion for each: the rigid body moves
    3 cm along x and 1 cm down, robot A lifts its grasp 3 cm. ``(scenes, poses (B, F+1, 7), targets list)``."""
    import numpy as np

    from smdjax.tasks import get_task

    spec = get_task(task)
    instances = [spec.build({}, seed) for seed in range(num_worlds)]
    s = np.linspace(0.0, 1.0, frames + 1)[:, None]
    poses, targets = [], []
    for inst in instances:
        pose = np.broadcast_to(np.asarray(inst.rigid_initial_pose, np.float32), (frames + 1, 7)).copy()
        pose[:, :3] += s * np.array([0.03, 0.0, -0.01], np.float32)
        poses.append(pose)
        grasp = inst.scene.cloth.vertices[inst.scene.grasp_indices]
        t = np.concatenate(
            [np.broadcast_to(grasp, (frames + 1,) + grasp.shape), np.ones((frames + 1, len(grasp), 1))], -1
        )
        t[..., 2] += 0.03 * s
        targets.append(t.astype(np.float32))
    return instances, np.stack(poses), targets


def bench_batched(args) -> list[dict]:
    """Rollouts/s of ``B`` different task instances as ``B`` worlds, beside ``B`` copies of one."""
    import numpy as np

    from smdjax.sim.health import check_batched_health
    from smdjax.sim.newton import NewtonBackend

    backend = NewtonBackend()
    rows = []
    for num_worlds in [int(b) for b in args.worlds.split(",")]:
        instances, poses, targets = _task_worlds(args.task, num_worlds, args.frames)
        scenes = [inst.scene for inst in instances]
        t0 = time.perf_counter()
        batched = backend.make_batched_rollout(scenes, args.frames)
        build = time.perf_counter() - t0
        padded = batched.layout.pad_grasp_targets(targets)
        first, t_fwd, t_grad = _value_and_grad_timer(batched, poses, padded, args.repeats)
        _, traj = batched(batched.initial_state(), poses, padded)
        check_batched_health(np.asarray(traj), batched.layout)
        copies = backend.make_rollout(scenes[0], num_worlds, args.frames)
        same = np.broadcast_to(poses[:1], poses.shape)
        same_targets = np.broadcast_to(targets[0][None], (num_worlds,) + targets[0].shape)
        _, c_fwd, c_grad = _value_and_grad_timer(copies, same, same_targets, args.repeats)
        counts = batched.layout.particle_counts
        rows.append(
            {
                "worlds": num_worlds,
                "particles_min_max": [int(counts.min()), int(counts.max())],
                "build_s": build,
                "first_call_s": first,
                "rollouts_per_s_forward": num_worlds / t_fwd,
                "rollouts_per_s_forward_backward": num_worlds / t_grad,
                "copies_rollouts_per_s_forward_backward": num_worlds / c_grad,
                "heterogeneous_over_copies_time": t_grad / c_grad,
            }
        )
        print(
            f"  B={num_worlds}: {num_worlds / t_grad:.3g} fwd+bwd rollouts/s ({num_worlds / c_grad:.3g} for copies), "
            f"build {build:.1f} s",
            flush=True,
        )
    return rows


def bench_render(args) -> list[dict]:
    """Seconds to render every default camera of ``B`` worlds: numpy per world vs one Warp call."""
    from smdjax.sim.newton import _device_for_jax

    return [_render_row(int(b), args, _device_for_jax()) for b in args.worlds.split(",")]


def _render_row(num_worlds: int, args, device: str) -> dict:
    import numpy as np

    from smdjax import observe
    from smdjax.sim.newton_camera import WarpDepthCamera

    cameras = observe.default_cameras()
    instances, _, _ = _task_worlds(args.task, num_worlds, 1)
    worlds = [observe.scene_meshes(i.scene, i.scene.initial_positions(), i.rigid_initial_pose) for i in instances]
    step = [0]

    def moved():  # the meshes move between calls, as in an episode: the Warp camera refits its BVHs
        step[0] += 1
        d = 1e-4 * step[0]
        return [[observe.SceneMesh(m.vertices + d, m.faces, m.object_id, m.name) for m in w] for w in worlds]

    def numpy_render():
        for meshes in moved():
            for cam in cameras:
                observe.render(cam, meshes, noise=False)

    camera = WarpDepthCamera(cameras, device=device)
    t0 = time.perf_counter()
    camera.render(moved(), noise=False)
    first = time.perf_counter() - t0
    t_warp = _median_seconds(lambda: camera.render(moved(), noise=False), args.repeats)
    t_cast = _median_seconds(lambda: camera.ray_cast(moved()), args.repeats)
    t_numpy = _median_seconds(numpy_render, args.repeats)
    return {
        "worlds": num_worlds,
        "cameras": len(cameras),
        "triangles_per_world": int(np.mean([sum(m.faces.shape[0] for m in w) for w in worlds])),
        "warp_device": device,
        "numpy_s": t_numpy,
        "warp_render_s": t_warp,
        "warp_ray_cast_only_s": t_cast,
        "warp_first_call_s": first,
        "numpy_over_warp": t_numpy / t_warp,
    }


def add_efficiency(rows: list[dict], key: str) -> None:
    """``efficiency = rows[i][key] / (devices_i * rows[0][key] / devices_0)`` (in place)."""
    base = rows[0][key] / rows[0]["devices"]
    for r in rows:
        r["efficiency"] = r[key] / (r["devices"] * base)


def print_table(title: str, rows: list[dict], cols: list[str]) -> None:
    print(f"\n{title}")
    width = [max(10, len(c)) for c in cols]
    print("  ".join(f"{c:>{w}}" for c, w in zip(cols, width)))
    for r in rows:
        print(
            "  ".join(f"{r[c]:>{w}.4g}" if isinstance(r[c], float) else f"{r[c]!s:>{w}}" for c, w in zip(cols, width))
        )


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.host_devices:
        # Must happen before JAX is imported (it fixes the device count at first use).
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={args.host_devices}".strip()
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    what = set(args.what.split(","))
    unknown = what - {"train", "rollout", "growth", "batched", "render"}
    if unknown:
        raise SystemExit(f"--what: unknown {sorted(unknown)}; choose from train, rollout, growth, batched, render")
    available = len(jax.devices())
    counts = [n for n in (int(c) for c in args.devices.split(",")) if 1 <= n <= available]
    if not counts and what & {"train", "rollout"}:
        raise SystemExit(f"none of --devices {args.devices} available ({available} devices)")
    dev = jax.devices()[0]
    info = {
        "platform": dev.platform,
        "device_kind": dev.device_kind,
        "devices_available": available,
        "cpu_cores": os.cpu_count(),
        "host": platform.node(),
        "jax": jax.__version__,
        "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "args": vars(args),
    }
    print(json.dumps({k: v for k, v in info.items() if k != "args"}))
    if dev.platform == "cpu" and what & {"train", "rollout"}:
        print(
            f"NOTE: CPU host devices share the same {os.cpu_count()} cores: these numbers show that the sharded "
            "code runs and what partitioning costs; they are NOT a scaling result."
        )
    results = {"info": info}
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
    if "growth" in what:
        growth = bench_growth(args)
        cols = ["particles", "substeps", "forward_s", "forward_backward_s", "size_ratio", "ratio_to_smallest"]
        for name, table in growth.items():
            upper = table["exponent_upper_half"]
            print_table(
                f"Newton growth against {name} (one world, forward+backward): exponent "
                f"{table['exponent_forward_backward']:.2f} (forward {table['exponent_forward']:.2f}"
                + (f", upper half {upper:.2f})" if upper is not None else ")"),
                table["rows"],
                cols,
            )
        results["growth"] = growth
    if "batched" in what:
        print(f"\nNewton batched {args.task} instances, {args.frames} frames x substeps of the task:")
        rows = bench_batched(args)
        cols = [
            "worlds",
            "rollouts_per_s_forward",
            "rollouts_per_s_forward_backward",
            "copies_rollouts_per_s_forward_backward",
            "heterogeneous_over_copies_time",
            "build_s",
        ]
        print_table(f"heterogeneous {args.task} worlds vs copies of seed 0", rows, cols)
        results["batched"] = rows
    if "render" in what:
        rows = bench_render(args)
        cols = ["worlds", "triangles_per_world", "numpy_s", "warp_render_s", "warp_ray_cast_only_s", "numpy_over_warp"]
        print_table(
            f"depth cameras ({args.task} meshes, default cameras, Warp on {rows[0]['warp_device']})", rows, cols
        )
        results["render"] = rows
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)
    return results


if __name__ == "__main__":
    main()
