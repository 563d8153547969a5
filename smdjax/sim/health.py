"""Backend-neutral health check of simulated trajectories (numpy only).

Every backend's trajectories go through :func:`check_health` before they are trusted; it imports
no simulator, so an MJX episode does not load Warp.
"""

from __future__ import annotations

import numpy as np

from .base import BatchLayout, SceneSpec, SimulationError


def check_health(trajectory: np.ndarray, scene: SceneSpec) -> None:
    """Raise :class:`SimulationError` if a trajectory ``(B, F + 1, P, 3)`` blew up.

    Checks: NaN/inf positions, particles beyond ``scene.max_extent`` [m] from the origin, and
    per-frame particle speeds above ``scene.max_speed`` [m/s].
    """
    trajectory = np.asarray(trajectory)
    if not np.all(np.isfinite(trajectory)):
        world, frame = np.argwhere(~np.isfinite(trajectory))[0][:2]
        raise SimulationError(
            f"simulation produced NaN/inf (world {world}, frame {frame}); reduce the time step "
            "(sim.substeps) or the contact stiffness"
        )
    extent = np.abs(trajectory).max()
    if extent > scene.max_extent:
        raise SimulationError(f"particles left the scene ({extent:.2f} m from the origin > {scene.max_extent} m)")
    if trajectory.shape[1] > 1:
        speed = np.linalg.norm(np.diff(trajectory, axis=1), axis=-1).max() / scene.frame_dt
        if speed > scene.max_speed:
            raise SimulationError(
                f"runaway particle velocity {speed:.1f} m/s > {scene.max_speed} m/s: the simulation is "
                "unstable (increase sim.substeps, lower contact stiffness, or raise particle mass)"
            )


def check_batched_health(trajectory: np.ndarray, layout: BatchLayout) -> None:
    """:func:`check_health` of every world of a padded trajectory ``(B, F + 1, P, 3)`` against its own
    scene's limits, on its real particles only; the error names the world."""
    trajectory = np.asarray(trajectory)
    for b, scene in enumerate(layout.scenes):
        try:
            check_health(layout.unpad_particles(trajectory, b)[None], scene)
        except SimulationError as err:
            raise SimulationError(f"world {b}: {err}") from None
