"""Multi-device and multi-process execution: device meshes, sharded batches, one process per GPU.

Everything here is a thin layer over JAX's own distributed engine (``jax.sharding``: ``Mesh``,
``NamedSharding``, ``PartitionSpec``; ``jax.shard_map``; ``jax.distributed``) and, for Newton,
Python's ``multiprocessing``. Nothing is home-made: the helpers only fix *how* smdjax's batched work
is laid out on a mesh with one batch axis, :data:`BATCH_AXIS` (``"data"``).

* :func:`initialize_distributed`: ``jax.distributed.initialize`` from arguments or the environment
  (no-op with one process), so the same script runs on one host or many.
* :func:`make_mesh`, :func:`batch_sharding`, :func:`replicated_sharding`, :func:`shard_batch`,
  :func:`replicate`: a 1-D mesh over the (global) devices and the two layouts smdjax uses, a batch
  split along one axis and a full copy on every device.
* Data-parallel training of the dense model: :func:`run_stage_data_parallel` runs the public
  :func:`smdjax.dense.train.run_stage` (same loss, optimiser, orbax checkpoints and exports) with
  the parameters and optimiser state replicated and every batch sharded over the mesh, and
  :func:`make_data_parallel_step` is the bare jitted step (benchmarks). The global loss is the same
  mean over the whole batch as on one device, so results agree up to float reassociation.
* :class:`ShardedRollout` / :func:`make_sharded_rollout`: a pure-JAX (MJX) rollout of ``B`` worlds
  whose worlds are split over the mesh (``jax.shard_map``, ``B / n`` worlds per device).
* :func:`sharded_restarts`: ``R`` independent restarts of the waypoint optimiser of
  :mod:`smdjax.optim.gradient` (one :func:`~smdjax.optim.gradient.make_stage_step` step ``vmap``-ed
  over restarts), the restart axis split over the mesh.
* :func:`run_newton_worlds`: Newton/Warp worlds partitioned into per-device groups
  (:func:`partition_worlds`), one ``spawn``-ed process per device (``wp.set_device`` there, one GPU
  visible per process), trajectories gathered in world order.

Shapes: ``B`` worlds (or batch items), ``n`` devices of the mesh, ``R`` restarts, ``F`` frames,
``P`` particles, ``G`` grasped particles, ``K`` waypoints.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import traceback
from collections.abc import Callable, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

#: Name of the mesh axis batches, worlds and restarts are split over.
BATCH_AXIS = "data"

#: Environment variables read by :func:`initialize_distributed` (first match wins).
ENV_COORDINATOR = ("SMDJAX_COORDINATOR_ADDRESS", "JAX_COORDINATOR_ADDRESS")
ENV_NUM_PROCESSES = ("SMDJAX_NUM_PROCESSES", "JAX_NUM_PROCESSES")
ENV_PROCESS_ID = ("SMDJAX_PROCESS_ID", "JAX_PROCESS_ID")
ENV_LOCAL_DEVICE_IDS = ("SMDJAX_LOCAL_DEVICE_IDS", "JAX_LOCAL_DEVICE_IDS")

#: Seconds :func:`run_newton_worlds` waits for a worker process by default.
NEWTON_WORKER_TIMEOUT = 1800.0


class ParallelError(RuntimeError):
    """A parallel run failed (a worker process raised, timed out or died)."""


# ---------------------------------------------------------------------------------------------
# jax.distributed
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class DistributedInfo:
    """Where this process stands after :func:`initialize_distributed`.

    Attributes:
      process_id: this process's index in ``[0, num_processes)``.
      num_processes: processes of the job (1 on a single host without ``jax.distributed``).
      coordinator_address: ``"host:port"`` of process 0, ``None`` for a single process.
      initialized: whether ``jax.distributed.initialize`` was called by this helper.
    """

    process_id: int
    num_processes: int
    coordinator_address: str | None
    initialized: bool


def _from_env(names: Sequence[str], env) -> str | None:
    for name in names:
        value = env.get(name)
        if value not in (None, ""):
            return value
    return None


def _as_int(value, what: str) -> int:
    try:
        return int(value)
    except (TypeError, ValueError):
        raise ValueError(f"initialize_distributed: {what} must be an integer, got {value!r}") from None


def initialize_distributed(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    local_device_ids: Sequence[int] | None = None,
    env=None,
    initialize: Callable | None = None,
) -> DistributedInfo:
    """Start ``jax.distributed`` for a multi-process (multi-host) job; a no-op for one process.

    Each argument left ``None`` is read from the environment (``env``, default ``os.environ``):
    ``SMDJAX_COORDINATOR_ADDRESS`` / ``JAX_COORDINATOR_ADDRESS`` (``"host:port"`` of process 0),
    ``SMDJAX_NUM_PROCESSES`` / ``JAX_NUM_PROCESSES``, ``SMDJAX_PROCESS_ID`` / ``JAX_PROCESS_ID`` and
    optionally ``SMDJAX_LOCAL_DEVICE_IDS`` / ``JAX_LOCAL_DEVICE_IDS`` (comma-separated). With no
    process count, or a count of 1, nothing is initialised and ``DistributedInfo(0, 1, None, False)``
    is returned, so single-host scripts can call this unconditionally. Call it before any other JAX
    call of the process (JAX requires that). After it, ``jax.devices()`` lists the devices of every
    process and :func:`make_mesh` builds a global mesh.

    Args:
      initialize: the function to call (default ``jax.distributed.initialize``; tests pass a fake).

    Raises:
      ValueError: more than one process but no coordinator address or process id, or a process id
        outside ``[0, num_processes)``.
    """
    env = os.environ if env is None else env
    coordinator_address = coordinator_address or _from_env(ENV_COORDINATOR, env)
    raw_count = num_processes if num_processes is not None else _from_env(ENV_NUM_PROCESSES, env)
    count = 1 if raw_count is None else _as_int(raw_count, "num_processes")
    if count < 1:
        raise ValueError(f"initialize_distributed: num_processes must be >= 1, got {count}")
    if count == 1:
        return DistributedInfo(0, 1, None, False)
    raw_id = process_id if process_id is not None else _from_env(ENV_PROCESS_ID, env)
    if coordinator_address is None:
        raise ValueError(
            f"initialize_distributed: {count} processes but no coordinator address; pass "
            f"coordinator_address='host:port' or set {ENV_COORDINATOR[0]}"
        )
    if raw_id is None:
        raise ValueError(
            f"initialize_distributed: {count} processes but no process id; pass process_id or set {ENV_PROCESS_ID[0]}"
        )
    pid = _as_int(raw_id, "process_id")
    if not 0 <= pid < count:
        raise ValueError(f"initialize_distributed: process_id {pid} outside [0, {count})")
    if local_device_ids is None:
        raw_local = _from_env(ENV_LOCAL_DEVICE_IDS, env)
        if raw_local is not None:
            local_device_ids = [_as_int(v, "local_device_ids") for v in raw_local.split(",") if v.strip()]
    (initialize or jax.distributed.initialize)(
        coordinator_address=coordinator_address,
        num_processes=count,
        process_id=pid,
        local_device_ids=None if local_device_ids is None else list(local_device_ids),
    )
    return DistributedInfo(pid, count, coordinator_address, True)


# ---------------------------------------------------------------------------------------------
# Mesh and shardings
# ---------------------------------------------------------------------------------------------
def make_mesh(num_devices: int | None = None, axis_name: str = BATCH_AXIS, devices: Sequence | None = None) -> Mesh:
    """A 1-D device mesh with one axis ``axis_name`` (``jax.make_mesh``, automatic sharding mode).

    Args:
      num_devices: how many of ``devices`` to use (default all of them).
      devices: the devices (default ``jax.devices()``: every device of every process).

    Raises:
      ValueError: ``num_devices`` is not in ``[1, len(devices)]``.
    """
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices) if num_devices is None else int(num_devices)
    if not 1 <= n <= len(devices):
        raise ValueError(f"make_mesh: asked for {n} devices, {len(devices)} available ({devices[0].platform})")
    return jax.make_mesh((n,), (axis_name,), axis_types=(jax.sharding.AxisType.Auto,), devices=devices[:n])


def mesh_size(mesh: Mesh, axis_name: str = BATCH_AXIS) -> int:
    """Number of devices along ``axis_name``."""
    if axis_name not in mesh.shape:
        raise ValueError(f"mesh has no axis {axis_name!r} (axes: {tuple(mesh.shape)})")
    return int(mesh.shape[axis_name])


def check_divisible(size: int, mesh: Mesh, what: str = "batch", axis_name: str = BATCH_AXIS) -> int:
    """Return ``size // n`` for the mesh's ``n`` devices; raise a clear ``ValueError`` if it does not divide."""
    n = mesh_size(mesh, axis_name)
    if size % n:
        raise ValueError(
            f"{what} size {size} is not divisible by the {n} devices of mesh axis {axis_name!r}; "
            f"use a multiple of {n} (the next one up is {n * max(1, -(-size // n))})"
        )
    return size // n


def batch_spec(ndim: int, batch_axis: int = 0, axis_name: str = BATCH_AXIS) -> PartitionSpec:
    """``PartitionSpec`` of an ``ndim``-array split along ``batch_axis`` (other axes whole)."""
    if not 0 <= batch_axis < ndim:
        raise ValueError(f"batch axis {batch_axis} outside an array of {ndim} dimensions")
    return PartitionSpec(*([None] * batch_axis + [axis_name]))


def batch_sharding(mesh: Mesh, ndim: int, batch_axis: int = 0, axis_name: str = BATCH_AXIS) -> NamedSharding:
    """``NamedSharding`` splitting axis ``batch_axis`` of an ``ndim``-array over the mesh."""
    return NamedSharding(mesh, batch_spec(ndim, batch_axis, axis_name))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """``NamedSharding`` holding a full copy on every device of the mesh."""
    return NamedSharding(mesh, PartitionSpec())


def shard_batch(tree, mesh: Mesh, batch_axis: int = 0, axis_name: str = BATCH_AXIS):
    """Place every array leaf of ``tree`` on the mesh split along ``batch_axis``.

    Every leaf must have the same size ``B`` along ``batch_axis`` and ``B`` must be divisible by the
    mesh size (``ValueError`` otherwise). Host (numpy) leaves are copied to the devices; on several
    processes each process must pass the same global array (``jax.device_put`` semantics).
    """
    leaves = jax.tree.leaves(tree)
    sizes = {np.shape(x)[batch_axis] for x in leaves if np.ndim(x) > batch_axis}
    if len(sizes) > 1:
        raise ValueError(f"shard_batch: leaves disagree on the batch size along axis {batch_axis}: {sorted(sizes)}")
    for size in sizes:
        check_divisible(size, mesh, "batch", axis_name)
    return jax.tree.map(lambda x: jax.device_put(x, batch_sharding(mesh, np.ndim(x), batch_axis, axis_name)), tree)


def replicate(tree, mesh: Mesh):
    """Place every array leaf of ``tree`` on every device of the mesh (a full copy each)."""
    return jax.device_put(tree, replicated_sharding(mesh))


# ---------------------------------------------------------------------------------------------
# Data-parallel training of the dense model
# ---------------------------------------------------------------------------------------------
def replicate_model(model, mesh: Mesh):
    """The Flax NNX ``model`` with its state replicated over the mesh (a new module)."""
    from flax import nnx

    graphdef, state = nnx.split(model)
    return nnx.merge(graphdef, replicate(state, mesh))


def run_stage_data_parallel(
    name: str,
    model,
    loss_fn: Callable,
    next_batch: Callable[[], dict],
    stage,
    workdir,
    seed: int,
    mesh: Mesh,
    batch_axis: int = 1,
    extra=None,
    **run_stage_kwargs,
):
    """Data-parallel :func:`smdjax.dense.train.run_stage`: parameters replicated, batches sharded.

    The model's state, ``extra`` and therefore the optimiser state live replicated on every device
    of ``mesh``; each host batch from ``next_batch()`` is split along ``batch_axis`` over the mesh
    (1 for the triplet batches ``{key: (3, B, ...)}`` of :func:`~smdjax.dense.train.triplet_loss`,
    0 for the distillation batches ``{points: (B, N, 3), mask: (B, N)}``). ``run_stage`` compiles its
    step once; XLA's SPMD partitioner turns the batch mean into per-device partial sums and an
    all-reduce, and the gradients reach every replica, so the result is the one-device result up to
    float reassociation. Checkpoints, history and the exported model are those of ``run_stage``.

    Args:
      stage: :class:`~smdjax.dense.train.StageConfig`; ``stage.batch_size`` must be divisible by
        the mesh size.
      run_stage_kwargs: passed on (``checkpoint_every``, ``log_every``, ``progress``, ``metadata``).

    Returns:
      ``(trained model, history)`` as :func:`~smdjax.dense.train.run_stage`.
    """
    from smdjax.dense import train

    check_divisible(int(stage.batch_size), mesh, f"stage {name!r} batch")

    def sharded_batch():
        return shard_batch(next_batch(), mesh, batch_axis)

    replicated_extra = None if extra is None else replicate(extra, mesh)
    return train.run_stage(
        name,
        replicate_model(model, mesh),
        loss_fn,
        sharded_batch,
        stage,
        workdir,
        seed,
        extra=replicated_extra,
        **run_stage_kwargs,
    )


def make_data_parallel_step(loss_fn: Callable, graphdef, optimizer, mesh: Mesh, batch: dict, batch_axis: int = 1):
    """The jitted data-parallel training step of :func:`~smdjax.dense.train.run_stage`, shardings explicit.

    ``step(params, opt_state, batch, key) -> (params, opt_state, loss, parts)`` computes
    ``loss_fn(nnx.merge(graphdef, params), batch, key, None)`` and one ``optimizer`` update exactly as
    ``run_stage`` does; ``params``/``opt_state`` in and out are replicated, ``batch`` (a dict like the
    example ``batch``) is split along ``batch_axis``. Put inputs with :func:`replicate` /
    :func:`shard_batch` to avoid copies.
    """
    import optax
    from flax import nnx

    leaves = [x for x in jax.tree.leaves(batch) if np.ndim(x) > batch_axis]
    if leaves:
        check_divisible(int(np.shape(leaves[0])[batch_axis]), mesh, "training batch")
    rep = replicated_sharding(mesh)
    batch_shardings = jax.tree.map(lambda x: batch_sharding(mesh, np.ndim(x), batch_axis), batch)

    def step(params, opt_state, batch, key):
        def f(p):
            return loss_fn(nnx.merge(graphdef, p), batch, key, None)

        (loss, parts), grads = jax.value_and_grad(f, has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, parts

    return jax.jit(step, in_shardings=(rep, rep, batch_shardings, rep), out_shardings=rep)


def synthetic_triplets(batch_size: int, num_points: int = 64, num_skeleton: int = 6, seed: int = 0) -> dict:
    """A seeded synthetic triplet batch laid out as :meth:`smdjax.dense.train.TripletSampler.batch`.

    For benchmarks and tests of data-parallel training (no dataset generation). Cloud ``b`` is
    cloud ``a``'s template points permuted and jittered (same object, another deformation), ``c``
    another random object; the last 8 points of every cloud are padding.

    Returns ``points (3, B, N, 3) [m]``, ``mask (3, B, N)``, ``template (3, B, N, 3)``,
    ``skeleton_index (3, B, S)``, ``skeleton_valid (3, B, S)``.
    """
    rng = np.random.default_rng(seed)
    template = rng.uniform(size=(3, batch_size, num_points, 3)).astype(np.float32)
    perm = rng.permutation(num_points)
    template[1] = template[0][:, perm]
    points = 0.2 * template + 0.005 * rng.normal(size=template.shape).astype(np.float32)
    mask = np.ones((3, batch_size, num_points), bool)
    mask[..., -8:] = False
    points = points * mask[..., None]
    skeleton = rng.integers(0, num_points - 8, size=(3, batch_size, num_skeleton)).astype(np.int32)
    return {
        "points": points.astype(np.float32),
        "mask": mask,
        "template": template,
        "skeleton_index": skeleton,
        "skeleton_valid": np.ones((3, batch_size, num_skeleton), bool),
    }


# ---------------------------------------------------------------------------------------------
# Pure-JAX batched work over the mesh
# ---------------------------------------------------------------------------------------------
def shard_over_batch(fn: Callable, mesh: Mesh, batched: Sequence[bool], axis_name: str = BATCH_AXIS) -> Callable:
    """``jax.shard_map`` of ``fn`` over the leading axis of the arguments marked in ``batched``.

    Each device runs ``fn`` on its ``1/n`` slice of the batched arguments (whole pytrees, leading
    axis) and a full copy of the others; every output has the batch as its leading axis and is
    concatenated back. ``fn`` must treat batch items independently (no reduction over the batch).
    """
    in_specs = tuple(PartitionSpec(axis_name) if b else PartitionSpec() for b in batched)
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=PartitionSpec(axis_name), check_vma=False)


class ShardedRollout:
    """A batched pure-JAX rollout whose ``B`` worlds are split over a mesh (protocol ``Rollout``).

    Built by :func:`make_sharded_rollout`. Call: ``rollout(state, rigid_poses (B, F+1, 7),
    grasp_targets (B, F+1, G, 4)) -> (final_state, particle_trajectory (B, F+1, P, 3))``; each device
    runs the backend's rollout of ``B / n`` worlds (``per_device``) under ``jax.shard_map``, so it
    composes with ``jax.jit`` and ``jax.grad`` like the backend's own rollout.

    Attributes:
      scene, num_worlds (``B``), num_frames (``F``): as the protocol; mesh: the device mesh;
      per_device: the one-device rollout of ``B / n`` worlds.
    """

    def __init__(self, per_device, mesh: Mesh, axis_name: str = BATCH_AXIS):
        self.per_device = per_device
        self.mesh = mesh
        self.axis_name = axis_name
        self.scene = per_device.scene
        self.num_frames = per_device.num_frames
        self.num_worlds = per_device.num_worlds * mesh_size(mesh, axis_name)
        self._fn = shard_over_batch(lambda s, p, g: per_device(s, p, g), mesh, (True, True, True), axis_name)

    def initial_state(self):
        """The scene's initial state for all ``B`` worlds ``(B, P, 3)``, split over the mesh (jit-able)."""
        import jax.numpy as jnp

        from .sim.base import SimState

        s = self.per_device.initial_state()
        n = mesh_size(self.mesh, self.axis_name)
        full = SimState(
            particle_q=jnp.concatenate([jnp.asarray(s.particle_q)] * n),
            particle_qd=jnp.concatenate([jnp.asarray(s.particle_qd)] * n),
        )
        return jax.lax.with_sharding_constraint(full, batch_sharding(self.mesh, 3, 0, self.axis_name))

    def __call__(self, state, rigid_poses, grasp_targets):
        b = self.num_worlds
        for what, x in (("state.particle_q", state.particle_q), ("rigid_poses", rigid_poses)):
            if np.shape(x)[0] != b:
                raise ValueError(f"ShardedRollout: {what} has {np.shape(x)[0]} worlds, expected {b}")
        return self._fn(state, rigid_poses, grasp_targets)


def make_sharded_rollout(
    scene, num_worlds: int, num_frames: int, mesh: Mesh, backend: str = "mjx", axis_name: str = BATCH_AXIS, **options
) -> ShardedRollout:
    """A :class:`ShardedRollout` of ``num_worlds`` worlds of ``scene`` over ``mesh``.

    ``backend`` must be a pure-JAX backend (``"mjx"``); Newton worlds are split over processes
    instead (:func:`run_newton_worlds`). ``options`` go to :func:`smdjax.sim.get_backend`.

    Raises:
      ValueError: ``num_worlds`` not divisible by the mesh size, or a non-JAX backend.
    """
    from .sim import get_backend

    if backend != "mjx":
        raise ValueError(
            f"make_sharded_rollout: backend {backend!r} is not pure JAX; shard Newton worlds over processes "
            "with smdjax.parallel.run_newton_worlds"
        )
    per = check_divisible(int(num_worlds), mesh, "num_worlds", axis_name)
    return ShardedRollout(get_backend(backend, **options).make_rollout(scene, per, num_frames), mesh, axis_name)


@dataclasses.dataclass(frozen=True)
class RestartsResult:
    """Result of :func:`sharded_restarts`.

    Attributes:
      deltas: ``(R, K, 6)`` best waypoint offsets of each restart ([m], [rad] tangent offsets).
      losses: ``(R,)`` their unperturbed (world 0) losses.
      loss_history: ``(steps, R)`` unperturbed loss of every iterate.
      best_restart: index of the lowest loss.
    """

    deltas: np.ndarray
    losses: np.ndarray
    loss_history: np.ndarray
    best_restart: int


def sharded_restarts(
    rollout,
    state,
    start_pose,
    reference,
    grasp_targets,
    problem,
    config,
    init_deltas,
    mesh: Mesh,
    axis_name: str = BATCH_AXIS,
) -> RestartsResult:
    """``R`` independent runs of the waypoint optimiser of :mod:`smdjax.optim.gradient`, split over the mesh.

    Restart ``r`` starts from ``init_deltas[r]`` and takes ``config.steps`` steps of
    :func:`~smdjax.optim.gradient.make_stage_step` (randomised smoothing over the rollout's ``B``
    worlds with the same noise as :func:`~smdjax.optim.gradient.optimize_stage`: seeded by
    ``config.seed``, world 0 unperturbed). The step is ``vmap``-ed over restarts and ``shard_map``-ed
    over ``mesh`` (``R / n`` restarts per device); like ``optimize_stage`` the iterate with the
    lowest unperturbed loss of each restart is kept. ``rollout`` must be pure JAX (MJX).

    Args:
      rollout: a one-device rollout of ``B`` worlds; state: its ``SimState`` ``(B, P, 3)``;
      start_pose: ``(7,)``; reference: ``(K, 7)``; grasp_targets: ``(B, F+1, G, 4)``;
      problem: :class:`~smdjax.optim.gradient.KeypointProblem`; config: ``OptimConfig``;
      init_deltas: ``(R, K, 6)``, ``R`` divisible by the mesh size.
    """
    import jax.numpy as jnp

    from .optim import gradient

    init_deltas = np.asarray(init_deltas, np.float32)
    r, k = init_deltas.shape[:2]
    check_divisible(r, mesh, "restarts", axis_name)
    if reference.shape[0] != k:
        raise ValueError(f"sharded_restarts: init_deltas has {k} waypoints, reference {reference.shape[0]}")
    step, optimizer = gradient.make_stage_step(rollout, config)
    rng = np.random.default_rng(config.seed)
    noise = rng.normal(scale=config.smoothing_std, size=(rollout.num_worlds, k, 6)).astype(np.float32)
    noise[0] = 0.0
    args = replicate(
        (
            jnp.asarray(noise),
            jnp.asarray(reference, jnp.float32),
            jnp.asarray(start_pose, jnp.float32),
            state,
            jnp.asarray(grasp_targets, jnp.float32),
            jax.tree.map(jnp.asarray, problem),
        ),
        mesh,
    )

    def restart_step(delta, opt_state, noise, *rest):
        def one(d, o):
            new_d, new_o, _, terms = step(d, o, noise, *rest)
            return new_d, new_o, terms["loss"][0]

        return jax.vmap(one)(delta, opt_state)

    batched = (True, True) + (False,) * len(args)
    sharded_step = jax.jit(shard_over_batch(restart_step, mesh, batched, axis_name))
    delta = shard_batch(jnp.asarray(init_deltas), mesh, 0, axis_name)
    opt_state = jax.jit(jax.vmap(optimizer.init), out_shardings=batch_sharding(mesh, 1, 0, axis_name))(delta)
    best_delta = np.array(init_deltas)
    best_loss = np.full(r, np.inf)
    history = []
    for _ in range(config.steps):
        new_delta, opt_state, loss = sharded_step(delta, opt_state, *args)
        loss = np.asarray(loss)
        better = loss < best_loss
        best_delta[better] = np.asarray(delta)[better]
        best_loss[better] = loss[better]
        history.append(loss)
        delta = new_delta
    if not np.all(np.isfinite(best_loss)):
        raise gradient.OptimizationError(
            f"restarts {np.flatnonzero(~np.isfinite(best_loss)).tolist()} never had a finite loss"
        )
    return RestartsResult(best_delta, best_loss, np.asarray(history), int(np.argmin(best_loss)))


# ---------------------------------------------------------------------------------------------
# Newton: one process per device
# ---------------------------------------------------------------------------------------------
def partition_worlds(num_worlds: int, num_groups: int) -> list[np.ndarray]:
    """Split world indices ``0 .. B-1`` into ``num_groups`` contiguous groups of near-equal size.

    Returns a list of ``(B_i,)`` int arrays (sizes differ by at most one, larger groups first).

    Raises:
      ValueError: fewer worlds than groups, or no group.
    """
    if num_groups < 1:
        raise ValueError(f"partition_worlds: need at least one group, got {num_groups}")
    if num_worlds < num_groups:
        raise ValueError(f"partition_worlds: {num_worlds} worlds cannot fill {num_groups} device groups")
    return np.array_split(np.arange(num_worlds), num_groups)


def _newton_env(device: str) -> dict[str, str]:
    """Environment of a worker process for Warp ``device`` ("cpu" or "cuda:i")."""
    if device == "cpu":
        return {"JAX_PLATFORMS": "cpu"}
    if device.startswith("cuda:"):
        return {"CUDA_VISIBLE_DEVICES": device.split(":", 1)[1], "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    raise ValueError(f"Newton worker device must be 'cpu' or 'cuda:<i>', got {device!r}")


def newton_group_rollout(scene, particle_q, particle_qd, rigid_poses, grasp_targets, device: str = "cpu", capture=True):
    """Run one group of Newton worlds in this process on Warp ``device`` (what each worker runs).

    Args:
      particle_q, particle_qd: ``(B_i, P, 3)`` [m], [m/s]; rigid_poses: ``(B_i, F+1, 7)``;
      grasp_targets: ``(B_i, F+1, G, 4)``; device: ``"cpu"`` or ``"cuda:0"`` (inside a worker the
        GPU it owns is always ``cuda:0``: only that one is visible).

    Returns:
      ``(particle_trajectory (B_i, F+1, P, 3), final_qd (B_i, P, 3))`` as numpy float32.
    """
    import jax.numpy as jnp
    import warp as wp

    from .sim import get_backend
    from .sim.base import SimState

    wp.init()
    wp.set_device(device)
    rigid_poses = np.asarray(rigid_poses, np.float32)
    rollout = get_backend("newton", device=device, graph_capture=capture).make_rollout(
        scene, rigid_poses.shape[0], rigid_poses.shape[1] - 1
    )
    state = SimState(jnp.asarray(particle_q, jnp.float32), jnp.asarray(particle_qd, jnp.float32))
    final, trajectory = rollout(state, jnp.asarray(rigid_poses), jnp.asarray(grasp_targets, jnp.float32))
    return np.asarray(trajectory), np.asarray(final.particle_qd)


def _newton_worker(conn, env: dict, warp_device: str, payload: tuple, capture: bool) -> None:
    """Entry point of one spawned worker: set its environment, run its group, send the result."""
    try:
        os.environ.update(env)
        result = newton_group_rollout(*payload, device=warp_device, capture=capture)
        conn.send(("ok", result))
    except BaseException:  # noqa: BLE001 - everything goes back to the parent
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


def run_newton_worlds(
    scene,
    particle_q,
    particle_qd,
    rigid_poses,
    grasp_targets,
    devices: Sequence[str],
    timeout: float = NEWTON_WORKER_TIMEOUT,
    capture: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Newton rollouts of ``B`` worlds split over devices, one ``spawn``-ed process per device.

    The worlds are cut into ``len(devices)`` contiguous groups (:func:`partition_worlds`); worker
    ``i`` gets group ``i``, sees only its device (``CUDA_VISIBLE_DEVICES`` for ``"cuda:j"``,
    ``JAX_PLATFORMS=cpu`` for ``"cpu"``), calls ``wp.set_device`` and runs the public Newton rollout of
    its worlds (:func:`newton_group_rollout`). The trajectories are gathered back in world order.
    Newton worlds never interact (``ModelBuilder.replicate``), so the result equals one process
    running all worlds. ``devices`` may repeat (``["cpu", "cpu"]`` runs two CPU processes).

    Args:
      particle_q, particle_qd: ``(B, P, 3)`` [m], [m/s]; rigid_poses: ``(B, F+1, 7)``;
      grasp_targets: ``(B, F+1, G, 4)``; devices: Warp devices (``"cpu"``, ``"cuda:0"``, ...);
      timeout: [s] per worker; capture: Warp graph capture in the workers (worth it for long
        rollouts; off saves the capture time of short ones).

    Returns:
      ``(particle_trajectory (B, F+1, P, 3) [m], final_qd (B, P, 3) [m/s])`` numpy float32.

    Raises:
      ValueError: input shapes do not match the scene (checked before any process starts).
      ParallelError: a worker raised (its traceback is in the message), died or timed out.
    """
    arrays = [np.asarray(a, np.float32) for a in (particle_q, particle_qd, rigid_poses, grasp_targets)]
    b, f1 = arrays[0].shape[0], arrays[2].shape[1] if arrays[2].ndim == 3 else -1
    p, g = scene.num_particles, len(np.asarray(scene.grasp_indices).reshape(-1))
    expected = {
        "particle_q": (b, p, 3),
        "particle_qd": (b, p, 3),
        "rigid_poses": (b, f1, 7),
        "grasp_targets": (b, f1, g, 4),
    }
    for (name, want), a in zip(expected.items(), arrays):
        if a.shape != want:
            raise ValueError(f"run_newton_worlds: {name} has shape {a.shape}, expected {want}")
    groups = partition_worlds(b, len(devices))
    envs = [_newton_env(d) for d in devices]
    ctx = multiprocessing.get_context("spawn")
    workers = []
    for device, env, idx in zip(devices, envs, groups):
        parent, child = ctx.Pipe(duplex=False)
        payload = (scene, *(a[idx] for a in arrays))
        warp_device = "cpu" if device == "cpu" else "cuda:0"
        proc = ctx.Process(target=_newton_worker, args=(child, env, warp_device, payload, capture), daemon=True)
        proc.start()
        child.close()
        workers.append((device, proc, parent))
    results = []
    try:
        for device, proc, conn in workers:
            if not conn.poll(timeout):
                raise ParallelError(f"Newton worker on {device} gave no result within {timeout:.0f} s")
            try:
                status, value = conn.recv()
            except EOFError:
                raise ParallelError(f"Newton worker on {device} died (exit code {proc.exitcode})") from None
            if status != "ok":
                raise ParallelError(f"Newton worker on {device} failed:\n{value}")
            results.append(value)
    finally:
        for _, proc, conn in workers:
            conn.close()
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
                proc.join()
    trajectory = np.concatenate([r[0] for r in results])
    final_qd = np.concatenate([r[1] for r in results])
    return trajectory, final_qd
