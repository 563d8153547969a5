"""Optimisers of end-effector motions for one interaction stage, selected by ``OptimConfig.method``.

* ``"gradient"``: optax through the differentiable rollout (:mod:`smdjax.optim.gradient`, the paper's method);
* ``"cem"``: the cross-entropy method over the same waypoint offsets, one batched forward rollout
  per iteration (:mod:`smdjax.optim.sampling`);
* ``"rekep"``: ReKep's subgoal solver (dual annealing + SLSQP) on the same keypoint constraints,
  without physics (:mod:`smdjax.optim.rekep`).

All three share the signature and result of :func:`optimize_stage` and fill the result's work
counters (``rollouts``, ``forward_rollouts``, ``gradient_rollouts``, ``substeps``,
``objective_evaluations``)::

    optimizer = get_optimizer(config.method)
    result = optimizer(rollout, state, start_pose, reference, targets, problem, config,
                       step_fn=optimizer.make_step(rollout, config))
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable

from .gradient import (
    KeypointProblem,
    OptimConfig,
    OptimizationError,
    OptimResult,
    interpolate_waypoints,
    make_stage_step,
    optimize_stage,
    stage_loss,
    waypoint_frames,
)
from .rekep import make_rekep_step, optimize_stage_rekep
from .sampling import make_cem_step, optimize_stage_cem, substeps_per_rollout


def optimize_stage_gradient(rollout, state, start_pose, reference, grasp_targets, problem, config, **kwargs):
    """:func:`optimize_stage` with its work counted: each of the ``steps`` updates differentiates one
    rollout call of ``B`` worlds (forward and backward: ``B`` gradient rollouts)."""
    result = optimize_stage(rollout, state, start_pose, reference, grasp_targets, problem, config, **kwargs)
    return gradient_work(result, config, rollout.num_worlds, substeps_per_rollout(rollout))


def gradient_work(result: OptimResult, config, num_worlds: int, substeps_per_world: int) -> OptimResult:
    """``result`` with the gradient optimiser's work counted: ``steps`` updates, each differentiating
    ``num_worlds`` world-rollouts of ``substeps_per_world`` substeps (forward and backward)."""
    world_rollouts = int(config.steps) * int(num_worlds)
    return dataclasses.replace(
        result,
        rollouts=world_rollouts,
        forward_rollouts=0,
        gradient_rollouts=world_rollouts,
        substeps=world_rollouts * int(substeps_per_world),
        objective_evaluations=0,
    )


@dataclasses.dataclass(frozen=True)
class Optimizer:
    """A registered optimiser: ``optimize`` has :func:`optimize_stage`'s signature and result;
    ``make_step(rollout, config)`` builds its compiled step once (pass it as ``step_fn``)."""

    name: str
    optimize: Callable[..., OptimResult]
    make_step: Callable

    def __call__(self, *args, **kwargs) -> OptimResult:
        return self.optimize(*args, **kwargs)


OPTIMIZERS = {
    "gradient": Optimizer("gradient", optimize_stage_gradient, make_stage_step),
    "cem": Optimizer("cem", optimize_stage_cem, make_cem_step),
    "rekep": Optimizer("rekep", optimize_stage_rekep, make_rekep_step),
}


#: OptimResult work counters, summed per episode by :func:`work_summary`.
WORK_COUNTERS = ("rollouts", "forward_rollouts", "gradient_rollouts", "substeps", "objective_evaluations")


def work_summary(results: Iterable[OptimResult]) -> dict:
    """``{"optimizer_<counter>": sum over results}`` of an episode's stage optimisations (the keys
    the evaluation reads); a counter any result did not fill (``None``) is ``None``."""
    results = list(results)
    out = {}
    for name in WORK_COUNTERS:
        values = [getattr(r, name) for r in results]
        out[f"optimizer_{name}"] = None if any(v is None for v in values) else int(sum(values))
    return out


def get_optimizer(name: str) -> Optimizer:
    """The optimiser registered as ``name`` (``optim.method``); a clear error for an unknown name."""
    if name not in OPTIMIZERS:
        raise ValueError(f"optim.method must be one of {sorted(OPTIMIZERS)}, got {name!r}")
    return OPTIMIZERS[name]


__all__ = [
    "OPTIMIZERS",
    "WORK_COUNTERS",
    "KeypointProblem",
    "OptimConfig",
    "OptimResult",
    "OptimizationError",
    "Optimizer",
    "get_optimizer",
    "gradient_work",
    "interpolate_waypoints",
    "make_cem_step",
    "make_rekep_step",
    "make_stage_step",
    "optimize_stage",
    "optimize_stage_cem",
    "optimize_stage_gradient",
    "optimize_stage_rekep",
    "stage_loss",
    "substeps_per_rollout",
    "waypoint_frames",
    "work_summary",
]
