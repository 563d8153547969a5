"""Timings of the pure-JAX parts of smdjax on whatever device JAX sees (CPU or one GPU).

    python experiments/bench_gpu_jax.py --out jax_parts.json

Parts (each guarded: one that cannot run is reported with its reason and skipped):

* ``costs``: :func:`smdjax.costs.keypoint_cost` over ``--cost-batch`` keypoint sets (vmapped).
* ``optim``: iterations of the lead's waypoint optimiser (:func:`smdjax.optim.gradient.optimize_stage`)
  through the MJX rollout of :func:`smdjax.sim.mjx.patch_scene`, for every ``--restarts`` world count
  (comma-separated: time per iteration against batch); ``--reachability`` adds the arm term.
* ``dense``: ``smdjax.dense.embed`` of the committed checkpoint on a ``--points``-point cloud (if the
  package has no ``embed``, the forward pass of ``smdjax.dense.network.make_network()``).

Every figure is the median of ``--repeats`` timed calls after a compile-and-warm-up call.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import traceback

import jax
import jax.numpy as jnp
import numpy as np


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _printed(row: dict) -> dict:
    print("  ", json.dumps(row), flush=True)
    return row


def bench_costs(batch: int, repeats: int) -> dict:
    from smdjax import costs

    rng = np.random.default_rng(0)
    rk = jnp.asarray(rng.normal(size=(batch, 6, 3)), jnp.float32)
    dk = jnp.asarray(rng.normal(size=(batch, 6, 3)), jnp.float32)
    order = jnp.asarray([0, 2, 4], jnp.int32)
    fn = jax.jit(jax.vmap(lambda a, b: costs.keypoint_cost(a, b, order)[0]))
    grad = jax.jit(jax.grad(lambda a, b: jnp.sum(fn(a, b))))
    jax.block_until_ready(fn(rk, dk))
    jax.block_until_ready(grad(rk, dk))
    t_f = _median_time(lambda: fn(rk, dk), repeats)
    t_g = _median_time(lambda: grad(rk, dk), repeats)
    return {"batch": batch, "cost_s": t_f, "cost_grad_s": t_g, "cost_evals_per_s": batch / t_f}


def bench_optim(restarts: int, resolution: int, frames: int, iterations: int, reachability: bool = False) -> dict:
    from smdjax.optim.gradient import KeypointProblem, OptimConfig, make_stage_step, optimize_stage
    from smdjax.sim import get_backend
    from smdjax.sim.mjx import patch_scene

    scene = patch_scene(resolution=resolution)
    rollout = get_backend("mjx").make_rollout(scene, restarts, frames)
    state = rollout.initial_state()
    n = scene.cloth.num_particles
    problem = KeypointProblem(
        rigid_body_points=np.array([[-0.04, 0, -0.015], [0.0, 0, -0.015], [0.04, 0, -0.015]], np.float32),
        deformable_particles=np.array([n // 2 - 1, n // 2, n // 2 + 1], np.int32),
        deformable_offsets=np.zeros((3, 3), np.float32),
        plane_order=np.array([0, 1, 2], np.int32),
        table_points=np.array([[0.0, 0.0, -0.015]], np.float32),
    )
    config = OptimConfig(steps=iterations, restarts=restarts, reachability=reachability)
    k = config.num_waypoints
    start = np.asarray([0.0, 0.0, 0.06, 0, 0, 0, 1], np.float32)
    reference = np.tile(np.asarray([0.0, 0.0, 0.03, 0, 0, 0, 1], np.float32), (k, 1))
    grasp = np.asarray(scene.grasp_indices)
    targets = np.concatenate([scene.cloth.vertices[grasp][None, None], np.ones((1, 1, len(grasp), 1))], -1)
    targets = np.broadcast_to(targets, (restarts, frames + 1, len(grasp), 4)).astype(np.float32)
    step_fn = make_stage_step(rollout, config)
    # the lead's optimize_stage: first call compiles, the second is timed (same compiled step)
    first = optimize_stage(rollout, state, start, reference, targets, problem, config, step_fn=step_fn)
    second = optimize_stage(rollout, state, start, reference, targets, problem, config, step_fn=step_fn)
    compile_s = first.wall_time - second.wall_time
    losses = np.nanmin(np.asarray(second.loss_history).reshape(iterations, -1), axis=-1)
    return {
        "restarts": restarts,
        "reachability": reachability,
        "particles": scene.num_particles,
        "frames": frames,
        "substeps": scene.substeps,
        "compile_s": compile_s,
        "iteration_s": second.wall_time / iterations,
        "world_iterations_per_s": restarts * iterations / second.wall_time,
        "loss_first": float(losses[0]),
        "loss_last": float(losses[-1]),
    }


def bench_dense(points: int, repeats: int) -> dict:
    """``smdjax.dense.embed(load_model(), cloud)`` on one ``(points, 3)`` cloud (every point embedded)."""
    import smdjax.dense as dense

    cloud = np.random.default_rng(0).uniform(-0.2, 0.2, size=(points, 3)).astype(np.float32)
    if hasattr(dense, "embed") and hasattr(dense, "load_model"):
        model = dense.load_model()
        fn = lambda: dense.embed(model, cloud, max_points=None)
        used = "smdjax.dense.embed(load_model(), cloud, max_points=None)"
    else:
        from flax import nnx

        from smdjax.dense.network import make_network

        graphdef, params = nnx.split(make_network())
        run = jax.jit(lambda x: nnx.merge(graphdef, params)(x))
        fn = lambda: run(jnp.asarray(cloud)[None])
        used = "smdjax.dense.network.make_network() forward (no smdjax.dense.embed)"
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    compile_s = time.perf_counter() - t0
    embed_s = _median_time(fn, repeats)
    return {"points": points, "used": used, "compile_s": compile_s, "embed_s": embed_s}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", default="costs,optim,dense")
    parser.add_argument("--cost-batch", type=int, default=65536)
    parser.add_argument("--restarts", default="8", help="comma-separated world counts of the optim part")
    parser.add_argument("--reachability", action="store_true", help="optim part with optim.reachability on")
    parser.add_argument("--resolution", type=int, default=5)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--points", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", default="")
    args = parser.parse_args(argv)
    device = jax.devices()[0]
    result = {
        "device": f"{device.platform}:{device.device_kind}",
        "jax": jax.__version__,
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "parts": {},
    }
    print(f"# device {result['device']}, jax {result['jax']}", flush=True)
    runners = {
        "costs": lambda: bench_costs(args.cost_batch, args.repeats),
        "optim": lambda: [
            _printed(bench_optim(int(b), args.resolution, args.frames, args.iterations, args.reachability))
            for b in args.restarts.split(",")
        ],
        "dense": lambda: bench_dense(args.points, args.repeats),
    }
    for part in args.parts.split(","):
        try:
            result["parts"][part] = runners[part]()
        except Exception as err:  # report and go on: one missing part must not hide the others
            result["parts"][part] = {"skipped": f"{type(err).__name__}: {err}"}
            traceback.print_exc(limit=3)
        print(part, json.dumps(result["parts"][part]), flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(result, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
