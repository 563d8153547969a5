"""The planner's images from what the agent observes: the project's depth cameras, never the
simulator's state.

:func:`observed_frames` renders a few frames of the demonstration with the episode's cameras
(segmented, partial, noisy point clouds: rigid, deformable, loose); :func:`episode_planner_images`
turns the current scene's observed clouds, those demonstration frames and the annotated keypoints
into the planner's images (:func:`smdjax.planning.annotate.planner_images`: the annotated
keypoint image first, then one tiled image of the demonstration). The VLM planner needs them; the
offline planner ignores them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .annotate import DEFAULT_IMAGE_SIZE_PX, DEFAULT_TILE_SIZE_PX, planner_images
from .keypoints import AnnotatedKeypoints

DEFAULT_DEMONSTRATION_FRAMES = 4
"""Demonstration frames shown to the planner (evenly spaced, first and last included)."""


def frame_indices(num_frames: int, count: int = DEFAULT_DEMONSTRATION_FRAMES) -> np.ndarray:
    """``(min(count, num_frames),)`` evenly spaced frame indices of ``[0, num_frames)``, first and last included."""
    if num_frames < 1 or count < 1:
        raise ValueError(f"need num_frames >= 1 and count >= 1, got {num_frames} and {count}")
    return np.unique(np.round(np.linspace(0, num_frames - 1, min(count, num_frames))).astype(np.int64))


def observed_clouds(cameras, scene, particle_q: np.ndarray, rigid_pose: np.ndarray, rng) -> list[np.ndarray]:
    """What the cameras see of one world state: ``[rigid (N_r, 3), deformable (N_d, 3), loose
    (N_l, 3)]`` [m] segmented point clouds (``loose`` is empty without loose particles).

    Args:
      cameras: :class:`smdjax.observe.Camera` views (e.g. ``observe.cameras_from_config(config)``).
      scene: the :class:`smdjax.sim.base.SceneSpec` (object models: meshes and radii).
      particle_q: ``(P, 3)`` [m] particles of the observed world; rigid_pose: ``(7,)``.
      rng: ``numpy.random.Generator`` of the sensor noise.
    """
    from .. import observe

    meshes = observe.scene_meshes(scene, np.asarray(particle_q), np.asarray(rigid_pose, np.float32))
    seen = observe.observe(cameras, meshes, rng=rng)
    ids = (observe.RIGID_ID, observe.DEFORMABLE_ID, observe.LOOSE_ID)
    return [np.asarray(seen.object_cloud(i).points) for i in ids]


def observed_frames(
    cameras,
    scene,
    particle_trajectory: np.ndarray,
    rigid_poses: np.ndarray,
    rng,
    count: int = DEFAULT_DEMONSTRATION_FRAMES,
) -> list[list[np.ndarray]]:
    """:func:`observed_clouds` of ``count`` evenly spaced frames of a demonstration
    (``particle_trajectory (F + 1, P, 3)`` [m], ``rigid_poses (F + 1, 7)``)."""
    trajectory = np.asarray(particle_trajectory)
    poses = np.asarray(rigid_poses)
    if trajectory.shape[0] != poses.shape[0]:
        raise ValueError(f"{trajectory.shape[0]} particle frames but {poses.shape[0]} rigid poses")
    return [observed_clouds(cameras, scene, trajectory[k], poses[k], rng) for k in frame_indices(len(poses), count)]


def episode_planner_images(
    keypoints: AnnotatedKeypoints,
    scene_clouds: Sequence[np.ndarray],
    demonstration_frames: Sequence[Sequence[np.ndarray]],
    image_size_px: tuple[int, int] = DEFAULT_IMAGE_SIZE_PX,
    tile_size_px: tuple[int, int] = DEFAULT_TILE_SIZE_PX,
) -> list[bytes]:
    """PNG images for ``planner.plan(description, keypoints, images)``.

    Args:
      keypoints: the annotated keypoints the planner may name (ids as in the prompt).
      scene_clouds: observed clouds ``(M_i, 3)`` [m] of the scene the keypoints are annotated in,
        drawn in grey under the keypoints (e.g. :func:`observed_clouds` of the current state).
      demonstration_frames: per frame, its observed clouds (e.g. :func:`observed_frames`).

    Returns:
      ``[annotated keypoint image, tiled demonstration frames]`` (the second only with frames).
    """
    clouds = [np.asarray(c, np.float64).reshape(-1, 3) for c in scene_clouds]
    if not any(len(c) for c in clouds) and not len(keypoints.rigid_points) + len(keypoints.deformable_points):
        raise ValueError("nothing to draw: no observed points and no keypoints")
    return planner_images(keypoints, clouds, list(demonstration_frames), image_size_px, tile_size_px)
