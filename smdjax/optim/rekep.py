"""ReKep's subgoal solver on the same keypoint constraints ("Annot. ReKep", the paper's baseline).

ReKep (Huang et al., 2024) optimises the end-effector's subgoal pose against keypoint constraints
with scipy: ``dual_annealing`` (at most ``rekep_maxfun`` objective calls) whose local search is
SLSQP (``rekep_maxiter`` iterations). Its keypoints on the grasped object move rigidly with the
pose and every other keypoint is held where it was last seen: there is no physics in its loop.
Here the constraints are the episode's C_sparse pairs and the same costs as the gradient method:

    w_pos c_pos + w_ori c_ori        k_r = phi_r(subgoal), k_d = deformable keypoints as last seen
                                      (``state.particle_q[0][deformable_particles] + deformable_offsets``)
  + w_table sum relu(z_min - z(k_r))^2        (keep the rigid body above the table)
  + w_smooth |x|^2                              (stay near the current pose, ReKep's pose term)

over ``x (6,) = [dp [m], dw [rad]]``, the subgoal as a tangent step from the current pose
(``geometry.pose_retract``). Bounds: the rotation vector in ``[-pi, pi]^3``; the position in the box
spanning the current position and the held deformable keypoints, padded by the rigid keypoints'
largest distance from the body origin plus ``rekep_position_margin`` (every pose that puts a rigid
keypoint on a deformable one lies inside). ReKep re-solves later steps of a stage with SLSQP alone
from its last solution; here every call solves from scratch (the objective has no physics, so a
solve costs about a second). The returned motion is the geodesic from the current pose to the
subgoal, its ``K`` waypoints evenly spaced along it.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy import optimize as scipy_optimize

from .. import costs, geometry
from ..sim.base import Rollout, SimState
from .gradient import KeypointProblem, OptimConfig, OptimizationError, OptimResult, interpolate_waypoints

#: SLSQP's finite-difference step (as in ReKep, no analytic gradient): the objective runs in float32,
#: whose rounding (~1e-7 relative) swamps scipy's default step of 1.5e-8.
FINITE_DIFFERENCE_STEP = 1e-4


def subgoal_objective(
    x: jax.Array, start_pose: jax.Array, deformable_keypoints: jax.Array, problem: KeypointProblem, config: OptimConfig
) -> tuple[jax.Array, dict]:
    """ReKep's loss (module docstring) of the subgoal ``pose_retract(start_pose (7,), x (6,))``.

    Args:
      deformable_keypoints: ``(N_s, 3)`` [m] held where they were last seen.

    Returns:
      ``(loss, terms)`` with ``c_pos`` [m], ``c_ori`` [rad], ``ori_confidence``, ``table``, ``smooth``, ``loss``.
    """
    pose = geometry.pose_retract(start_pose, x)
    rigid = geometry.transform_points(pose, jnp.asarray(problem.rigid_body_points))
    cost, terms = costs.keypoint_cost(
        rigid,
        deformable_keypoints,
        jnp.asarray(problem.plane_order),
        config.w_pos,
        config.w_ori,
        problem.plane_target,
        problem.pair_offsets,
    )
    low = geometry.transform_points(pose, jnp.asarray(problem.table_points))[:, 2]
    table = jnp.sum(jax.nn.relu(config.table_clearance - low) ** 2)
    smooth = jnp.sum(x * x)
    loss = cost + config.w_table * table + config.w_smooth * smooth
    return loss, dict(terms, table=table, smooth=smooth, loss=loss)


def make_rekep_step(rollout: Rollout, config: OptimConfig) -> Callable:
    """A jitted ``objective(x (6,), start_pose, deformable_keypoints, problem) -> (loss, terms)``;
    ``rollout`` is not used (no physics), only accepted for the common optimiser interface."""
    del rollout
    return jax.jit(lambda x, start, kd, problem: subgoal_objective(x, start, kd, problem, config))


def held_deformable_keypoints(state: SimState, problem: KeypointProblem) -> np.ndarray:
    """``(N_s, 3)`` [m]: the deformable keypoints where they were last seen (world 0 of ``state``)."""
    q = np.asarray(state.particle_q[0])
    return (q[np.asarray(problem.deformable_particles)] + np.asarray(problem.deformable_offsets)).astype(np.float32)


def search_bounds(start_pose: np.ndarray, deformable_keypoints: np.ndarray, problem: KeypointProblem, config):
    """``(6, 2)`` lower/upper bounds of ``x`` (module docstring)."""
    start = np.asarray(start_pose, np.float64)[:3]
    reach = float(np.max(np.linalg.norm(np.asarray(problem.rigid_body_points), axis=1)))
    pad = reach + config.rekep_position_margin
    lo = np.minimum(start, deformable_keypoints.min(0)) - pad - start
    hi = np.maximum(start, deformable_keypoints.max(0)) + pad - start
    rot = np.full(3, np.pi)
    return np.stack([np.concatenate([lo, -rot]), np.concatenate([hi, rot])], axis=1)


def _relative_step(start_pose: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``x (6,)`` with ``pose_retract(start_pose, x) == pose`` (the inverse of the retraction)."""
    start, pose = jnp.asarray(start_pose), jnp.asarray(pose)
    dw = geometry.quat_log(geometry.quat_multiply(pose[3:], geometry.quat_conjugate(start[3:])))
    return np.asarray(jnp.concatenate([pose[:3] - start[:3], dw]), np.float64)


def optimize_stage_rekep(
    rollout: Rollout,
    state: SimState,
    start_pose: np.ndarray,
    reference: np.ndarray,
    grasp_targets: np.ndarray,
    problem: KeypointProblem,
    config: OptimConfig,
    init_deltas: np.ndarray | None = None,
    step_fn: Callable | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> OptimResult:
    """ReKep's solver; the signature and result of :func:`smdjax.optim.optimize_stage`.

    The rollout is never called (only ``rollout.num_frames`` is read); ``grasp_targets`` is unused.
    The initial guess is the last reference waypoint (shifted by ``init_deltas[-1]`` if given).

    Returns:
      :class:`~smdjax.optim.OptimResult`: ``poses (F + 1, 7)`` along the geodesic to the subgoal,
      ``waypoints (K, 7)`` on it, ``deltas`` their offsets from ``reference``, ``loss_history``
      ``(evaluations, 1)`` the objective at every call, ``terms`` at the subgoal (no physics:
      ``c_pos`` is against the held keypoints), ``rollouts = substeps = 0``,
      ``objective_evaluations`` the solver's calls.
    """
    del grasp_targets
    t0 = time.perf_counter()
    k = reference.shape[0]
    objective = step_fn or make_rekep_step(rollout, config)
    start = jnp.asarray(start_pose, jnp.float32)
    held = held_deformable_keypoints(state, problem)
    kd = jnp.asarray(held)
    jproblem = jax.tree_util.tree_map(jnp.asarray, problem)
    history: list[float] = []

    def f(x: np.ndarray) -> float:
        value = float(objective(jnp.asarray(x, jnp.float32), start, kd, jproblem)[0])
        history.append(value)
        if progress is not None:
            progress(len(history) - 1, value)
        return value if np.isfinite(value) else 1e30

    guess = np.asarray(reference[-1], np.float32)
    if init_deltas is not None:
        guess = np.asarray(geometry.pose_retract(jnp.asarray(guess), jnp.asarray(init_deltas[-1], jnp.float32)))
    bounds = search_bounds(start_pose, held, problem, config)
    x0 = np.clip(_relative_step(start_pose, guess), bounds[:, 0], bounds[:, 1])
    initial_loss, initial_terms = objective(jnp.asarray(x0, jnp.float32), start, kd, jproblem)
    if not np.isfinite(float(initial_loss)):
        raise OptimizationError("the initial ReKep objective is not finite: check the keypoints")
    solution = scipy_optimize.dual_annealing(
        f,
        bounds=bounds,
        x0=x0,
        maxfun=config.rekep_maxfun,
        seed=config.seed,
        minimizer_kwargs={
            "method": "SLSQP",
            "bounds": bounds,
            "options": {"maxiter": config.rekep_maxiter, "eps": FINITE_DIFFERENCE_STEP},
        },
    )
    x = np.asarray(solution.x, np.float32)
    loss, terms = objective(jnp.asarray(x), start, kd, jproblem)
    if not np.isfinite(float(loss)):
        raise OptimizationError(f"ReKep's solver ended at a non-finite objective ({solution.message})")
    subgoal = geometry.pose_retract(start, jnp.asarray(x))
    fractions = jnp.arange(1, k + 1, dtype=jnp.float32) / k
    waypoints = geometry.pose_interpolate(start[None], subgoal[None], fractions)
    ref = jnp.asarray(reference, jnp.float32)
    deltas = jnp.concatenate(
        [
            waypoints[:, :3] - ref[:, :3],
            geometry.quat_log(geometry.quat_multiply(waypoints[:, 3:], geometry.quat_conjugate(ref[:, 3:]))),
        ],
        axis=1,
    )
    poses = interpolate_waypoints(start, waypoints, rollout.num_frames)
    as_floats = lambda t: {key: float(v) for key, v in t.items()}  # noqa: E731
    return OptimResult(
        poses=np.asarray(poses),
        waypoints=np.asarray(waypoints),
        deltas=np.asarray(deltas),
        best_world=0,
        loss_history=np.asarray(history, np.float64)[:, None],
        terms=as_floats(terms),
        initial_terms=as_floats(initial_terms),
        terms_history=[as_floats(terms)],
        wall_time=time.perf_counter() - t0,
        skipped_steps=0,
        rollouts=0,
        forward_rollouts=0,
        gradient_rollouts=0,
        substeps=0,
        objective_evaluations=len(history),
    )
