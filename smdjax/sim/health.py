"""Backend-neutral health checks (numpy only): of simulated trajectories, and of a scene's
integration parameters before anything is simulated.

Every backend's trajectories go through :func:`check_health` before they are trusted; it imports
no simulator, so an MJX episode does not load Warp.

:func:`check_integration_stability` guards the Newton backend's explicit spring-dampers. Its
integrator (semi-implicit Euler, substep ``h``) advances a particle of mass ``m`` under a spring
``k`` and a damper ``c`` as ``v' = v - h (k x + c v) / m``, ``x' = x + h v'``; with ``a = k h^2 / m``
and ``b = c h / m`` one step multiplies ``(x, h v)`` by ``[[1 - a, 1 - b], [-a, 1 - b]]``, which is
stable only for ``b < 2`` and ``a < 4 - 2 b``. Forces along one direction add, so a grasped
particle pressed by the rigid body feels ``a = a_contact + a_grasp``, ``b = b_contact + b_grasp``:
outside the region it oscillates with growing amplitude every substep until the rollout explodes
(and its gradient overflows to NaN) while each spring-damper alone is stable.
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


def spring_damper_growth(stiffness: float, damping: float, mass: float, dt: float) -> float:
    """Amplitude growth per step (spectral radius) of semi-implicit Euler on ``m x'' = -k x - c x'``.

    Args: stiffness ``k`` [N/m], damping ``c`` [N s/m], mass ``m`` [kg], step ``dt`` [s]. Above 1 the
    integration is unstable (module docstring).
    """
    a = stiffness * dt * dt / mass
    b = damping * dt / mass
    return float(np.max(np.abs(np.linalg.eigvals(np.array([[1.0 - a, 1.0 - b], [-a, 1.0 - b]])))))


def check_integration_stability(scene: SceneSpec, grasp_damping_ratio: float) -> None:
    """Raise ``ValueError`` if a particle of ``scene`` in one penalty contact (cloth or loose
    particle), or a grasped particle in one contact along its grasp spring, is integrated unstably.

    Args:
      scene: the scene (its ``substeps``, ``contact_*``, ``grasp_stiffness`` and particle masses).
      grasp_damping_ratio: the backend's grasp damping as a fraction of critical damping.
    """
    dt = scene.substep_dt
    mass = scene.cloth.particle_mass
    grasp_damping = grasp_damping_ratio * 2.0 * np.sqrt(scene.grasp_stiffness * mass)
    cases = [("a cloth particle in contact", scene.contact_stiffness, scene.contact_damping, mass)]
    if scene.loose_particles.shape[0]:
        cases.append(("a loose particle in contact", scene.contact_stiffness, scene.contact_damping, scene.loose_mass))
    if np.asarray(scene.grasp_indices).size:
        cases.append(
            (
                "a grasped particle in contact",
                scene.contact_stiffness + scene.grasp_stiffness,
                scene.contact_damping + grasp_damping,
                mass,
            )
        )
    for what, k, c, m in cases:
        growth = spring_damper_growth(k, c, m, dt)
        if growth > 1.0:
            raise ValueError(
                f"unstable integration: {what} grows by x{growth:.3f} per substep (stiffness {k:g} N/m, "
                f"damping {c:.4g} N s/m, mass {m:g} kg, substep {dt:.4g} s = frame_dt / substeps); raise "
                "sim.substeps, or lower contact_damping / contact_stiffness / grasp_stiffness, or raise the "
                "particle mass"
            )
