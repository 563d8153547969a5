"""Random initial deformations: the deformable does not start at its rest shape.

A task instance is drawn by ``task.build`` at the cloth's rest shape. :func:`apply_initial_deformation`
then simulates one of these seeded perturbations with the episode's backend and stores the settled
particles as ``scene.initial_particle_q`` (the world starts there; the closed loop does not know
it and must estimate it from the first observation):

* ``drop``: the cloth is lifted by a random height, tilted by a random small angle about a random
  horizontal axis through its centre, released and left to settle on the table (wrinkles, shifts);
* ``pinch_drag``: a random cloth particle is pinched, lifted, dragged horizontally in a random
  direction, put down and released, then the cloth settles;
* ``none``: the rest shape.

Options (``task_config.initial_deformation``; ranges ``[low, high]`` are sampled uniformly):
see :data:`DEFAULT_DEFORMATION`. The draw is seeded by the instance's seed, so the demonstration
instance and the execution instance of one seed see the same deformation.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ..boundary import world_only
from ..sim.base import SimState
from .common import merge_config

DEFAULT_DEFORMATION: dict = {
    # pinch_drag by default: a drop from a few cm settles back to within ~1 mm of the rest shape
    # on the racket bag (measured), a pinch-and-drag moves particles by 2.5-4.5 cm on average
    "kind": "pinch_drag",  # pinch_drag | drop | none
    "drop_height": [0.01, 0.04],  # [m]
    "tilt_deg": [0.0, 4.0],
    "pinch_lift": [0.02, 0.05],  # [m]
    "pinch_drag": [0.02, 0.05],  # [m]
    "move_frames": 15,
    "settle_frames": 30,
}
KINDS = ("drop", "pinch_drag", "none")
# salt mixed into the instance seed so this draw is independent of the shape draw
_SEED_SALT = 7919


def deformation_options(task_config: dict | None) -> dict:
    """The initial-deformation options of a task config (defaults filled in, kind validated)."""
    opts = merge_config(DEFAULT_DEFORMATION, (task_config or {}).get("initial_deformation"))
    if opts["kind"] not in KINDS:
        raise ValueError(f"initial_deformation.kind must be one of {KINDS}, got {opts['kind']!r}")
    return opts


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@world_only
def apply_initial_deformation(instance, backend, task_config: dict | None = None):
    """Return ``instance`` with a settled random deformation as its scene's initial state.

    Args:
      instance: a :class:`smdjax.tasks.base.TaskInstance` at rest.
      backend: the simulator backend that settles the cloth (the episode's backend).
      task_config: the task config; its ``initial_deformation`` entry selects and shapes the draw.

    Returns:
      A new instance (the input is unchanged); ``instance.extras["initial_deformation"]`` records
      what was drawn. Raises :class:`smdjax.sim.base.SimulationError` if the settle blows up.
    """
    from ..sim.health import check_health

    opts = deformation_options(task_config)
    if opts["kind"] == "none":
        return instance
    rng = np.random.default_rng([int(instance.seed), _SEED_SALT])
    scene = instance.scene
    n_cloth = scene.cloth.num_particles
    q0 = scene.initial_positions().astype(np.float64)
    pose = np.asarray(instance.rigid_initial_pose, np.float32)
    record: dict = {"kind": opts["kind"]}
    if opts["kind"] == "drop":
        height = float(rng.uniform(*opts["drop_height"]))
        tilt = np.deg2rad(float(rng.uniform(*opts["tilt_deg"])))
        phi = rng.uniform(0, 2 * np.pi)
        cloth = q0[:n_cloth]
        centre = cloth.mean(0)
        rot = _rotation(np.array([np.cos(phi), np.sin(phi), 0.0]), tilt)
        moved = (cloth - centre) @ rot.T + centre
        # lift so the lowest particle is `height` above where the lowest one was
        moved[:, 2] += height + (cloth[:, 2].min() - moved[:, 2].min())
        q_start = q0.copy()
        q_start[:n_cloth] = moved
        frames = int(opts["settle_frames"])
        settle_scene = scene
        targets = np.zeros((1, frames + 1, scene.grasp_indices.shape[0], 4), np.float32)
        record.update(height_m=height, tilt_deg=float(np.rad2deg(tilt)))
    else:
        particle = int(rng.integers(n_cloth))
        lift = float(rng.uniform(*opts["pinch_lift"]))
        drag = float(rng.uniform(*opts["pinch_drag"]))
        phi = rng.uniform(0, 2 * np.pi)
        direction = np.array([np.cos(phi), np.sin(phi), 0.0])
        m, s = int(opts["move_frames"]), int(opts["settle_frames"])
        start = q0[particle]
        path = [start + np.array([0, 0, lift]) * t for t in np.linspace(0, 1, m + 1)]
        path += [start + np.array([0, 0, lift]) + direction * drag * t for t in np.linspace(0, 1, m + 1)[1:]]
        path += [start + direction * drag + np.array([0, 0, lift]) * (1 - t) for t in np.linspace(0, 1, m + 1)[1:]]
        hold = np.ones(len(path))
        path += [path[-1]] * s
        hold = np.concatenate([hold, np.zeros(s)])
        frames = len(path) - 1
        targets = np.concatenate([np.asarray(path), hold[:, None]], axis=1)[None, :, None, :].astype(np.float32)
        settle_scene = dataclasses.replace(scene, grasp_indices=np.array([particle], np.int32))
        q_start = q0
        record.update(particle=particle, lift_m=lift, drag_m=drag, direction_deg=float(np.rad2deg(phi)))
    rollout = backend.make_rollout(settle_scene, 1, frames)
    q = jnp.asarray(q_start, jnp.float32)[None]
    poses = np.broadcast_to(pose, (1, frames + 1, 7))
    _, traj = rollout(SimState(q, jnp.zeros_like(q)), jnp.asarray(poses), jnp.asarray(targets))
    traj = np.asarray(traj)
    check_health(traj, settle_scene)
    final = traj[0, -1]
    record["mean_displacement_m"] = float(np.linalg.norm(final[:n_cloth] - q0[:n_cloth], axis=1).mean())
    new_scene = dataclasses.replace(scene, initial_particle_q=final.astype(np.float32))
    extras = {**instance.extras, "initial_deformation": record}
    return dataclasses.replace(instance, scene=new_scene, extras=extras)
