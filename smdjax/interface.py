"""What crosses the world/agent boundary: percepts, commands and the demonstration record.

These are plain records of arrays (copies, never views of the world's state). The world
(:mod:`smdjax.world`) produces :class:`Percept` and :class:`DemoRecord` and consumes
:class:`Command`; the agent (:mod:`smdjax.agent`) the reverse. :func:`pinch` is the rule by which
a closing finger takes hold of cloth: the world applies it to the true cloth, the agent to its model.
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: A closing finger pinches a cloth particle within this horizontal distance [m] of it (see :func:`pinch`).
PINCH_RADIUS = 0.03


@dataclasses.dataclass(frozen=True, eq=False)
class Percept:
    """What the agent perceives at one frame.

    Attributes:
      frame: frame index since the start of the episode.
      clouds: ``{"deformable": (N, 3), "rigid": (M, 3), "loose": (L, 3)}`` [m] segmented partial
        noisy points in the world frame.
      cameras: the depth cameras (:class:`smdjax.observe.Camera`: intrinsics and poses).
      tool_pose: ``(7,)`` robot B's end-effector pose (the tool's pose in the agent's frame).
      tool_in_hand: whether robot B holds the tool.
      grasp_points: ``(G, 3)`` [m] robot A's finger points (commanded).
      grasp_closed: ``(G,)`` bool, which fingers are closed.
    """

    frame: int
    clouds: dict
    cameras: tuple
    tool_pose: np.ndarray
    tool_in_hand: bool
    grasp_points: np.ndarray
    grasp_closed: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class Command:
    """What the agent commands for ``F`` frames.

    Attributes:
      tool_poses: ``(F + 1, 7)`` robot B's end-effector poses at frame boundaries (row 0 = now).
      grasp_points: ``(F + 1, G, 3)`` [m] robot A's finger points.
      grasp_closed: ``(F + 1, G)`` closure in ``[0, 1]`` (1 = holding).
    """

    tool_poses: np.ndarray
    grasp_points: np.ndarray
    grasp_closed: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(np.asarray(self.tool_poses).shape[0]) - 1

    @classmethod
    def hold(cls, tool_poses: np.ndarray, grasp_points: np.ndarray, grasp_closed: np.ndarray) -> Command:
        """Robot A keeps ``grasp_points (G, 3)`` / ``grasp_closed (G,)`` while robot B follows ``tool_poses``."""
        f = np.asarray(tool_poses).shape[0]
        points = np.broadcast_to(np.asarray(grasp_points, np.float32), (f,) + np.shape(grasp_points))
        closed = np.broadcast_to(np.asarray(grasp_closed, np.float32), (f,) + np.shape(grasp_closed))
        return cls(np.asarray(tool_poses, np.float32), points.copy(), closed.copy())


@dataclasses.dataclass(frozen=True, eq=False)
class DemoRecord:
    """The demonstration as the agent has it: what was seen and what the robots did.

    Attributes:
      percepts: :class:`Percept` at the recorded frames (the first is frame 0, the last the final frame).
      tool_poses: ``(F + 1, 7)`` robot B's end-effector poses.
      grasp_points: ``(F + 1, G, 3)`` [m], grasp_closed: ``(F + 1, G)`` robot A's fingers.
    """

    percepts: tuple
    tool_poses: np.ndarray
    grasp_points: np.ndarray
    grasp_closed: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.tool_poses.shape[0]) - 1


def pinch(cloth_q: np.ndarray, faces: np.ndarray, points: np.ndarray, radius: float = PINCH_RADIUS) -> np.ndarray:
    """Cloth particles ``(G,)`` pinched by fingers closing from above at ``points (G, 3)`` [m], ``-1``
    where there is none within ``radius`` [m] horizontally.

    A gripper coming from above closes on the cloth surface that faces it: among the particles in
    reach, those of the upper side (vertex normal of the outward-oriented ``faces (F, 3)`` pointing up;
    every family's upper layer does) come first, then the one nearest to the finger. Two layers that
    lie flat coincide in the simulator (no self-collision), so height alone cannot tell them apart."""
    q = np.asarray(cloth_q, np.float64)
    up = vertex_normals(q, faces)[:, 2] > 0.3
    out = np.full(len(points), -1, np.int64)
    for g, p in enumerate(np.asarray(points, np.float64)):
        near = np.flatnonzero(np.linalg.norm(q[:, :2] - p[:2], axis=1) <= radius)
        if near.size:
            pool = near[up[near]] if up[near].any() else near
            out[g] = pool[np.argmin(np.linalg.norm(q[pool] - p, axis=1))]
    return out


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(V, 3)`` unit area-weighted vertex normals of a triangle mesh (zero for unused vertices)."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], n)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def driving_fingers(finger_particles: np.ndarray) -> np.ndarray:
    """Indices of the fingers that drive a particle: holding one (id >= 0), and the first finger on
    it (two fingers that pinched the same particle pull it once)."""
    seen: set = set()
    drive = []
    for g, i in enumerate(np.asarray(finger_particles).tolist()):
        if i >= 0 and i not in seen:
            drive.append(g)
            seen.add(i)
    return np.asarray(drive, np.int64)
