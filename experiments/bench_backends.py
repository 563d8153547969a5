"""Rollout throughput of the simulation backends, side by side, against batch size.

    python experiments/bench_backends.py --backends mjx,newton --batch 1,8,64 --resolution 6
    python experiments/bench_backends.py --backends mjx:newton,mjx:cg,newton --batch 1,64

A backend entry ``mjx:SOLVER`` runs the MJX backend with that constraint solver (``newton``, ``cg``
or ``auto``); plain ``mjx`` uses the backend's default (``auto``).

For every backend and batch size ``B`` it builds one rollout of :func:`smdjax.sim.mjx.patch_scene`
(``resolution^2`` cloth particles, a capsule tool pressing and sliding over the patch, one grasped
corner), compiles it, then times ``--repeats`` forward rollouts (and, with ``--grad``, the
gradient of a scalar loss with respect to the tool poses) and reports the median:

* ``rollouts/s`` = B / t  (one rollout = one world over ``--frames`` frames),
* ``particle-substeps/s`` = B * P * frames * substeps / t.

The last table gives, for every batch size, newton/mjx ratios from this same run (one column per
MJX entry). ``--bandwidth``
also measures the device's copy bandwidth (a large device-to-device copy, read + write bytes) and
reports the fraction of it the best MJX run reaches, counting as bytes moved one read and one write
of the MJX ``Data`` per world-substep (a lower bound of what a step touches). A backend that
cannot be imported is reported and skipped. ``--out`` writes everything as JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
import traceback

import jax
import jax.numpy as jnp
import numpy as np

from smdjax.sim import get_backend
from smdjax.sim.mjx import patch_scene


def tool_motion(num_worlds: int, num_frames: int, scene) -> tuple[jax.Array, jax.Array]:
    """Tool poses ``(B, F+1, 7)`` (descend onto the cloth, then slide along y), grasp targets ``(B, F+1, G, 4)``."""
    s = np.linspace(0.0, 1.0, num_frames + 1)
    # lowest tool height: touching a cloth resting on the ground, 2 mm of overlap (no crushing)
    r = float(scene.cloth.particle_radius)
    z_low = scene.ground_height + 2 * r + float(scene.rigid.capsules[0, 6]) - 0.002
    z = z_low + 0.03 * (1.0 - np.minimum(2 * s, 1.0))
    y = -0.02 + 0.04 * np.maximum(2 * s - 1, 0.0)
    offset = np.linspace(-0.005, 0.005, num_worlds)[:, None]
    poses = np.zeros((num_worlds, num_frames + 1, 7))
    poses[..., 1] = y[None] + offset
    poses[..., 2] = z[None]
    poses[..., 6] = 1.0
    grasp = np.asarray(scene.grasp_indices, np.int64)
    targets = np.concatenate(
        [np.asarray(scene.cloth.vertices)[grasp][None, None], np.ones((1, 1, len(grasp), 1))], axis=-1
    )
    targets = np.broadcast_to(targets, (num_worlds, num_frames + 1, len(grasp), 4))
    return jnp.asarray(poses, jnp.float32), jnp.asarray(targets, jnp.float32)


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def copy_bandwidth(num_bytes: int = 1 << 30, repeats: int = 10) -> float:
    """Device-to-device copy bandwidth [B/s], counting bytes read plus bytes written."""
    x = jnp.arange(num_bytes // 4, dtype=jnp.float32)
    copy = jax.jit(lambda a: a * 1.0000001)
    jax.block_until_ready(copy(x))
    t = _median_time(lambda: copy(x), repeats)
    return 2.0 * num_bytes / t


def data_bytes(rollout) -> int:
    """Bytes of one MJX ``Data`` (every array leaf) of ``rollout``."""
    return int(sum(np.asarray(leaf).nbytes for leaf in jax.tree_util.tree_leaves(rollout.data0)))


def parse_backend(entry: str) -> tuple[str, dict]:
    """``"mjx:cg"`` -> ``("mjx", {"solver": "cg"})``; ``"newton"`` -> ``("newton", {})``."""
    name, _, solver = entry.partition(":")
    if solver and name != "mjx":
        raise ValueError(f"only MJX takes a solver suffix, got {entry!r}")
    return name, ({"solver": solver} if solver else {})


def bench_one(label: str, scene, batch: int, frames: int, repeats: int, grad: bool) -> dict:
    backend_name, options = parse_backend(label)
    backend = get_backend(backend_name, **options)
    t0 = time.perf_counter()
    rollout = backend.make_rollout(scene, batch, frames)
    state = rollout.initial_state()
    poses, targets = tool_motion(batch, frames, scene)
    fwd = lambda: rollout(state, poses, targets)[1]
    jax.block_until_ready(fwd())
    compile_s = time.perf_counter() - t0
    t_fwd = _median_time(fwd, repeats)
    traj = np.asarray(fwd())
    work = batch * scene.num_particles * frames * scene.substeps
    row = {
        "backend": label,
        "batch": batch,
        "particles": scene.num_particles,
        "frames": frames,
        "substeps": scene.substeps,
        "build_and_compile_s": compile_s,
        "forward_s": t_fwd,
        "rollouts_per_s": batch / t_fwd,
        "particle_substeps_per_s": work / t_fwd,
        "finite": bool(np.all(np.isfinite(traj))),
        "mean_final_z_m": float(traj[:, -1, :, 2].mean()),
    }
    if backend_name == "mjx":
        from smdjax.sim import mjx as smd_mjx

        row["data_bytes_per_world"] = data_bytes(rollout)
        row["solver"] = smd_mjx.solver_for(scene, rollout.options)
        row["contacts"] = int(rollout.data0._impl.ncon)
    if grad:
        loss = lambda p: jnp.mean(rollout(state, p, targets)[1][:, -1, :, 2])
        g = jax.jit(jax.grad(loss))
        t0 = time.perf_counter()
        jax.block_until_ready(g(poses))
        row["grad_compile_s"] = time.perf_counter() - t0
        t_grad = _median_time(lambda: g(poses), repeats)
        row["grad_s"] = t_grad
        row["grad_rollouts_per_s"] = batch / t_grad
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backends", default="mjx,newton")
    parser.add_argument("--batch", default="1,4,16", help="comma-separated batch sizes")
    parser.add_argument("--resolution", type=int, default=6)
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--substeps", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--grad", action="store_true", help="also time the gradient")
    parser.add_argument("--bandwidth", action="store_true", help="measure copy bandwidth")
    parser.add_argument("--out", default="", help="JSON output path")
    parser.add_argument(
        "--time-budget", type=float, default=0.0, help="per backend [s]: skip larger batches once exceeded (0: none)"
    )
    args = parser.parse_args(argv)

    scene = patch_scene(resolution=args.resolution, substeps=args.substeps)
    device = jax.devices()[0]
    info = {
        "device": f"{device.platform}:{device.device_kind}",
        "jax": jax.__version__,
        "host": platform.node(),
        "cpu_count": __import__("os").cpu_count(),
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
    }
    print(f"# device {info['device']}, jax {info['jax']}, scene {args.resolution}x{args.resolution} patch")
    rows, skipped = [], {}
    for name in args.backends.split(","):
        t_backend = time.perf_counter()
        for batch in [int(b) for b in args.batch.split(",")]:
            if args.time_budget and time.perf_counter() - t_backend > args.time_budget:
                print(
                    f"# {name}: B={batch} and larger skipped (time budget {args.time_budget:.0f} s spent)", flush=True
                )
                skipped.setdefault(f"{name} B>={batch}", "time budget")
                break
            try:
                row = bench_one(name, scene, batch, args.frames, args.repeats, args.grad)
            except Exception as err:  # report and go on: one backend failing must not hide the others
                skipped[name] = f"{type(err).__name__}: {err}"
                print(f"# {name}: skipped ({skipped[name]})", flush=True)
                traceback.print_exc(limit=4)
                break
            rows.append(row)
            extra = f", grad {row['grad_rollouts_per_s']:.3g} rollouts/s" if args.grad else ""
            print(
                f"{name:7s} B={batch:5d}  {row['rollouts_per_s']:10.3g} rollouts/s  "
                f"{row['particle_substeps_per_s']:10.3g} particle-substeps/s  "
                f"(compile {row['build_and_compile_s']:.1f} s{extra})",
                flush=True,
            )
    if args.bandwidth:
        info["copy_bandwidth_Bps"] = copy_bandwidth()
        mjx_rows = [r for r in rows if r["backend"].startswith("mjx")]
        if mjx_rows:
            best = max(mjx_rows, key=lambda r: r["particle_substeps_per_s"])
            world_substeps_per_s = best["particle_substeps_per_s"] / best["particles"]
            moved = 2.0 * best["data_bytes_per_world"] * world_substeps_per_s
            info["mjx_best_bandwidth_fraction"] = moved / info["copy_bandwidth_Bps"]
            info["mjx_best_bytes_per_s_lower_bound"] = moved
            info["mjx_best_run"] = f"{best['backend']} B={best['batch']}"
        print(
            f"# copy bandwidth {info['copy_bandwidth_Bps'] / 1e9:.0f} GB/s; MJX best run moves >= "
            f"{info.get('mjx_best_bytes_per_s_lower_bound', 0) / 1e9:.3g} GB/s "
            f"({100 * info.get('mjx_best_bandwidth_fraction', 0):.3g}% of it)"
        )

    labels = list(dict.fromkeys(r["backend"] for r in rows))
    mjx_labels = [label for label in labels if label.startswith("mjx")]
    ratio_cols = [f"newton/{label}" for label in mjx_labels] if "newton" in labels else []
    head = (
        [f"{label} rollouts/s" for label in labels] + ratio_cols + [f"{label} particle-substeps/s" for label in labels]
    )
    print("\n| B | " + " | ".join(head) + " |")
    print("|---" * (len(head) + 1) + "|")
    by = {(r["backend"], r["batch"]): r for r in rows}
    for batch in sorted({r["batch"] for r in rows}):
        fmt = lambda r, k: f"{r[k]:.3g}" if r else "-"
        cells = [fmt(by.get((label, batch)), "rollouts_per_s") for label in labels]
        n = by.get(("newton", batch))
        for label in mjx_labels if ratio_cols else []:
            m = by.get((label, batch))
            cells.append(f"{n['rollouts_per_s'] / m['rollouts_per_s']:.3g}" if m and n else "-")
        cells += [fmt(by.get((label, batch)), "particle_substeps_per_s") for label in labels]
        print(f"| {batch} | " + " | ".join(cells) + " |")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"info": info, "args": vars(args), "rows": rows, "skipped": skipped}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
