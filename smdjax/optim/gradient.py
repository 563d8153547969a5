"""Gradient optimisation of end-effector waypoints through a differentiable rollout (paper eq. 6).

Decision variables: ``K`` waypoints of the rigid body's pose, each a tangent-space offset
``delta_k (6,) = [dp [m], dw [rad]]`` from a reference waypoint (see ``smdjax.geometry``). The
rollout's rigid-pose input is the piecewise geodesic interpolation from the current pose through the
waypoints, reached at evenly spaced frames. ``B`` restarts run as ``B`` simulator worlds in one
rollout call; the best one is executed.

Loss per world (all terms jit-compiled JAX):

    w_pos c_pos + w_ori c_ori            on C_sparse at the final frame
                                          (k_r = phi_r(P_ee): rigid transform of the final pose;
                                           k_d = tracked deformable keypoints from the rollout)
  + w_smooth sum_k |delta_k - delta_{k-1}|^2  (smooth, short motions)
  + w_table sum relu(z_min - z(k_r))^2       (keep the rigid body above the table)
  + w_reach sum_k reach(TCP(waypoint_k))     (only with ``reachability=True``: the arm's IK
                                              residual and joint-limit cost, ``smdjax.arm``)

The loss landscape through frictional cloth contact is rough at millimetre scale (gradients are
exact but locally erratic), so the optimiser follows a *smoothed* gradient: the ``B`` worlds of one
rollout evaluate the same waypoints under fixed Gaussian perturbations (std ``smoothing_std``,
world 0 unperturbed) and the objective is their mean (randomised smoothing with common random
numbers). The iterate with the lowest unperturbed loss is returned.

Optimiser: optax ``clip_by_global_norm -> adam`` under ``apply_if_finite`` (a NaN/inf gradient
skips the update instead of corrupting the iterate). A skipped update leaves the iterate, and so
the next gradient, unchanged: after ``max_nonfinite`` consecutive skips the stage stops and returns
its best finite iterate with a warning (``apply_if_finite`` would otherwise apply the NaN update).
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import arm, costs, geometry
from ..sim.base import Rollout, SimState


class OptimizationError(RuntimeError):
    """The optimiser could not produce a finite solution."""


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """Static options of the waypoint optimiser (hashable; plain values)."""

    steps: int = 40
    learning_rate: float = 0.05
    final_learning_rate: float = 0.005
    replan_steps: int = 10  # iterations of each warm-started re-plan of the closed loop
    num_waypoints: int = 3
    restarts: int = 2  # worlds per rollout (smoothing samples)
    smoothing_std: float = 0.01  # [m] / [rad] std of the smoothing perturbations
    clip_norm: float = 1.0
    w_pos: float = 1.0
    w_ori: float = 0.1
    w_smooth: float = 0.05
    w_table: float = 50.0
    table_clearance: float = 0.015  # [m] lowest allowed keypoint height
    seed: int = 0
    max_nonfinite: int = 5
    # Ablation switch: False stops the gradient through the simulated deformable keypoints, so only
    # the rigid path k_r = phi_r(P_ee) is differentiated (the rollout still runs).
    through_simulation: bool = True
    # First guess of the waypoints: "kabsch" (pose aligning the rigid C_sparse keypoints with the
    # deformable ones, reached along a geodesic) or "stay" (all waypoints at the current pose).
    initial_guess: str = "stay"
    # Differentiable reachability of robot B's arm (``smdjax.arm.reachability_cost``): the TCP
    # poses of the K waypoints (rigid pose composed with ``tcp_in_rigid``) must be reachable by a
    # Panda-like arm standing at ``arm_base_pose`` (7 numbers, world frame; ``None``: the default
    # placement ``smdjax.arm.default_arm_base_pose(scene)`` beside the deformable). The cost is 1
    # per (1 cm)^2 of IK position residual, (0.1 rad)^2 of rotation residual, and near a joint limit.
    reachability: bool = False
    w_reach: float = 0.01
    arm_base_pose: tuple[float, ...] | None = None
    tcp_in_rigid: tuple[float, ...] = arm.TCP_IN_RIGID
    # Which optimiser solves an interaction stage (``smdjax.optim.get_optimizer``): "gradient"
    # (this module), "cem" (sampling over the same waypoint offsets, ``smdjax.optim.sampling``) or
    # "rekep" (ReKep's solver over the subgoal pose, no physics, ``smdjax.optim.rekep``).
    method: str = "gradient"
    # CEM: ``steps`` iterations, population = the rollout's worlds (``restarts``); the elites are
    # the best ``cem_elite_fraction`` of it; the sampling std starts at ``cem_std_position`` [m] /
    # ``cem_std_rotation`` [rad] per waypoint offset, never falls below ``cem_min_std``, and each
    # update keeps ``cem_momentum`` of the old mean and std.
    cem_elite_fraction: float = 0.2
    cem_std_position: float = 0.03
    cem_std_rotation: float = 0.15
    cem_min_std: float = 0.002
    cem_momentum: float = 0.2
    # ReKep: scipy dual_annealing with at most ``rekep_maxfun`` objective calls, its local search
    # SLSQP with ``rekep_maxiter`` iterations; the subgoal's position is searched in the box around
    # the current pose and the held deformable keypoints, padded by the rigid keypoints' reach from
    # the body origin plus ``rekep_position_margin`` [m]; the rotation vector in [-pi, pi]^3.
    rekep_maxfun: int = 5000
    rekep_maxiter: int = 200
    rekep_position_margin: float = 0.05

    def __post_init__(self):
        # command-line lists become tuples (the config stays hashable)
        for name in ("arm_base_pose", "tcp_in_rigid"):
            value = getattr(self, name)
            if value is not None:
                value = tuple(float(v) for v in value)
                if len(value) != 7:
                    raise ValueError(f"optim.{name} must be 7 numbers [px, py, pz, qx, qy, qz, qw], got {value}")
                object.__setattr__(self, name, value)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class KeypointProblem:
    """Arrays of one interaction stage's constraint (traced values, not options).

    Attributes:
      rigid_body_points: ``(N_s, 3)`` [m] C_sparse rigid keypoints in the rigid body frame.
      deformable_particles: ``(N_s,)`` int32 particle indices of the C_sparse deformable keypoints.
      deformable_offsets: ``(N_s, 3)`` [m] correction added to the simulated deformable keypoints
        (observed minus model position at the start; zero in privileged mode).
      plane_order: ``(3,)`` int32 triple spanning the directional planes.
      table_points: ``(M, 3)`` [m] rigid body-frame points kept above the table.
      plane_target: ``(3,)`` the directional target of :func:`smdjax.costs.keypoint_cost`, or None (the
        paper's parallel planes); pair_offsets: ``(N_s, 3)`` [m] its positional target, or None (the
        paper's coinciding keypoints).
    """

    rigid_body_points: np.ndarray
    deformable_particles: np.ndarray
    deformable_offsets: np.ndarray
    plane_order: np.ndarray
    table_points: np.ndarray
    plane_target: np.ndarray | None = None
    pair_offsets: np.ndarray | None = None


def waypoint_frames(num_frames: int, num_waypoints: int) -> np.ndarray:
    """Frames ``(K,)`` at which the K waypoints are reached (the last one at ``num_frames``)."""
    return np.round(np.linspace(0, num_frames, num_waypoints + 1)[1:]).astype(np.int32)


def interpolate_waypoints(start_pose: jax.Array, waypoints: jax.Array, num_frames: int) -> jax.Array:
    """Per-frame poses ``(..., F + 1, 7)`` from ``start_pose (..., 7)`` through ``waypoints (..., K, 7)``."""
    k = waypoints.shape[-2]
    knots = jnp.concatenate([start_pose[..., None, :], waypoints], axis=-2)
    frames = np.concatenate([[0], waypoint_frames(num_frames, k)])
    f = np.arange(num_frames + 1)
    seg = np.clip(np.searchsorted(frames, f, side="right") - 1, 0, k - 1)
    t = (f - frames[seg]) / np.maximum(frames[seg + 1] - frames[seg], 1)
    a = knots[..., seg, :]
    b = knots[..., seg + 1, :]
    return geometry.pose_interpolate(a, b, jnp.asarray(t, a.dtype))


def stage_loss(
    deltas: jax.Array,
    reference: jax.Array,
    start_pose: jax.Array,
    state: SimState,
    grasp_targets: jax.Array,
    problem: KeypointProblem,
    rollout: Rollout,
    config: OptimConfig,
) -> tuple[jax.Array, dict]:
    """Total loss (sum over worlds) and per-world terms for waypoint offsets ``deltas (B, K, 6)``."""
    waypoints, poses = stage_motion(deltas, reference, start_pose, rollout.num_frames)
    _, trajectory = rollout(state, poses, grasp_targets)
    base = arm_base(config, rollout.scene) if config.reachability else None
    per_world_loss, terms = trajectory_loss(deltas, waypoints, poses, trajectory, problem, config, base)
    return jnp.sum(per_world_loss), terms


def stage_motion(deltas: jax.Array, reference: jax.Array, start_pose: jax.Array, num_frames: int):
    """The waypoints ``(B, K, 7)`` at offsets ``deltas (B, K, 6)`` from ``reference (K, 7)`` and the
    rollout's per-frame rigid poses ``(B, F + 1, 7)`` from ``start_pose (7,)`` through them."""
    waypoints = geometry.pose_retract(reference, deltas)
    poses = interpolate_waypoints(jnp.broadcast_to(start_pose, deltas.shape[:1] + (7,)), waypoints, num_frames)
    return waypoints, poses


def trajectory_loss(
    deltas: jax.Array,
    waypoints: jax.Array,
    poses: jax.Array,
    trajectory: jax.Array,
    problem: KeypointProblem,
    config: OptimConfig,
    base: jax.Array | None = None,
) -> tuple[jax.Array, dict]:
    """Per-world loss ``(B,)`` and terms of :func:`stage_loss` from the rollout of :func:`stage_motion`
    (``trajectory (B, F + 1, P, 3)`` [m]); ``base (7,)``: robot B's arm base (with ``reachability``)."""
    final_pose = poses[:, -1]
    rigid_kp = geometry.transform_points(final_pose, jnp.asarray(problem.rigid_body_points))
    final_q = trajectory[:, -1] if config.through_simulation else jax.lax.stop_gradient(trajectory[:, -1])
    deform_kp = final_q[:, problem.deformable_particles] + problem.deformable_offsets

    def per_world(rk, dk):
        order = jnp.asarray(problem.plane_order)
        return costs.keypoint_cost(
            rk, dk, order, config.w_pos, config.w_ori, problem.plane_target, problem.pair_offsets
        )

    cost, terms = jax.vmap(per_world)(rigid_kp, deform_kp)
    steps = jnp.diff(jnp.concatenate([jnp.zeros_like(deltas[:, :1]), deltas], axis=1), axis=1)
    smooth = jnp.sum(steps**2, axis=(1, 2))
    low = geometry.transform_points(waypoints, jnp.asarray(problem.table_points)[None])[..., 2]
    table = jnp.sum(jax.nn.relu(config.table_clearance - low) ** 2, axis=(1, 2))
    per_world_loss = cost + config.w_smooth * smooth + config.w_table * table
    terms = dict(terms, smooth=smooth, table=table)
    if config.reachability:
        reach = reachability_at(waypoints, base, config)
        per_world_loss = per_world_loss + config.w_reach * reach
        terms["reach"] = reach
    terms["loss"] = per_world_loss
    return per_world_loss, terms


def arm_base(config: OptimConfig, scene) -> jax.Array:
    """Robot B's arm base ``(7,)``: ``config.arm_base_pose`` or the default placement beside ``scene``
    (a constant of the static scene, so the jitted step compiles once per rollout)."""
    return jnp.asarray(arm.resolve_arm_base_pose(config.arm_base_pose, scene))


def reachability_term(waypoints: jax.Array, scene, config: OptimConfig) -> jax.Array:
    """Per-world arm reachability cost ``(B,)`` of rigid-body ``waypoints (B, K, 7)`` (summed over K),
    the arm standing at :func:`arm_base`."""
    return reachability_at(waypoints, arm_base(config, scene), config)


def reachability_at(waypoints: jax.Array, base: jax.Array, config: OptimConfig) -> jax.Array:
    """:func:`reachability_term` with the arm standing at ``base (7,)``."""
    tcp = arm.tcp_poses(waypoints, config.tcp_in_rigid)
    return jnp.sum(_reachability_cost(tcp, base), axis=-1)


#: ``smdjax.arm.reachability_cost`` compiled on its own when ``stage_loss`` runs outside ``jit``.
_reachability_cost = jax.jit(arm.reachability_cost)


@dataclasses.dataclass(frozen=True)
class OptimResult:
    """Best waypoints and the optimisation record.

    Attributes:
      poses: ``(F + 1, 7)`` per-frame poses of the best restart.
      waypoints: ``(K, 7)`` its waypoints; deltas: ``(K, 6)`` the best offsets.
      best_world: 0 (the unperturbed world); loss_history: ``(steps, B)`` per-world losses.
      terms: loss terms (c_pos [m], c_ori [rad], ...) of the best iterate; initial_terms: of the first.
      skipped_steps: updates skipped because the gradient was NaN/inf (``optax.apply_if_finite``);
        nonzero means the rollout's gradient broke somewhere and is worth a look. After
        ``max_nonfinite`` consecutive skips the stage stops early (``len(terms_history)`` iterations ran).
      wall_time: [s].
    """

    poses: np.ndarray
    waypoints: np.ndarray
    deltas: np.ndarray
    best_world: int
    loss_history: np.ndarray
    terms: dict
    initial_terms: dict
    terms_history: list
    wall_time: float
    skipped_steps: int = 0
    # Simulation work of the optimiser (``None``: not counted; ``smdjax.optim.get_optimizer`` fills
    # them for every method). A world-rollout is one world of one rollout call over the horizon;
    # a gradient rollout (forward and backward through the simulator) counts once, in
    # ``gradient_rollouts``, a forward-only one in ``forward_rollouts``; ``rollouts`` is their sum
    # and ``substeps`` is ``rollouts`` times the scene's substeps per frame times the frames.
    # ``objective_evaluations``: loss evaluations without physics (ReKep's solver).
    rollouts: int | None = None
    forward_rollouts: int | None = None
    gradient_rollouts: int | None = None
    substeps: int | None = None
    objective_evaluations: int | None = None


def make_optimizer(config: OptimConfig) -> optax.GradientTransformation:
    schedule = optax.cosine_decay_schedule(
        config.learning_rate, config.steps, alpha=config.final_learning_rate / config.learning_rate
    )
    return optax.apply_if_finite(
        optax.chain(optax.clip_by_global_norm(config.clip_norm), optax.adam(schedule)),
        max_consecutive_errors=config.max_nonfinite,
    )


def smoothed_loss(delta, noise, reference, start_pose, state, grasp_targets, problem, rollout, config):
    """Mean of :func:`stage_loss` over the worlds for one waypoint offset ``delta (K, 6)`` perturbed by
    ``noise (B, K, 6)``."""
    total, terms = stage_loss(
        delta[None] + noise, reference, start_pose, state, grasp_targets, problem, rollout, config
    )
    return total / noise.shape[0], terms


def make_stage_step(rollout: Rollout, config: OptimConfig) -> Callable:
    """A jitted ``step(delta, opt_state, noise, reference, start_pose, state, targets, problem)``; build once."""
    optimizer = make_optimizer(config)

    def step(delta, opt_state, noise, reference, start_pose, state, grasp_targets, problem):
        (loss, terms), grads = jax.value_and_grad(smoothed_loss, has_aux=True)(
            delta, noise, reference, start_pose, state, grasp_targets, problem, rollout, config
        )
        updates, opt_state = optimizer.update(grads, opt_state, delta)
        return optax.apply_updates(delta, updates), opt_state, loss, terms

    return jax.jit(step), optimizer


def optimize_stage(
    rollout: Rollout,
    state: SimState,
    start_pose: np.ndarray,
    reference: np.ndarray,
    grasp_targets: np.ndarray,
    problem: KeypointProblem,
    config: OptimConfig,
    init_deltas: np.ndarray | None = None,
    step_fn: tuple | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> OptimResult:
    """Optimise waypoint offsets for one horizon (``rollout.num_frames`` frames, ``B = rollout.num_worlds``).

    Args:
      state: ``SimState`` with ``B`` worlds (all the current state).
      start_pose: ``(7,)`` current rigid pose; reference: ``(K, 7)`` reference waypoints.
      grasp_targets: ``(B, F + 1, G, 4)`` robot A's targets over the horizon.
      init_deltas: ``(K, 6)`` warm start.
      step_fn: the result of :func:`make_stage_step` to reuse its compilation.
    """
    t0 = time.perf_counter()
    k = reference.shape[0]
    delta = jnp.zeros((k, 6), jnp.float32) if init_deltas is None else jnp.asarray(init_deltas, jnp.float32)
    noise = smoothing_noise(config, rollout.num_worlds, k)
    step, optimizer = step_fn or make_stage_step(rollout, config)
    opt_state = optimizer.init(delta)
    args = (
        jnp.asarray(reference, jnp.float32),
        jnp.asarray(start_pose, jnp.float32),
        state,
        jnp.asarray(grasp_targets, jnp.float32),
        jax.tree_util.tree_map(jnp.asarray, problem),
    )
    log = StageLog(config, delta)
    for i in range(config.steps):
        new_delta, opt_state, _, terms = step(delta, opt_state, noise, *args)
        loss = log.add(i, delta, terms)
        if progress is not None:
            progress(i, loss)
        delta = new_delta
        if int(opt_state.notfinite_count) >= config.max_nonfinite:
            log.stopped_at = i + 1
            break
    return log.result(args[0], args[1], rollout.num_frames, int(opt_state.total_notfinite), t0)


def smoothing_noise(config: OptimConfig, num_worlds: int, num_waypoints: int) -> jax.Array:
    """The smoothing perturbations ``(B, K, 6)`` of one stage (seeded by ``config.seed``; world 0 is 0)."""
    rng = np.random.default_rng(config.seed)
    noise = rng.normal(scale=config.smoothing_std, size=(num_worlds, num_waypoints, 6)).astype(np.float32)
    noise[0] = 0.0  # world 0 evaluates the iterate itself
    return jnp.asarray(noise)


class StageLog:
    """The record of one stage's iterations: per-world losses, terms, the best iterate (lowest loss
    of world 0), early stop; :meth:`result` is the stage's :class:`OptimResult`."""

    def __init__(self, config: OptimConfig, delta: jax.Array):
        self.config = config
        self.history: list = []
        self.terms_history: list = []
        self.best_delta, self.best_loss, self.best_terms = np.asarray(delta), np.inf, None
        self.stopped_at: int | None = None  # iterations run when ``max_nonfinite`` stopped the stage

    def add(self, i: int, delta: jax.Array, terms: dict) -> float:
        """Iteration ``i`` evaluated ``delta (K, 6)`` with per-world ``terms`` (each ``(B,)``); returns
        world 0's loss. Raises :class:`OptimizationError` if the first loss is not finite."""
        per_world = np.asarray(terms["loss"])
        if not np.isfinite(per_world[0]) and i == 0:
            raise OptimizationError("the initial loss is not finite: check the keypoints and the rollout")
        first = {key: float(np.asarray(v)[0]) for key, v in terms.items()}
        if per_world[0] < self.best_loss:
            self.best_delta, self.best_loss, self.best_terms = np.asarray(delta), float(per_world[0]), first
        self.history.append(per_world)
        self.terms_history.append(first)
        return float(per_world[0])

    def result(self, reference: jax.Array, start_pose: jax.Array, num_frames: int, skipped: int, t0: float):
        """The best iterate's poses and the record (``skipped``: updates skipped as non-finite)."""
        config = self.config
        if self.best_terms is None:
            raise OptimizationError("every iterate had a non-finite loss")
        if skipped:
            stop = (
                ""
                if self.stopped_at is None
                else f"; stopped after {self.stopped_at} iterations ({config.max_nonfinite} consecutive "
                "non-finite gradients)"
            )
            warnings.warn(
                f"optimize_stage: {skipped} of {config.steps} updates were skipped because the gradient was "
                f"NaN/inf{stop} (check the rollout's gradient, e.g. with jax_debug_nans)",
                RuntimeWarning,
                stacklevel=3,
            )
        waypoints = geometry.pose_retract(reference, jnp.asarray(self.best_delta))
        poses = interpolate_waypoints(start_pose, waypoints, num_frames)
        return OptimResult(
            poses=np.asarray(poses),
            waypoints=np.asarray(waypoints),
            deltas=self.best_delta,
            best_world=0,
            loss_history=np.asarray(self.history),
            terms=self.best_terms,
            initial_terms=self.terms_history[0],
            terms_history=self.terms_history,
            wall_time=time.perf_counter() - t0,
            skipped_steps=skipped,
        )
