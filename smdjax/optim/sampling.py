"""Cross-entropy method (CEM) over the waypoint offsets: the sampling baseline of the gradient optimiser.

Same decision variables, rollout and loss as :mod:`smdjax.optim.gradient` (``K`` waypoint offsets
``delta_k (6,)`` from the reference waypoints, :func:`~smdjax.optim.gradient.stage_loss` of the
final frame), but no gradients: each iteration draws a population of ``B`` offset sets from a
diagonal Gaussian, evaluates all of them as the ``B`` worlds of ONE forward rollout call, and
refits the Gaussian to the best ``cem_elite_fraction`` (the elites)::

    mean <- m * mean + (1 - m) * mean(elites)
    std  <- max(m * std + (1 - m) * std(elites), cem_min_std)         (m = cem_momentum)

World 0 always evaluates the current mean and world 1 the best sample so far (elitism), so the
returned iterate is never worse than the initial guess. ``B = rollout.num_worlds`` (the episode's
``optim.restarts``) is the population; ``steps`` is the number of iterations. A non-finite loss
ranks last; an iteration whose elites are not all finite does not update the Gaussian and is
counted in ``skipped_steps``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry
from ..sim.base import Rollout, SimState
from .gradient import KeypointProblem, OptimConfig, OptimizationError, OptimResult, interpolate_waypoints, stage_loss

#: The smallest population CEM accepts (mean, best-so-far and at least two samples).
MIN_POPULATION = 4


def make_cem_step(rollout: Rollout, config: OptimConfig) -> Callable:
    """A jitted ``evaluate(deltas (B, K, 6), reference, start_pose, state, targets, problem) -> terms``
    (per-world loss terms of :func:`stage_loss`, forward only); build once per rollout and config."""

    def evaluate(deltas, reference, start_pose, state, grasp_targets, problem):
        _, terms = stage_loss(deltas, reference, start_pose, state, grasp_targets, problem, rollout, config)
        return terms

    return jax.jit(evaluate)


def _initial_std(config: OptimConfig, num_waypoints: int) -> np.ndarray:
    std = np.array([config.cem_std_position] * 3 + [config.cem_std_rotation] * 3, np.float32)
    return np.tile(std, (num_waypoints, 1))


def _check(config: OptimConfig, population: int) -> None:
    if population < MIN_POPULATION:
        raise ValueError(
            f"optim.method=cem needs a population of at least {MIN_POPULATION} worlds "
            f"(optim.restarts), got {population}"
        )
    if not 0.0 < config.cem_elite_fraction <= 0.5:
        raise ValueError(f"optim.cem_elite_fraction must be in (0, 0.5], got {config.cem_elite_fraction}")
    if not 0.0 <= config.cem_momentum < 1.0:
        raise ValueError(f"optim.cem_momentum must be in [0, 1), got {config.cem_momentum}")


def optimize_stage_cem(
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
    """CEM over the waypoint offsets; the signature and result of :func:`smdjax.optim.optimize_stage`.

    Args:
      state: ``SimState`` with ``B`` worlds (all the current state); ``B`` is the population.
      start_pose: ``(7,)``; reference: ``(K, 7)``; grasp_targets: ``(B, F + 1, G, 4)``.
      init_deltas: ``(K, 6)`` mean of the first Gaussian (default zeros).
      step_fn: the result of :func:`make_cem_step` to reuse its compilation.

    Returns:
      :class:`~smdjax.optim.OptimResult`; ``best_world`` is the world of the best sample in its
      iteration, ``loss_history (steps, B)`` every sample's loss, ``terms_history`` each iteration's
      best sample, ``forward_rollouts = steps * B`` (no gradient rollouts).
    """
    t0 = time.perf_counter()
    b = rollout.num_worlds
    _check(config, b)
    k = reference.shape[0]
    n_elite = max(2, int(round(config.cem_elite_fraction * b)))
    rng = np.random.default_rng(config.seed)
    mean = np.zeros((k, 6), np.float32) if init_deltas is None else np.asarray(init_deltas, np.float32)
    std = _initial_std(config, k)
    evaluate = step_fn or make_cem_step(rollout, config)
    args = (
        jnp.asarray(reference, jnp.float32),
        jnp.asarray(start_pose, jnp.float32),
        state,
        jnp.asarray(grasp_targets, jnp.float32),
        jax.tree_util.tree_map(jnp.asarray, problem),
    )
    best_delta, best_loss, best_terms, best_world = mean.copy(), np.inf, None, 0
    history, terms_history, initial_terms = [], [], None
    skipped = 0
    for i in range(config.steps):
        samples = mean[None] + std[None] * rng.standard_normal((b, k, 6)).astype(np.float32)
        samples[0] = mean
        samples[1] = best_delta
        terms = {key: np.asarray(v) for key, v in evaluate(jnp.asarray(samples), *args).items()}
        loss = np.where(np.isfinite(terms["loss"]), terms["loss"], np.inf)
        if i == 0:
            if not np.isfinite(loss[0]):
                raise OptimizationError("the initial loss is not finite: check the keypoints and the rollout")
            initial_terms = {key: float(v[0]) for key, v in terms.items()}
        order = np.argsort(loss, kind="stable")
        top = int(order[0])
        terms_history.append({key: float(v[top]) for key, v in terms.items()})
        if loss[top] < best_loss:
            best_delta, best_loss, best_world = samples[top].copy(), float(loss[top]), top
            best_terms = terms_history[-1]
        history.append(terms["loss"])
        elites = samples[order[:n_elite]]
        if np.all(np.isfinite(loss[order[:n_elite]])):
            m = config.cem_momentum
            mean = (m * mean + (1.0 - m) * elites.mean(0)).astype(np.float32)
            std = np.maximum(m * std + (1.0 - m) * elites.std(0), config.cem_min_std).astype(np.float32)
        else:
            skipped += 1
        if progress is not None:
            progress(i, float(loss[0]))
    if best_terms is None:
        raise OptimizationError("every CEM sample had a non-finite loss")
    waypoints = geometry.pose_retract(args[0], jnp.asarray(best_delta))
    poses = interpolate_waypoints(args[1], waypoints, rollout.num_frames)
    forward = config.steps * b
    return OptimResult(
        poses=np.asarray(poses),
        waypoints=np.asarray(waypoints),
        deltas=best_delta,
        best_world=best_world,
        loss_history=np.asarray(history),
        terms=best_terms,
        initial_terms=initial_terms,
        terms_history=terms_history,
        wall_time=time.perf_counter() - t0,
        skipped_steps=skipped,
        rollouts=forward,
        forward_rollouts=forward,
        gradient_rollouts=0,
        substeps=forward * substeps_per_rollout(rollout),
        objective_evaluations=0,
    )


def substeps_per_rollout(rollout: Rollout) -> int:
    """Simulator substeps of one world over the rollout's horizon: scene substeps per frame x frames."""
    scene = getattr(rollout, "scene", None)
    if scene is None:
        raise TypeError(f"{type(rollout).__name__} has no `scene`: a Rollout must carry its SceneSpec")
    return int(scene.substeps) * int(rollout.num_frames)
