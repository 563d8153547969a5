"""Depth cameras on the simulator's device: one Warp ray cast for a batch of worlds.

:class:`WarpDepthCamera` renders the same images as :func:`smdjax.observe.render` (depth, object id,
mesh index, triangle id, barycentric weights, the same validity range and depth noise), but casts
the rays of every camera in every world in one Warp launch against one BVH (``wp.Mesh``) per world,
on the CPU or on the GPU that runs the simulation. Only the ray cast moves: the hits go through
``observe.render(..., hits=...)``, so ids, depth conversion and noise are computed by the same code.

Meshes are kept between calls: when a world's faces are the same as last time (a cloth deforming,
a rigid body moving) its BVH is refitted to the new vertices instead of rebuilt.

Differences to the numpy ray cast: Warp intersects in float32 (depth differs by float32 round-off,
~1e-7 m at 1 m) and a ray through an edge shared by two faces may report either face.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import warp as wp

from .. import observe
from ..kernels import raycast

# Rays longer than this [m] count as misses (far beyond any camera's far plane).
_MAX_RAY_LENGTH = 1.0e3


@dataclasses.dataclass
class _WorldMesh:
    mesh: wp.Mesh
    faces: np.ndarray


class WarpDepthCamera:
    """Renders ``B`` worlds' meshes with a fixed set of cameras on one Warp device.

    Args:
      cameras: the views (e.g. :func:`smdjax.observe.default_cameras`); all images of one camera
        share its size.
      device: Warp device (``"cpu"``, ``"cuda:0"``); ``None``: Warp's default device.
    """

    def __init__(self, cameras: Sequence[observe.Camera], device: str | None = None):
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise ValueError("WarpDepthCamera needs at least one camera")
        wp.init()
        self.device = wp.get_device(device)
        num_pixels = max(c.width * c.height for c in self.cameras)
        directions = np.zeros((len(self.cameras), num_pixels, 3), np.float32)
        for k, cam in enumerate(self.cameras):
            directions[k, : cam.width * cam.height] = cam.ray_directions().reshape(-1, 3)
        self.num_pixels = num_pixels
        self.origins = wp.array(
            np.array([c.position for c in self.cameras], np.float32), dtype=wp.vec3, device=self.device
        )
        self.directions = wp.array(directions, dtype=wp.vec3, device=self.device)
        self._worlds: list[_WorldMesh | None] = []

    def _world_mesh(self, slot: int, meshes: Sequence[observe.SceneMesh]) -> int:
        """The Warp mesh id of one world's concatenated meshes (0: no triangles)."""
        vertices, faces, offset = [], [], 0
        for m in meshes:
            v = np.asarray(m.vertices, np.float32).reshape(-1, 3)
            vertices.append(v)
            faces.append(np.asarray(m.faces, np.int32).reshape(-1, 3) + offset)
            offset += v.shape[0]
        faces = np.concatenate(faces) if faces else np.zeros((0, 3), np.int32)
        if faces.shape[0] == 0:
            self._worlds[slot] = None
            return 0
        points = np.concatenate(vertices)
        cached = self._worlds[slot]
        if cached is not None and cached.faces.shape == faces.shape and np.array_equal(cached.faces, faces):
            if cached.mesh.points.shape[0] == points.shape[0]:
                cached.mesh.points.assign(points)
                cached.mesh.refit()
                return cached.mesh.id
        mesh = wp.Mesh(
            points=wp.array(points, dtype=wp.vec3, device=self.device),
            indices=wp.array(faces.reshape(-1), dtype=wp.int32, device=self.device),
        )
        self._worlds[slot] = _WorldMesh(mesh, faces)
        return mesh.id

    def ray_cast(self, meshes_per_world: Sequence[Sequence[observe.SceneMesh]]) -> list[list[tuple]]:
        """Nearest hits of every camera's rays in every world.

        Args:
          meshes_per_world: ``B`` lists of world-frame :class:`smdjax.observe.SceneMesh`.

        Returns:
          ``hits[b][k]`` for world ``b`` and camera ``k``: ``(t (H*W,) [m] along the unit ray, inf on a
          miss; triangle (H*W,) index into the world's faces in mesh order, -1 on a miss;
          barycentric (H*W, 3))``, the form :func:`smdjax.observe.render` takes as ``hits``.
        """
        num_worlds = len(meshes_per_world)
        if len(self._worlds) < num_worlds:
            self._worlds.extend([None] * (num_worlds - len(self._worlds)))
        with wp.ScopedDevice(self.device):
            ids = np.array([self._world_mesh(b, m) for b, m in enumerate(meshes_per_world)], np.uint64)
            shape = (num_worlds, len(self.cameras), self.num_pixels)
            t, face = wp.empty(shape, dtype=float), wp.empty(shape, dtype=int)
            u, v = wp.zeros(shape, dtype=float), wp.zeros(shape, dtype=float)
            wp.launch(
                raycast.cast_rays,
                dim=shape,
                inputs=[wp.array(ids, dtype=wp.uint64), self.origins, self.directions, _MAX_RAY_LENGTH],
                outputs=[t, face, u, v],
            )
            t, face, u, v = t.numpy(), face.numpy(), u.numpy(), v.numpy()
        hits = []
        for b in range(num_worlds):
            row = []
            for k, cam in enumerate(self.cameras):
                n = cam.width * cam.height
                row.append(_hits_from_warp(t[b, k, :n], face[b, k, :n], u[b, k, :n], v[b, k, :n]))
            hits.append(row)
        return hits

    def render(
        self,
        meshes_per_world: Sequence[Sequence[observe.SceneMesh]],
        rngs: Sequence[np.random.Generator | None] | None = None,
        noise: bool = True,
    ) -> list[list[observe.DepthRender]]:
        """``renders[b][k]``: what :func:`smdjax.observe.render` gives for camera ``k`` and world ``b``.

        ``rngs[b]`` draws world ``b``'s depth noise, camera after camera (as :func:`smdjax.observe.observe`
        does with one generator); required when ``noise`` and a camera has ``depth_noise_std > 0``.
        """
        if rngs is not None and len(rngs) != len(meshes_per_world):
            raise ValueError(f"rngs: expected one generator per world ({len(meshes_per_world)}), got {len(rngs)}")
        hits = self.ray_cast(meshes_per_world)
        return [
            [
                observe.render(cam, meshes, None if rngs is None else rngs[b], noise, hits=hits[b][k])
                for k, cam in enumerate(self.cameras)
            ]
            for b, meshes in enumerate(meshes_per_world)
        ]


def _hits_from_warp(t: np.ndarray, face: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple:
    """Warp's ``(t, face, u, v)`` (u, v weigh the face's first and second vertex) in the numpy ray
    cast's form (weights of the first, second, third vertex, clipped and normalised like it)."""
    hit = face >= 0
    t = np.where(hit, t.astype(np.float64), np.inf)
    w0 = np.clip(u.astype(np.float64), 0.0, 1.0)
    w1 = np.clip(v.astype(np.float64), 0.0, 1.0)
    bary = np.stack([w0, w1, np.clip(1.0 - w0 - w1, 0.0, 1.0)], axis=-1)
    bary /= np.maximum(bary.sum(-1, keepdims=True), 1e-12)
    bary[~hit] = 0.0
    return t, face.astype(np.int64), bary
