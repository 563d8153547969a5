"""Optimisers of end-effector motions: gradient through differentiable rollouts (``gradient``)."""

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

__all__ = [
    "KeypointProblem",
    "OptimConfig",
    "OptimResult",
    "OptimizationError",
    "interpolate_waypoints",
    "make_stage_step",
    "optimize_stage",
    "stage_loss",
    "waypoint_frames",
]
