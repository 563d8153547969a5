"""Multi-device checks of :mod:`smdjax.parallel`, run in a subprocess by tests/test_parallel.py.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/parallel_multidevice.py dense

JAX fixes the number of host (CPU) devices when it is first imported, so these checks cannot run
inside the pytest process (which has one CPU device). Each check runs the same seeded work on a
1-device mesh (or the plain one-device code) and on a 4-device mesh and prints, as the last line of
stdout, a JSON object of the largest differences; the pytest side asserts them against its named
tolerances. Every check is tiny (a two-level PointNet++ on 64-point clouds; a 3x3 MJX cloth patch).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

SEED = 0
NUM_DEVICES = 4


def _max_abs_tree_diff(a, b) -> float:
    diffs = jax.tree.map(lambda x, y: float(np.max(np.abs(np.asarray(x) - np.asarray(y)))), a, b)
    return max(jax.tree.leaves(diffs))


def _dense_setup(batch_size: int, steps: int):
    from smdjax import parallel
    from smdjax.dense import train
    from smdjax.dense.network import TINY_CONFIG

    net = dataclasses.replace(
        TINY_CONFIG,
        sa_points=(16, 4),
        sa_radii=(0.4, 1.0),
        sa_neighbors=(8, 4),
        sa_mlps=((16,), (16,)),
        fp_mlps=((16,), (16,)),
        head_width=16,
        embed_dim=8,
    )
    loss_cfg = train.LossConfig(num_queries=16, num_negatives=12, c2f_num_hard=4)
    stage = train.StageConfig(steps=steps, batch_size=batch_size, learning_rate=1e-2, warmup_steps=1)
    batches = [parallel.synthetic_triplets(batch_size, seed=SEED + i) for i in range(steps)]

    def loss_fn(m, b, key, extra):
        return train.triplet_loss(m, b, key, loss_cfg, planar=False, with_c2f=True)

    return net, stage, batches, loss_fn


def _run_bare_steps(net, stage, batches, loss_fn, mesh):
    """``len(batches)`` steps of :func:`smdjax.parallel.make_data_parallel_step` on ``mesh``."""
    from flax import nnx

    from smdjax import parallel
    from smdjax.dense import train
    from smdjax.dense.network import make_network

    graphdef, params = nnx.split(make_network(net, seed=SEED))
    tx = train.make_optimizer(stage)
    step = parallel.make_data_parallel_step(loss_fn, graphdef, tx, mesh, batches[0])
    params = parallel.replicate(params, mesh)
    opt_state = parallel.replicate(tx.init(params), mesh)
    root = jax.random.key(SEED)  # the keys run_stage uses: fold_in(key(seed), step)
    losses = []
    for i, batch in enumerate(batches):
        batch = parallel.shard_batch(batch, mesh, 1)
        params, opt_state, loss, _ = step(params, opt_state, batch, jax.random.fold_in(root, i))
        losses.append(float(loss))
    return nnx.state(nnx.merge(graphdef, params), nnx.Param), losses


def check_dense_step() -> dict:
    """The bare data-parallel step: 3 steps on a 1-device mesh vs a 4-device mesh (global batch 8)."""
    from flax import nnx

    from smdjax import parallel
    from smdjax.dense.network import make_network

    net, stage, batches, loss_fn = _dense_setup(batch_size=8, steps=3)
    t0 = time.perf_counter()
    p_one, loss_one = _run_bare_steps(net, stage, batches, loss_fn, parallel.make_mesh(1))
    t1 = time.perf_counter()
    p_many, loss_many = _run_bare_steps(net, stage, batches, loss_fn, parallel.make_mesh(NUM_DEVICES))
    t2 = time.perf_counter()
    sharding = jax.tree.leaves(p_many)[0].sharding
    out = {
        "devices": len(jax.devices()),
        "param_max_abs_diff": _max_abs_tree_diff(p_one, p_many),
        "param_max_abs_change": _max_abs_tree_diff(p_one, nnx.state(make_network(net, seed=SEED), nnx.Param)),
        "loss_one": loss_one,
        "loss_many": loss_many,
        "params_replicated_on": len(sharding.device_set) if sharding.is_fully_replicated else 0,
        "seconds_one": t1 - t0,
        "seconds_many": t2 - t1,
    }
    try:
        parallel.shard_batch(parallel.synthetic_triplets(6), parallel.make_mesh(NUM_DEVICES), 1)
        out["indivisible_error"] = ""
    except ValueError as e:
        out["indivisible_error"] = str(e)
    return out


def check_dense_stage() -> dict:
    """``train.run_stage`` on one device vs :func:`smdjax.parallel.run_stage_data_parallel` on 4 devices."""
    from flax import nnx

    from smdjax import parallel
    from smdjax.dense import train
    from smdjax.dense.network import make_network

    net, stage, batches, loss_fn = _dense_setup(batch_size=8, steps=3)

    def runner():
        it = iter(batches)
        return lambda: next(it)

    mesh = parallel.make_mesh(NUM_DEVICES)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        one, hist_one = train.run_stage(
            "one", make_network(net, seed=SEED), loss_fn, runner(), stage, tmp, SEED, log_every=1, progress=False
        )
        t1 = time.perf_counter()
        many, hist_many = parallel.run_stage_data_parallel(
            "many", make_network(net, seed=SEED), loss_fn, runner(), stage, tmp, SEED, mesh, log_every=1, progress=False
        )
        t2 = time.perf_counter()
    p_one, p_many = nnx.state(one, nnx.Param), nnx.state(many, nnx.Param)
    sharding = jax.tree.leaves(p_many)[0].sharding
    out = {
        "param_max_abs_diff": _max_abs_tree_diff(p_one, p_many),
        "param_max_abs_change": _max_abs_tree_diff(p_one, nnx.state(make_network(net, seed=SEED), nnx.Param)),
        "loss_one": [h["total"] for h in hist_one],
        "loss_many": [h["total"] for h in hist_many],
        "params_replicated_on": len(sharding.device_set) if sharding.is_fully_replicated else 0,
        "seconds_one": t1 - t0,
        "seconds_many": t2 - t1,
    }
    try:
        parallel.run_stage_data_parallel(
            "bad", make_network(net, seed=SEED), loss_fn, runner(), dataclasses.replace(stage, batch_size=6),
            "/nonexistent", SEED, mesh,
        )  # fmt: skip
        out["indivisible_error"] = ""
    except ValueError as e:
        out["indivisible_error"] = str(e)
    return out


def _patch_scene():
    from smdjax.sim import mjx as smd_mjx

    return smd_mjx.patch_scene(resolution=3, size=0.06, height=0.012, substeps=4, frame_dt=1.0 / 60.0)


def _tool_poses(z_offsets, num_frames: int, z_end: float = 0.025) -> np.ndarray:
    """``(B, F+1, 7)`` capsule poses descending from 4.5 cm to ``z_end`` [m]; one height offset [m] per world."""
    f = np.arange(num_frames + 1)
    z = 0.045 + (z_end - 0.045) * f / num_frames
    poses = np.zeros((len(z_offsets), num_frames + 1, 7))
    poses[..., 6] = 1.0
    poses[..., 2] = z[None] + np.asarray(z_offsets)[:, None]
    return poses


def _grasp(scene, num_worlds: int, num_frames: int) -> np.ndarray:
    grasp = np.asarray(scene.grasp_indices)
    t = np.concatenate([scene.cloth.vertices[grasp], np.ones((len(grasp), 1))], axis=-1)
    return np.broadcast_to(t, (num_worlds, num_frames + 1, len(grasp), 4)).copy()


def check_mjx() -> dict:
    """MJX rollout of 8 worlds on one device vs :class:`smdjax.parallel.ShardedRollout` over 4 (2 each)."""
    from smdjax import parallel
    from smdjax.sim import get_backend

    num_worlds, num_frames = 8, 4
    scene = _patch_scene()
    # down to 1.8 cm: the lowest capsule (radius 1.5 cm) reaches 9 mm below the patch's rest height, the
    # highest stays clear, so the worlds end measurably apart (2.6 mm; down to 2.5 cm: 0.4 mm apart)
    poses = jnp.asarray(_tool_poses(np.linspace(0.0, 0.02, num_worlds), num_frames, z_end=0.018))
    targets = jnp.asarray(_grasp(scene, num_worlds, num_frames))
    single = get_backend("mjx").make_rollout(scene, num_worlds, num_frames)
    t0 = time.perf_counter()
    ref_final, ref_traj = single(single.initial_state(), poses, targets)
    ref_traj = np.asarray(ref_traj)
    t1 = time.perf_counter()
    mesh = parallel.make_mesh(NUM_DEVICES)
    sharded = parallel.make_sharded_rollout(scene, num_worlds, num_frames, mesh)
    state = sharded.initial_state()
    final, traj = jax.jit(sharded.__call__)(
        state, parallel.shard_batch(poses, mesh), parallel.shard_batch(targets, mesh)
    )
    t2 = time.perf_counter()
    out = {
        "traj_max_abs_diff": float(np.max(np.abs(np.asarray(traj) - ref_traj))),
        "qd_max_abs_diff": float(np.max(np.abs(np.asarray(final.particle_qd) - np.asarray(ref_final.particle_qd)))),
        "traj_motion": float(np.max(np.abs(ref_traj[:, -1] - ref_traj[:, 0]))),
        "worlds_differ": float(np.max(np.abs(ref_traj[0, -1] - ref_traj[-1, -1]))),
        "per_device_worlds": sharded.per_device.num_worlds,
        "traj_shards": len(traj.addressable_shards),
        "dtype": str(traj.dtype),
        "seconds_single": t1 - t0,
        "seconds_sharded": t2 - t1,
    }
    try:
        parallel.make_sharded_rollout(scene, 6, num_frames, mesh)
        out["indivisible_error"] = ""
    except ValueError as e:
        out["indivisible_error"] = str(e)
    return out


def check_restarts() -> dict:
    """4 optimiser restarts (MJX rollout of 2 smoothing worlds) on a 1-device vs a 4-device mesh."""
    from smdjax import parallel
    from smdjax.optim import gradient
    from smdjax.sim import get_backend

    num_frames, num_worlds, restarts = 3, 2, 4
    scene = _patch_scene()
    rollout = get_backend("mjx").make_rollout(scene, num_worlds, num_frames)
    config = gradient.OptimConfig(steps=3, num_waypoints=1, restarts=num_worlds, learning_rate=0.002)
    start = _tool_poses([0.0], num_frames)[0, 0].astype(np.float32)
    reference = start[None].copy()
    reference[0, 2] = 0.03
    problem = _toy_problem()
    rng = np.random.default_rng(SEED)
    init = (0.005 * rng.normal(size=(restarts, 1, 6))).astype(np.float32)
    targets = _grasp(scene, num_worlds, num_frames)
    args = (rollout, rollout.initial_state(), start, reference, targets, problem, config, init)
    t0 = time.perf_counter()
    one = parallel.sharded_restarts(*args, mesh=parallel.make_mesh(1))
    t1 = time.perf_counter()
    many = parallel.sharded_restarts(*args, mesh=parallel.make_mesh(NUM_DEVICES))
    t2 = time.perf_counter()
    # Restart 0 alone through the library's own optimiser gives the same best loss.
    ref = gradient.optimize_stage(
        rollout, rollout.initial_state(), start, reference, targets, problem, config, init_deltas=init[0]
    )
    return {
        "delta_max_abs_diff": float(np.max(np.abs(one.deltas - many.deltas))),
        "loss_max_abs_diff": float(np.max(np.abs(one.loss_history - many.loss_history))),
        "loss_scale": float(np.max(np.abs(one.loss_history))),
        "delta_change": float(np.max(np.abs(many.deltas - init))),
        "loss_decrease": float(np.max(many.loss_history[0] - many.losses)),
        "restart0_history_diff": float(np.max(np.abs(many.loss_history[:, 0] - ref.loss_history[:, 0]))),
        "best_restart": many.best_restart,
        "seconds_one": t1 - t0,
        "seconds_many": t2 - t1,
    }


# ---------------------------------------------------------------------------------------------
# Cheap checks (default suite): the same machinery on tiny pure-JAX stand-ins
# ---------------------------------------------------------------------------------------------
#: Drag of the stand-in rollout: gain [-] and radius [m] of the tool's influence on a particle.
DRAG_GAIN, DRAG_RADIUS = 0.8, 0.03


@dataclasses.dataclass(frozen=True, eq=False)
class DragRollout:
    """A pure-JAX stand-in of the ``Rollout`` protocol (cheap to compile): the tool drags particles.

    Each frame a particle moves by ``DRAG_GAIN * exp(-|x - tool|^2 / DRAG_RADIUS^2)`` times the
    tool's displacement; smooth and nonlinear, so the waypoint optimiser has a real gradient.
    ``state (B, P, 3)``, ``rigid_poses (B, F+1, 7)`` -> ``trajectory (B, F+1, P, 3)``.
    """

    scene: object
    num_worlds: int
    num_frames: int

    def initial_state(self):
        from smdjax.sim.base import SimState

        q = jnp.broadcast_to(jnp.asarray(self.scene.cloth.vertices, jnp.float32), (self.num_worlds, 9, 3))
        return SimState(q, jnp.zeros_like(q))

    def __call__(self, state, rigid_poses, grasp_targets):
        from smdjax.sim.base import SimState

        if state.particle_q.shape[0] != self.num_worlds or rigid_poses.shape[0] != self.num_worlds:
            raise ValueError(f"DragRollout: expected {self.num_worlds} worlds")
        tool = rigid_poses[..., :3]  # (B, F+1, 3)

        def frame(q, inputs):
            a, b = inputs  # (B, 3) tool position at the frame's start and end
            w = jnp.exp(-jnp.sum((q - a[:, None]) ** 2, -1, keepdims=True) / DRAG_RADIUS**2)
            q = q + DRAG_GAIN * w * (b - a)[:, None]
            return q, q

        xs = (jnp.moveaxis(tool[:, :-1], 1, 0), jnp.moveaxis(tool[:, 1:], 1, 0))
        q, traj = jax.lax.scan(frame, state.particle_q, xs)
        traj = jnp.concatenate([state.particle_q[:, None], jnp.moveaxis(traj, 0, 1)], axis=1)
        return SimState(q, (traj[:, -1] - traj[:, -2]) / self.scene.frame_dt), traj


def _toy_problem():
    from smdjax.optim import gradient

    return gradient.KeypointProblem(
        rigid_body_points=np.array([[0.0, -0.03, -0.015], [0.0, 0.0, -0.015], [-0.03, 0.0, -0.015]], np.float32),
        deformable_particles=np.array([3, 4, 1], np.int32),
        deformable_offsets=np.zeros((3, 3), np.float32),
        plane_order=np.array([0, 1, 2], np.int32),
        table_points=np.zeros((1, 3), np.float32),
    )


def check_toy() -> dict:
    """Data-parallel step, ShardedRollout and sharded_restarts on 1 vs 4 devices with tiny stand-ins."""
    from flax import nnx

    from smdjax import parallel
    from smdjax.dense import train

    out = {"devices": len(jax.devices())}
    # 1. data-parallel step of a linear model, train.make_optimizer (clip + AdamW), keyed noise in the loss
    rng = np.random.default_rng(SEED)
    batches = [
        {"x": rng.normal(size=(8, 3)).astype(np.float32), "y": rng.normal(size=(8, 2)).astype(np.float32)}
        for _ in range(5)
    ]

    def loss_fn(model, batch, key, extra):
        noise = 0.01 * jax.random.normal(key, batch["y"].shape)
        loss = jnp.mean((model(batch["x"]) - batch["y"] - noise) ** 2)
        return loss, {"mse": loss}

    stage = train.StageConfig(steps=5, batch_size=8, learning_rate=0.05, warmup_steps=1)

    def steps(mesh):
        graphdef, params = nnx.split(nnx.Linear(3, 2, rngs=nnx.Rngs(SEED)))
        tx = train.make_optimizer(stage)
        step = parallel.make_data_parallel_step(loss_fn, graphdef, tx, mesh, batches[0], batch_axis=0)
        params = parallel.replicate(params, mesh)
        opt_state = parallel.replicate(tx.init(params), mesh)
        losses = []
        for i, b in enumerate(batches):
            key = jax.random.fold_in(jax.random.key(SEED), i)
            params, opt_state, loss, _ = step(params, opt_state, parallel.shard_batch(b, mesh), key)
            losses.append(float(loss))
        return params, losses

    (p1, l1), (p4, l4) = steps(parallel.make_mesh(1)), steps(parallel.make_mesh(NUM_DEVICES))
    out["step_param_max_abs_diff"] = _max_abs_tree_diff(p1, p4)
    out["step_loss_one"], out["step_loss_many"] = l1, l4
    out["step_params_replicated_on"] = len(jax.tree.leaves(p4)[0].sharding.device_set)

    # 2. ShardedRollout over 4 devices (2 worlds each) vs the 8-world rollout
    scene = _patch_scene()
    num_worlds, num_frames = 8, 4
    poses = jnp.asarray(_tool_poses(np.linspace(0.0, 0.01, num_worlds), num_frames), jnp.float32)
    poses = poses.at[..., 0].set(jnp.linspace(0.0, 0.02, num_frames + 1))
    targets = jnp.asarray(_grasp(scene, num_worlds, num_frames), jnp.float32)
    full = DragRollout(scene, num_worlds, num_frames)
    _, ref = full(full.initial_state(), poses, targets)
    mesh = parallel.make_mesh(NUM_DEVICES)
    sharded = parallel.ShardedRollout(DragRollout(scene, num_worlds // NUM_DEVICES, num_frames), mesh)
    _, traj = jax.jit(sharded.__call__)(sharded.initial_state(), poses, targets)
    out["rollout_max_abs_diff"] = float(np.max(np.abs(np.asarray(traj) - np.asarray(ref))))
    out["rollout_motion"] = float(np.max(np.abs(np.asarray(ref)[:, -1] - np.asarray(ref)[:, 0])))
    out["rollout_shards"] = len(traj.addressable_shards)

    def height_loss(rollout, p):  # mean final particle height: a gradient through every world
        return jnp.mean(rollout(rollout.initial_state(), p, targets)[1][:, -1, :, 2] * poses[:, :1, 2])

    g_ref = jax.grad(lambda p: height_loss(full, p))(poses)
    g_sharded = jax.jit(jax.grad(lambda p: height_loss(sharded, p)))(poses)
    out["rollout_grad_max_abs_diff"] = float(np.max(np.abs(np.asarray(g_sharded) - np.asarray(g_ref))))
    out["rollout_grad_scale"] = float(np.max(np.abs(np.asarray(g_ref))))
    out["rollout_num_worlds"] = sharded.num_worlds

    return out


def check_toy_restarts() -> dict:
    """sharded_restarts (DragRollout, 2 smoothing worlds, 4 restarts) on 1 vs 4 devices.

    Restart 0 vs ``optimize_stage`` is checked with MJX in :func:`check_restarts` (another compilation).
    """
    from smdjax import parallel
    from smdjax.optim import gradient

    out = {}
    scene = _patch_scene()
    mesh = parallel.make_mesh(NUM_DEVICES)
    rng = np.random.default_rng(SEED + 1)
    rollout = DragRollout(scene, 2, 3)
    config = gradient.OptimConfig(steps=4, num_waypoints=1, restarts=2, learning_rate=0.001)
    start = _tool_poses([0.0], 3)[0, 0].astype(np.float32)
    reference = start[None].copy()
    reference[0, 2] = 0.03
    init = (0.005 * rng.normal(size=(4, 1, 6))).astype(np.float32)
    args = (rollout, rollout.initial_state(), start, reference, _grasp(scene, 2, 3), _toy_problem(), config, init)
    one = parallel.sharded_restarts(*args, mesh=parallel.make_mesh(1))
    many = parallel.sharded_restarts(*args, mesh=mesh)
    out["restart_delta_max_abs_diff"] = float(np.max(np.abs(one.deltas - many.deltas)))
    out["restart_loss_max_abs_diff"] = float(np.max(np.abs(one.loss_history - many.loss_history)))
    out["restart_loss_scale"] = float(np.max(np.abs(one.loss_history)))
    # randomised smoothing does not promise that every restart's unperturbed loss falls: the best one does
    out["restart_delta_change"] = float(np.max(np.abs(many.deltas - init)))
    out["restart_loss_decrease"] = float(np.max(many.loss_history[0] - many.losses))
    try:
        parallel.sharded_restarts(*args[:-1], init[:3], mesh=mesh)
        out["restart_indivisible_error"] = ""
    except ValueError as e:
        out["restart_indivisible_error"] = str(e)
    return out


CHECKS = {
    "toy": check_toy,
    "toy_restarts": check_toy_restarts,
    "dense_step": check_dense_step,
    "dense_stage": check_dense_stage,
    "mjx": check_mjx,
    "restarts": check_restarts,
}

if __name__ == "__main__":
    names = sys.argv[1:] or list(CHECKS)
    results = {name: CHECKS[name]() for name in names}
    print(json.dumps(results))
