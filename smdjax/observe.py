"""Simulated depth cameras: partial, noisy, segmented point clouds of a scene.

The closed loop sees the world only through this module (and the robot's own end-effector
poses). A :class:`Camera` is a pinhole depth camera; :func:`render` ray-casts it against triangle
meshes and returns per-pixel depth, segmentation id, triangle id and barycentric coordinates;
:func:`observe` fuses several cameras into world-frame point clouds per object.

Conventions
-----------
* World frame: z up, table plane at z = 0, metres.
* Camera frame (OpenCV): x right, y down, z forward (optical axis). Pixel ``(row i, col j)`` has
  its centre at image coordinates ``(u, v) = (j, i)``; its ray is ``((u - cx)/fx, (v - cy)/fy, 1)``.
* ``depth`` is the z-depth along the optical axis [m] (what a depth sensor reports), 0 where no
  object was hit or the hit lies outside ``[near, far]``.
* Segmentation ids: :data:`BACKGROUND_ID` 0, :data:`RIGID_ID` 1, :data:`DEFORMABLE_ID` 2,
  :data:`LOOSE_ID` 3 (loose particles such as peanuts); further ids are free for callers.

Stable API for ground truth (used by the dense-model data pipeline): every observed point carries
``mesh_index`` (index into the ``meshes`` list passed in), ``object_id``, ``triangle_id`` (row of
that mesh's ``faces``) and ``barycentric`` ``(3,)`` weights of the triangle's three vertices, so
``sum_k barycentric[k] * attribute[faces[triangle_id, k]]`` interpolates any per-vertex attribute
(noise-free position, template coordinates, particle index weights) at the point; see
:func:`interpolate_vertex_attribute` and :meth:`Observation.true_points`.

Ray casting is numpy and vectorised: all rays of a pinhole camera share one origin, so the
Moller-Trumbore determinants and numerators are dot products of the ray directions with
per-triangle vectors, i.e. three ``(rays, 3) @ (3, triangles)`` matrix products per chunk.
A 96x72 image of ~2000 triangles takes a few tens of milliseconds on one CPU core.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from . import geometry_np

BACKGROUND_ID = 0
RIGID_ID = 1
DEFORMABLE_ID = 2
LOOSE_ID = 3

# A ray parallel to a triangle (|det| below this, relative to unit ray and edge lengths) misses it.
_PARALLEL_EPS = 1e-12
# Barycentric slack so rays through shared edges do not fall into cracks.
_BARY_EPS = 1e-9
# Upper bound on (ray, triangle) candidate pairs evaluated at once (memory of the ray cast).
_CHUNK_PAIRS = 1_000_000
# Triangles with a vertex closer than this to the camera plane [m] are tested against every pixel.
_PROJECT_MIN_Z = 1e-6
# Slack [pixels] of a projected triangle's bounding box (rounding at pixel centres).
_BBOX_SLACK = 1e-6

# Default views of a table scene (z up, table at z = 0, workspace roughly |x|, |y| < 0.5 m).
DEFAULT_CAMERA_CONFIG: dict = {
    "width": 96,
    "height": 72,
    "horizontal_fov_deg": 60.0,
    "near": 0.05,
    "far": 4.0,
    "depth_noise_std": 0.002,
    "views": {
        "front": {"position": [0.0, -0.95, 0.75], "target": [0.0, 0.0, 0.05]},
        "side": {"position": [0.95, 0.0, 0.75], "target": [0.0, 0.0, 0.05]},
    },
}


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole depth camera.

    Attributes:
      name: view name (``"front"``, ``"side"``).
      position: ``(3,)`` optical centre [m], world frame.
      target: ``(3,)`` look-at point [m]; the optical axis points from ``position`` to it.
      up: ``(3,)`` world direction that appears as "up" in the image (must not be parallel to the
        optical axis).
      width, height: image size [pixels].
      fx, fy: focal lengths [pixels]; cx, cy: principal point [pixels].
      near, far: valid depth range [m]; hits outside are dropped.
      depth_noise_std: standard deviation of additive Gaussian depth noise [m].
    """

    name: str
    position: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    width: int = 96
    height: int = 72
    fx: float = 83.1
    fy: float = 83.1
    cx: float = 47.5
    cy: float = 35.5
    near: float = 0.05
    far: float = 4.0
    depth_noise_std: float = 0.0

    def __post_init__(self):
        name = self.name
        if self.width < 1 or self.height < 1:
            raise ValueError(f"camera {name!r}: image size must be positive, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"camera {name!r}: focal lengths must be positive, got {self.fx}, {self.fy}")
        if not 0 < self.near < self.far:
            raise ValueError(f"camera {name!r}: need 0 < near < far, got {self.near}, {self.far}")
        if self.depth_noise_std < 0:
            raise ValueError(f"camera {name!r}: depth_noise_std must be >= 0, got {self.depth_noise_std}")
        forward = np.subtract(self.target, self.position)
        if np.linalg.norm(forward) < 1e-9:
            raise ValueError(f"camera {name!r}: position and target coincide")
        if np.linalg.norm(np.cross(forward, self.up)) < 1e-9 * np.linalg.norm(forward):
            raise ValueError(f"camera {name!r}: up vector is parallel to the optical axis")

    @classmethod
    def from_fov(
        cls,
        name: str,
        position: Sequence[float],
        target: Sequence[float],
        width: int = 96,
        height: int = 72,
        horizontal_fov_deg: float = 60.0,
        **kwargs,
    ) -> Camera:
        """A camera with square pixels and a centred principal point from a horizontal FOV [deg]."""
        fx = 0.5 * width / np.tan(0.5 * np.deg2rad(horizontal_fov_deg))
        return cls(
            name=name,
            position=tuple(float(x) for x in position),
            target=tuple(float(x) for x in target),
            width=int(width),
            height=int(height),
            fx=float(fx),
            fy=float(fx),
            cx=0.5 * (width - 1),
            cy=0.5 * (height - 1),
            **kwargs,
        )

    @property
    def rotation(self) -> np.ndarray:
        """``(3, 3)`` world-from-camera rotation; columns are the camera x (right), y (down), z (forward)."""
        forward = np.subtract(self.target, self.position).astype(np.float64)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, np.asarray(self.up, np.float64))
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return np.stack([right, down, forward], axis=1)

    def ray_directions(self) -> np.ndarray:
        """``(H, W, 3)`` unit ray directions in the world frame."""
        v, u = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        d_cam = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u, dtype=np.float64)], axis=-1)
        d_world = d_cam @ self.rotation.T
        return d_world / np.linalg.norm(d_world, axis=-1, keepdims=True)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world ``points (N, 3)`` [m]: returns ``(uv (N, 2) [pixels], depth (N,) [m])``."""
        p_cam = (np.asarray(points, np.float64) - np.asarray(self.position)) @ self.rotation
        z = p_cam[:, 2]
        safe = np.where(np.abs(z) < 1e-12, 1e-12, z)
        uv = np.stack([self.fx * p_cam[:, 0] / safe + self.cx, self.fy * p_cam[:, 1] / safe + self.cy], axis=-1)
        return uv, z


def cameras_from_config(config: Mapping | None = None) -> tuple[Camera, ...]:
    """Cameras from a config like :data:`DEFAULT_CAMERA_CONFIG` (missing keys take its defaults).

    Top-level keys (``width``, ``height``, ``horizontal_fov_deg`` or ``fx``/``fy``/``cx``/``cy``,
    ``near``, ``far``, ``depth_noise_std``) apply to every view; a view may override any of them.
    ``views`` maps a name to ``{"position": [x, y, z], "target": [x, y, z], ...}``.
    """
    config = dict(config or {})
    views = config.pop("views", DEFAULT_CAMERA_CONFIG["views"])
    shared = {k: v for k, v in DEFAULT_CAMERA_CONFIG.items() if k != "views"}
    shared.update(config)
    cameras = []
    for name, view in views.items():
        opts = dict(shared)
        opts.update(view)
        position, target = opts.pop("position"), opts.pop("target")
        width, height = int(opts.pop("width")), int(opts.pop("height"))
        fov = opts.pop("horizontal_fov_deg")
        intrinsics = {k: float(opts.pop(k)) for k in ("fx", "fy", "cx", "cy") if k in opts}
        up = tuple(float(x) for x in opts.pop("up", (0.0, 0.0, 1.0)))
        cam = Camera.from_fov(name, position, target, width, height, fov, up=up, **opts)
        if intrinsics:
            cam = dataclasses.replace(cam, **intrinsics)
        cameras.append(cam)
    return tuple(cameras)


def default_cameras() -> tuple[Camera, ...]:
    """The ``front`` and ``side`` views of :data:`DEFAULT_CAMERA_CONFIG`."""
    return cameras_from_config(None)


@dataclasses.dataclass(frozen=True, eq=False)
class SceneMesh:
    """One triangle mesh seen by the cameras.

    Attributes:
      vertices: ``(V, 3)`` [m], world frame. faces: ``(F, 3)`` int vertex indices.
      object_id: segmentation id (see module doc). name: free label.
    """

    vertices: np.ndarray
    faces: np.ndarray
    object_id: int
    name: str = ""


@dataclasses.dataclass(frozen=True, eq=False)
class DepthRender:
    """The ray-cast image of one camera (``H x W`` pixels).

    Attributes:
      depth: ``(H, W)`` z-depth [m] (noise applied if configured), 0 where invalid.
      object_id: ``(H, W)`` int32 segmentation, :data:`BACKGROUND_ID` where nothing was hit.
      mesh_index: ``(H, W)`` int32 index into the mesh list, -1 where nothing was hit.
      triangle_id: ``(H, W)`` int32 row of that mesh's faces, -1 where nothing was hit.
      barycentric: ``(H, W, 3)`` weights of the hit triangle's vertices (0 where nothing was hit).
    """

    camera: Camera
    depth: np.ndarray
    object_id: np.ndarray
    mesh_index: np.ndarray
    triangle_id: np.ndarray
    barycentric: np.ndarray


def _ray_cast(camera: Camera, triangles: np.ndarray):
    """Nearest hits of the camera's pixel rays on ``triangles (T, 3, 3)`` [m] (both sides count).

    Triangles in front of the camera are projected to the image and tested only against the pixels
    of their bounding box (a rasteriser's candidate set); triangles crossing the camera plane are
    tested against every pixel. Returns flat per-pixel ``(t (H*W,) [m] ray parameter, inf on a
    miss; tri (H*W,) int, -1 on a miss; bary (H*W, 3))``.
    """
    h, w = camera.height, camera.width
    n = h * w
    dirs = camera.ray_directions().reshape(-1, 3)
    t_best = np.full(n, np.inf)
    tri_best = np.full(n, -1, np.int64)
    bary = np.zeros((n, 3))
    num_tri = triangles.shape[0]
    if num_tri == 0:
        return t_best, tri_best, bary
    origin = np.asarray(camera.position, np.float64)
    uv, z = camera.project(triangles.reshape(-1, 3))
    uv, z = uv.reshape(num_tri, 3, 2), z.reshape(num_tri, 3)
    in_front = np.all(z > _PROJECT_MIN_Z, axis=1)
    lo = np.where(in_front[:, None], np.ceil(uv.min(axis=1) - _BBOX_SLACK), 0)
    hi = np.where(in_front[:, None], np.floor(uv.max(axis=1) + _BBOX_SLACK), [w - 1, h - 1])
    lo = np.maximum(lo, 0).astype(np.int64)
    hi = np.minimum(hi, [w - 1, h - 1]).astype(np.int64)
    nu = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    nv = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    counts = nu * nv
    keep = counts > 0
    tri_ids = np.flatnonzero(keep)
    if tri_ids.size == 0:
        return t_best, tri_best, bary
    v0, v1, v2 = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1, e2 = v1 - v0, v2 - v0
    s = origin[None, :] - v0
    q = np.cross(s, e1)
    # Moller-Trumbore with p = d x e2: det = e1 . p = d . (e2 x e1), u = s . p / det =
    # d . (e2 x s) / det, v = d . q / det, t = e2 . q / det; only d varies over a triangle's rays.
    w_det = np.cross(e2, e1)
    w_u = np.cross(e2, s)
    t_num = np.sum(e2 * q, axis=1)
    scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    # Candidate (triangle, pixel) pairs, processed in chunks of whole triangles.
    csum = np.cumsum(counts[tri_ids])
    bounds = np.searchsorted(csum, np.arange(_CHUNK_PAIRS, csum[-1] + _CHUNK_PAIRS, _CHUNK_PAIRS), side="right")
    starts = np.concatenate([[0], bounds[:-1]])
    cand_t, cand_pix, cand_tri, cand_u, cand_v = [], [], [], [], []
    for a, b in zip(starts, bounds):
        if a >= b:
            continue
        tr = tri_ids[a:b]
        c = counts[tr]
        pair_tri = np.repeat(tr, c)
        offset = np.arange(pair_tri.size) - np.repeat(np.cumsum(c) - c, c)
        pu = lo[pair_tri, 0] + offset % nu[pair_tri]
        pv = lo[pair_tri, 1] + offset // nu[pair_tri]
        pix = pv * w + pu
        d = dirs[pix]
        det = np.einsum("ij,ij->i", d, w_det[pair_tri])
        ok = np.abs(det) > _PARALLEL_EPS * scale[pair_tri]
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        u = np.einsum("ij,ij->i", d, w_u[pair_tri]) * inv
        v = np.einsum("ij,ij->i", d, q[pair_tri]) * inv
        t = t_num[pair_tri] * inv
        hit = ok & (u >= -_BARY_EPS) & (v >= -_BARY_EPS) & (u + v <= 1.0 + _BARY_EPS) & (t > 0.0)
        cand_t.append(t[hit])
        cand_pix.append(pix[hit])
        cand_tri.append(pair_tri[hit])
        cand_u.append(u[hit])
        cand_v.append(v[hit])
    t = np.concatenate(cand_t)
    if t.size == 0:
        return t_best, tri_best, bary
    pix, tri = np.concatenate(cand_pix), np.concatenate(cand_tri)
    u, v = np.concatenate(cand_u), np.concatenate(cand_v)
    order = np.lexsort((tri, t, pix))  # nearest first per pixel; ties to the lowest triangle id
    first = order[np.unique(pix[order], return_index=True)[1]]
    p = pix[first]
    t_best[p] = t[first]
    tri_best[p] = tri[first]
    ub = np.clip(u[first], 0.0, 1.0)
    vb = np.clip(v[first], 0.0, 1.0)
    b3 = np.stack([np.clip(1.0 - ub - vb, 0.0, 1.0), ub, vb], axis=-1)
    bary[p] = b3 / np.maximum(b3.sum(-1, keepdims=True), 1e-12)
    return t_best, tri_best, bary


def _validate_meshes(meshes: Sequence[SceneMesh]):
    for k, m in enumerate(meshes):
        v, f = np.asarray(m.vertices), np.asarray(m.faces)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"mesh {k} ({m.name!r}): need vertices (V, 3) and faces (F, 3), got {v.shape}, {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
            raise ValueError(f"mesh {k} ({m.name!r}): face index out of range [0, {v.shape[0]})")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"mesh {k} ({m.name!r}): non-finite vertices")
        if m.object_id == BACKGROUND_ID:
            raise ValueError(f"mesh {k} ({m.name!r}): object id {BACKGROUND_ID} is reserved for background")


def render(
    camera: Camera,
    meshes: Sequence[SceneMesh],
    rng: np.random.Generator | None = None,
    noise: bool = True,
    hits: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> DepthRender:
    """Ray-cast ``camera`` against ``meshes``.

    Args:
      camera: the view.
      meshes: meshes in the world frame; later ones are not favoured (nearest hit wins).
      rng: random generator for depth noise (required when ``noise`` and the camera's
        ``depth_noise_std > 0``).
      noise: apply the camera's Gaussian depth noise.
      hits: the ray cast already done elsewhere (e.g. on the simulator's device,
        :mod:`smdjax.sim.newton_camera`), in the form of ``_ray_cast`` over the meshes' faces in
        order: ``(t (H*W,) [m], inf on a miss; triangle (H*W,), -1 on a miss; barycentric (H*W, 3))``.

    Returns:
      A :class:`DepthRender`.
    """
    _validate_meshes(meshes)
    h, w = camera.height, camera.width
    dirs = camera.ray_directions().reshape(-1, 3)
    tris, mesh_of, local = [], [], []
    for k, m in enumerate(meshes):
        v = np.asarray(m.vertices, np.float64)
        f = np.asarray(m.faces, np.int64)
        tris.append(v[f])
        mesh_of.append(np.full(f.shape[0], k, np.int64))
        local.append(np.arange(f.shape[0], dtype=np.int64))
    if tris:
        triangles = np.concatenate(tris)
        mesh_of = np.concatenate(mesh_of)
        local = np.concatenate(local)
    else:
        triangles = np.zeros((0, 3, 3))
        mesh_of = local = np.zeros(0, np.int64)
    t, tri, bary = _ray_cast(camera, triangles) if hits is None else hits
    forward = camera.rotation[:, 2]
    depth = t * (dirs @ forward)
    valid = (tri >= 0) & (depth >= camera.near) & (depth <= camera.far)
    if noise and camera.depth_noise_std > 0:
        if rng is None:
            raise ValueError("render: depth noise is configured, pass an rng (np.random.default_rng(seed))")
        depth = depth + rng.normal(0.0, camera.depth_noise_std, depth.shape)
        valid &= depth > 0
    ids = np.array([m.object_id for m in meshes], np.int32)
    safe_tri = np.where(valid, tri, 0)
    mesh_index = np.where(valid, mesh_of[safe_tri] if tri.size and triangles.shape[0] else -1, -1)
    return DepthRender(
        camera=camera,
        depth=np.where(valid, depth, 0.0).reshape(h, w),
        object_id=np.where(valid, ids[np.maximum(mesh_index, 0)] if ids.size else 0, BACKGROUND_ID)
        .astype(np.int32)
        .reshape(h, w),
        mesh_index=mesh_index.astype(np.int32).reshape(h, w),
        triangle_id=np.where(valid, local[safe_tri] if local.size else -1, -1).astype(np.int32).reshape(h, w),
        barycentric=np.where(valid[:, None], bary, 0.0).reshape(h, w, 3),
    )


def backproject(render_: DepthRender) -> tuple[np.ndarray, np.ndarray]:
    """World points of the valid pixels of a render: ``(points (N, 3) [m], flat pixel index (N,))``."""
    cam = render_.camera
    flat = np.flatnonzero(render_.depth.reshape(-1) > 0)
    dirs = cam.ray_directions().reshape(-1, 3)[flat]
    z = render_.depth.reshape(-1)[flat]
    forward = cam.rotation[:, 2]
    points = np.asarray(cam.position)[None, :] + dirs * (z / (dirs @ forward))[:, None]
    return points, flat


@dataclasses.dataclass(frozen=True, eq=False)
class Observation:
    """Fused world-frame point cloud of all cameras, each point labelled.

    Attributes:
      points: ``(N, 3)`` [m] observed points (noisy unless ``mode == "privileged"``).
      object_id: ``(N,)`` int32 segmentation id of each point.
      mesh_index: ``(N,)`` int32 index into the mesh list given to :func:`observe`.
      triangle_id: ``(N,)`` int32 face of that mesh the point lies on.
      barycentric: ``(N, 3)`` weights of that face's vertices (noise-free surface point).
      camera_index: ``(N,)`` int32 index of the camera that saw it (-1 in privileged mode).
      mode: ``"camera"`` or ``"privileged"``.
      renders: the per-camera :class:`DepthRender` images (empty in privileged mode).
    """

    points: np.ndarray
    object_id: np.ndarray
    mesh_index: np.ndarray
    triangle_id: np.ndarray
    barycentric: np.ndarray
    camera_index: np.ndarray
    mode: str
    renders: tuple = ()

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def select(self, mask: np.ndarray) -> Observation:
        """The sub-observation of the points where ``mask (N,)`` is true."""
        return dataclasses.replace(
            self,
            points=self.points[mask],
            object_id=self.object_id[mask],
            mesh_index=self.mesh_index[mask],
            triangle_id=self.triangle_id[mask],
            barycentric=self.barycentric[mask],
            camera_index=self.camera_index[mask],
        )

    def object_cloud(self, object_id: int) -> Observation:
        """The points segmented as ``object_id``."""
        return self.select(self.object_id == object_id)

    def true_points(self, meshes: Sequence[SceneMesh]) -> np.ndarray:
        """Noise-free surface positions ``(N, 3)`` [m] of the points on ``meshes`` (the ones observed)."""
        out = np.zeros_like(self.points)
        for k, m in enumerate(meshes):
            sel = self.mesh_index == k
            if np.any(sel):
                out[sel] = interpolate_vertex_attribute(
                    m.faces, self.triangle_id[sel], self.barycentric[sel], m.vertices
                )
        return out


def interpolate_vertex_attribute(
    faces: np.ndarray, triangle_id: np.ndarray, barycentric: np.ndarray, attribute: np.ndarray
) -> np.ndarray:
    """``sum_k barycentric[:, k] * attribute[faces[triangle_id, k]]``: ``(N, ...)`` per point.

    ``faces (F, 3)``, ``triangle_id (N,)``, ``barycentric (N, 3)``, ``attribute (V, ...)``.
    """
    attribute = np.asarray(attribute)
    corners = attribute[np.asarray(faces)[np.asarray(triangle_id)]]  # (N, 3, ...)
    b = np.asarray(barycentric).reshape(barycentric.shape[0], 3, *([1] * (attribute.ndim - 1)))
    return np.sum(b * corners, axis=1)


def observe(
    cameras: Sequence[Camera],
    meshes: Sequence[SceneMesh],
    rng: np.random.Generator | None = None,
    mode: str = "camera",
    dropout: float = 0.0,
    max_points_per_object: int | None = None,
) -> Observation:
    """Observe ``meshes`` with ``cameras``.

    Args:
      cameras: the views (for instance :func:`default_cameras`).
      meshes: world-frame meshes with segmentation ids.
      rng: random generator (noise, dropout, subsampling); required whenever any is active.
      mode: ``"camera"`` (partial, noisy, per-view occlusion) or ``"privileged"`` (every mesh
        vertex, exact, no noise; for debugging only).
      dropout: probability in ``[0, 1)`` that a valid pixel is dropped (sensor holes).
      max_points_per_object: if given, each object's fused cloud is randomly subsampled to at
        most this many points.

    Returns:
      An :class:`Observation`.
    """
    if mode not in ("camera", "privileged"):
        raise ValueError(f"observe: mode must be 'camera' or 'privileged', got {mode!r}")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"observe: dropout must lie in [0, 1), got {dropout}")
    _validate_meshes(meshes)
    if mode == "privileged":
        return _privileged(meshes)
    needs_rng = dropout > 0 or max_points_per_object is not None or any(c.depth_noise_std > 0 for c in cameras)
    if needs_rng and rng is None:
        raise ValueError("observe: noise, dropout or subsampling is configured, pass rng=np.random.default_rng(seed)")
    renders, parts = [], []
    for ci, cam in enumerate(cameras):
        r = render(cam, meshes, rng)
        renders.append(r)
        pts, flat = backproject(r)
        keep = np.ones(flat.shape[0], bool)
        if dropout > 0:
            keep = rng.random(flat.shape[0]) >= dropout
        pts, flat = pts[keep], flat[keep]
        parts.append(
            (
                pts,
                r.object_id.reshape(-1)[flat],
                r.mesh_index.reshape(-1)[flat],
                r.triangle_id.reshape(-1)[flat],
                r.barycentric.reshape(-1, 3)[flat],
                np.full(flat.shape[0], ci, np.int32),
            )
        )
    cols = [np.concatenate([p[i] for p in parts]) if parts else None for i in range(6)]
    if not parts:
        cols = [
            np.zeros((0, 3)),
            *(np.zeros(0, np.int32) for _ in range(3)),
            np.zeros((0, 3)),
            np.zeros(0, np.int32),
        ]
    obs = Observation(
        points=cols[0],
        object_id=cols[1].astype(np.int32),
        mesh_index=cols[2].astype(np.int32),
        triangle_id=cols[3].astype(np.int32),
        barycentric=cols[4],
        camera_index=cols[5].astype(np.int32),
        mode="camera",
        renders=tuple(renders),
    )
    if max_points_per_object is not None:
        keep = np.zeros(obs.num_points, bool)
        for oid in np.unique(obs.object_id):
            idx = np.flatnonzero(obs.object_id == oid)
            if idx.size > max_points_per_object:
                idx = rng.choice(idx, max_points_per_object, replace=False)
            keep[idx] = True
        obs = obs.select(keep)
    return obs


def _empty_observation(mode: str) -> Observation:
    ints = np.zeros(0, np.int32)
    return Observation(np.zeros((0, 3)), ints, ints, ints, np.zeros((0, 3)), ints, mode)


def _privileged(meshes: Sequence[SceneMesh]) -> Observation:
    """Every vertex of every mesh, exact; each labelled with one face containing it."""
    pts, oid, midx, tid, bary = [], [], [], [], []
    for k, m in enumerate(meshes):
        v = np.asarray(m.vertices, np.float64)
        f = np.asarray(m.faces, np.int64)
        used = np.zeros(v.shape[0], bool)
        face_of = np.full(v.shape[0], -1, np.int64)
        corner_of = np.zeros(v.shape[0], np.int64)
        for c in range(3):  # later corners overwrite: any incident face is fine
            face_of[f[:, c]] = np.arange(f.shape[0])
            corner_of[f[:, c]] = c
            used[f[:, c]] = True
        sel = np.flatnonzero(used)
        b = np.zeros((sel.size, 3))
        b[np.arange(sel.size), corner_of[sel]] = 1.0
        pts.append(v[sel])
        oid.append(np.full(sel.size, m.object_id, np.int32))
        midx.append(np.full(sel.size, k, np.int32))
        tid.append(face_of[sel].astype(np.int32))
        bary.append(b)
    if not pts:
        return Observation(
            np.zeros((0, 3)),
            *(np.zeros(0, np.int32) for _ in range(3)),
            np.zeros((0, 3)),
            np.zeros(0, np.int32),
            "privileged",
        )
    n = sum(p.shape[0] for p in pts)
    return Observation(
        points=np.concatenate(pts),
        object_id=np.concatenate(oid),
        mesh_index=np.concatenate(midx),
        triangle_id=np.concatenate(tid),
        barycentric=np.concatenate(bary),
        camera_index=np.full(n, -1, np.int32),
        mode="privileged",
    )


def _icosphere(radius: float) -> tuple[np.ndarray, np.ndarray]:
    """A 20-face icosahedron of circumradius ``radius`` [m] centred at the origin."""
    p = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
         [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]],
        np.float64,
    )  # fmt: skip
    v *= radius / np.linalg.norm(v[0])
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
         [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        np.int32,
    )  # fmt: skip
    return v, f


#: How far [m] in front of a point another surface must cut a camera's line of sight to hide it
#: (a flat bag's two layers lie 4 mm apart; a point on the seen surface is cut at 0).
HIDDEN_SURFACE_TOL = 0.002


def hidden_by_surface(vertices, faces, points, viewpoints, tol: float = HIDDEN_SURFACE_TOL) -> np.ndarray:
    """``(K,)`` bool: each point is hidden by the surface ``vertices (V, 3) [m], faces (F, 3)`` from
    every viewpoint ``(C, 3)`` [m]: the segment from the viewpoint to the point crosses the surface
    more than ``tol`` [m] before reaching it.

    Used on a mesh the caller knows (the demonstration's own object) to tell which of its
    keypoints its cameras cannot see, however close they lie to a seen surface: the bottom layer
    of a flat bag is 4 mm under the top, too near for a distance test on the observed cloud.
    The cameras' field of view is not tested (the object is in view)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    hidden = np.ones(points.shape[0], bool)
    for view in np.asarray(viewpoints, np.float64).reshape(-1, 3):
        ray = points - view
        dist = np.linalg.norm(ray, axis=1)
        hit = geometry_np.ray_triangle_distances(np.broadcast_to(view, points.shape), ray / dist[:, None], tri)
        hidden &= hit < dist - tol
    return hidden


#: :func:`covered_by_other_layer`: the observed points nearest a keypoint that vote on its layer.
LAYER_VOTE_POINTS = 8


def covered_by_other_layer(
    cloud_layers, cloud, keypoint_layers, keypoints, count: int = LAYER_VOTE_POINTS
) -> np.ndarray:
    """``(K,)`` bool: most of the ``count`` observed points nearest each keypoint lie on another layer.

    Used, like :func:`hidden_by_surface`, on an object the caller knows (the demonstration's own
    cloth, whose particles carry template layers): a keypoint on a bag's bottom layer at its open
    edge is in the cameras' sight past the top layer's edge a few millimetres above it, so the ray
    test counts it as seen, while the surface observed around it is the top layer's, which moves
    away from it when the opening is lifted.

    Args:
      cloud_layers: ``(N,)`` the layer coordinate in ``[0, 1]`` of every observed point (its nearest
        particle's third template coordinate: 0 / 1 on the bottom / top layer of the procedural
        families, the normalised height on a user mesh); two points more than 0.5 apart lie on
        different layers. cloud: ``(N, 3)`` [m]; keypoint_layers: ``(K,)`` the same for the
        keypoints; keypoints: ``(K, 3)`` [m]; count: observed points that vote (fewer when the
        cloud has fewer).
    """
    cloud = np.asarray(cloud, np.float64).reshape(-1, 3)
    keypoints = np.asarray(keypoints, np.float64).reshape(-1, 3)
    if cloud.shape[0] == 0:
        return np.zeros(keypoints.shape[0], bool)
    d = np.linalg.norm(keypoints[:, None, :] - cloud[None, :, :], axis=-1)
    nearest = np.argsort(d, axis=1)[:, : min(count, cloud.shape[0])]
    layers = np.asarray(cloud_layers, np.float64).reshape(-1)
    other = np.abs(layers[nearest] - np.asarray(keypoint_layers, np.float64).reshape(-1, 1)) > 0.5
    return other.mean(axis=1) > 0.5


def rigid_mesh(scene, rigid_pose: np.ndarray) -> SceneMesh:
    """The rigid body's camera mesh (:data:`RIGID_ID`, world frame) at ``rigid_pose (7,)``
    ``[px, py, pz, qx, qy, qz, qw]``: its body-frame mesh moved by the pose (the first of :func:`scene_meshes`)."""
    pose = np.asarray(rigid_pose, np.float64)
    rv = np.asarray(scene.rigid.mesh_vertices, np.float64).reshape(-1, 3)
    return SceneMesh(geometry_np.transform_points(pose, rv), np.asarray(scene.rigid.mesh_faces), RIGID_ID, "rigid")


def scene_meshes(scene, particle_q: np.ndarray, rigid_pose: np.ndarray) -> list[SceneMesh]:
    """The standard camera meshes of one world of a :class:`smdjax.sim.base.SceneSpec`.

    Args:
      scene: the scene spec.
      particle_q: ``(P, 3)`` [m] cloth particles followed by loose particles (one world).
      rigid_pose: ``(7,)`` pose of the rigid body.

    Returns:
      ``[rigid (RIGID_ID), cloth (DEFORMABLE_ID), loose particles as one mesh of small
      icosahedra (LOOSE_ID, only if the scene has any)]``. For the loose mesh, triangle ``t``
      belongs to loose particle ``t // 20``.
    """
    particle_q = np.asarray(particle_q, np.float64)
    n_cloth = scene.cloth.num_particles
    meshes = [
        rigid_mesh(scene, rigid_pose),
        SceneMesh(particle_q[:n_cloth], np.asarray(scene.cloth.faces), DEFORMABLE_ID, "deformable"),
    ]
    loose = particle_q[n_cloth:]
    if loose.shape[0]:
        sv, sf = _icosphere(scene.loose_radius)
        verts = (loose[:, None, :] + sv[None]).reshape(-1, 3)
        faces = (sf[None] + sv.shape[0] * np.arange(loose.shape[0])[:, None, None]).reshape(-1, 3)
        meshes.append(SceneMesh(verts, faces, LOOSE_ID, "loose"))
    return meshes
