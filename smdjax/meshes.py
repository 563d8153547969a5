"""User meshes: load, validate, and turn into a simulated rigid body or cloth.

Researchers bring their own objects as mesh files (OBJ, STL, PLY, GLB; read with trimesh).
:func:`load_mesh` converts units and the up axis to smdjax's convention (metres, z up) and
rejects broken meshes with a :class:`MeshError` that says what is wrong. :func:`rigid_from_mesh`
turns a mesh into a kinematic :class:`~smdjax.sim.base.RigidSpec` (area-sampled surface points,
a few oriented boxes as collision primitives); :func:`cloth_from_mesh` turns one into a
:class:`~smdjax.scenes.cloth.ClothMesh` (resampled to a simulable particle count, template
coordinates from a planar parametrisation, skeleton points by farthest point sampling).

All functions are pure: same inputs and seed, same outputs.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from .geometry_np import matrix_to_quat as matrix_to_quat_np
from .scenes.cloth import ClothMesh
from .sim.base import RigidSpec

# Units a mesh file may be written in, as metres per unit.
UNIT_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001}
UP_AXES = ("z", "y")
SUPPORTED_SUFFIXES = (".obj", ".stl", ".ply", ".glb")
# Plausible size of a manipulated object: bounding-box diagonal [m] after unit conversion.
MIN_DIAGONAL = 0.02
MAX_DIAGONAL = 3.0
# A face whose area is below this fraction of diagonal^2 counts as degenerate (zero area).
DEGENERATE_AREA_FRACTION = 1e-12
# Default sizes of the derived simulation objects.
DEFAULT_SURFACE_POINTS = 512
DEFAULT_COLLISION_BOXES = 4
DEFAULT_CLOTH_PARTICLES = 400
DEFAULT_SKELETON_POINTS = 40


class MeshError(ValueError):
    """A user mesh cannot be used; the message says what is wrong and, where possible, how to fix it."""


@dataclasses.dataclass(frozen=True, eq=False)
class TriangleMesh:
    """A validated triangle mesh in metres, z up.

    Attributes:
      vertices: ``(V, 3)`` float64 [m]. faces: ``(F, 3)`` int32. source: file it came from.
    """

    vertices: np.ndarray
    faces: np.ndarray
    source: str = ""

    @property
    def diagonal(self) -> float:
        """Bounding-box diagonal [m]."""
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))

    def face_areas(self) -> np.ndarray:
        """``(F,)`` [m^2]."""
        t = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def _up_to_z(vertices: np.ndarray, up_axis: str) -> np.ndarray:
    if up_axis == "z":
        return vertices
    # y up -> z up: rotate +90 deg about x, (x, y, z) -> (x, -z, y).
    return np.stack([vertices[:, 0], -vertices[:, 2], vertices[:, 1]], axis=1)


def validate_mesh(vertices: np.ndarray, faces: np.ndarray, name: str = "mesh", units: str = "m") -> TriangleMesh:
    """Check raw arrays (already in metres) and return a :class:`TriangleMesh`, or raise :class:`MeshError`.

    Rejects: no vertices or faces; non-finite vertices; face indices out of range; zero-area faces
    (says how many); a bounding-box diagonal outside ``[MIN_DIAGONAL, MAX_DIAGONAL]`` m (says
    which ``units`` would fit, given that the file was read as ``units``).
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces)
    if vertices.size == 0 or faces.size == 0:
        raise MeshError(
            f"{name}: empty mesh ({vertices.reshape(-1, 3).shape[0] if vertices.size else 0} vertices, "
            f"{faces.reshape(-1, 3).shape[0] if faces.size else 0} faces); a triangle mesh needs both"
        )
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise MeshError(f"{name}: vertices must be (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"{name}: faces must be triangles (F, 3), got {faces.shape}")
    bad = ~np.all(np.isfinite(vertices), axis=1)
    if bad.any():
        raise MeshError(
            f"{name}: {int(bad.sum())} of {vertices.shape[0]} vertices are NaN or infinite "
            f"(first at index {int(np.flatnonzero(bad)[0])})"
        )
    faces = faces.astype(np.int64)
    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise MeshError(
            f"{name}: face indices out of range [0, {vertices.shape[0]}): min {faces.min()}, max {faces.max()}"
        )
    mesh = TriangleMesh(vertices, faces.astype(np.int32), name)
    diag = mesh.diagonal
    if not MIN_DIAGONAL <= diag <= MAX_DIAGONAL:
        raw = diag / UNIT_SCALE[units]
        fits = [u for u, s in UNIT_SCALE.items() if MIN_DIAGONAL <= raw * s <= MAX_DIAGONAL]
        hint = f"units={fits[0]!r} would give {raw * UNIT_SCALE[fits[0]]:.3g} m" if fits else "no unit fits"
        raise MeshError(
            f"{name}: implausible scale: bounding-box diagonal {diag:.3g} m with units={units!r} is outside "
            f"[{MIN_DIAGONAL}, {MAX_DIAGONAL}] m; {hint}"
        )
    areas = mesh.face_areas()
    degenerate = areas <= DEGENERATE_AREA_FRACTION * diag * diag
    if degenerate.any():
        raise MeshError(
            f"{name}: {int(degenerate.sum())} of {faces.shape[0]} faces are degenerate (zero area; first at "
            f"face {int(np.flatnonzero(degenerate)[0])}); remove them or pass drop_degenerate=True"
        )
    return mesh


def load_mesh(
    path: str | os.PathLike,
    units: str = "m",
    up_axis: str = "z",
    drop_degenerate: bool = False,
) -> TriangleMesh:
    """Read a mesh file and validate it (see :func:`validate_mesh`).

    Args:
      path: an ``.obj``, ``.stl``, ``.ply`` or ``.glb`` file; a GLB scene's geometries are merged
        with their scene-graph transforms.
      units: length unit of the file, one of :data:`UNIT_SCALE` (``"m"``, ``"cm"``, ``"mm"``).
      up_axis: the file's up axis, ``"z"`` or ``"y"`` (y-up files are rotated to z up).
      drop_degenerate: remove zero-area faces instead of rejecting the mesh.

    Returns:
      A :class:`TriangleMesh` in metres, z up, in the file's own origin.
    """
    import trimesh  # imported lazily: only user-mesh loading needs it

    name = os.fspath(path)
    if units not in UNIT_SCALE:
        raise MeshError(f"{name}: unknown units {units!r}; choose one of {sorted(UNIT_SCALE)}")
    if up_axis not in UP_AXES:
        raise MeshError(f"{name}: unknown up_axis {up_axis!r}; choose one of {UP_AXES}")
    suffix = os.path.splitext(name)[1].lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MeshError(f"{name}: unsupported file type {suffix!r}; use one of {SUPPORTED_SUFFIXES}")
    if not os.path.isfile(name):
        raise MeshError(f"{name}: no such file")
    try:
        loaded = trimesh.load(name, process=False, force=None)
    except Exception as err:  # trimesh raises many types for unreadable files
        raise MeshError(f"{name}: could not be read as {suffix[1:].upper()}: {err}") from err
    if isinstance(loaded, trimesh.Scene):
        parts = [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)]
        if not parts:
            raise MeshError(f"{name}: empty mesh (the file holds no triangle geometry)")
        loaded = trimesh.util.concatenate(parts)
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"{name}: empty mesh (no triangles; found {type(loaded).__name__})")
    vertices = np.asarray(loaded.vertices, np.float64).reshape(-1, 3) * UNIT_SCALE[units]
    faces = np.asarray(loaded.faces).reshape(-1, 3)
    if vertices.size:
        vertices = _up_to_z(vertices, up_axis)
    if drop_degenerate and vertices.size and faces.size and np.all(np.isfinite(vertices)):
        t = vertices[faces]
        area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
        diag = np.linalg.norm(vertices.max(0) - vertices.min(0))
        faces = faces[area > DEGENERATE_AREA_FRACTION * diag * diag]
    return validate_mesh(vertices, faces, name, units)


# --------------------------------------------------------------------------------------------
# Sampling helpers
# --------------------------------------------------------------------------------------------
def sample_surface(mesh: TriangleMesh, count: int, seed: int = 0) -> np.ndarray:
    """``count`` points ``(count, 3)`` [m] uniformly by area on the mesh surface (seeded)."""
    rng = np.random.default_rng(seed)
    areas = mesh.face_areas()
    face = rng.choice(areas.size, size=count, p=areas / areas.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, mesh.vertices[mesh.faces[face]])


def surface_moments(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact area-weighted mean ``(3,)`` [m] and covariance ``(3, 3)`` [m^2] of a triangle surface."""
    t = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    total = area.sum()
    mean = np.einsum("f,fd->d", area, t.mean(axis=1)) / total
    c = t - mean
    s = c.sum(axis=1)
    # Integral of x x^T over a triangle = area / 12 * (sum_i v_i v_i^T + s s^T).
    second = np.einsum("f,fki,fkj->ij", area, c, c) + np.einsum("f,fi,fj->ij", area, s, s)
    return mean, second / (12.0 * total)


def principal_frame(vertices: np.ndarray, faces: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Oriented bounding-box frame of a surface (or of a point set when ``faces`` is None).

    Returns ``(centre (3,) [m], axes (3, 3))``: axes (columns) are the principal axes of the
    surface's second moments sorted by decreasing variance, right-handed, signs fixed (largest
    component positive) so results are deterministic; ``centre`` is the centre of the box spanned
    by the vertices in that frame.
    """
    if faces is None or len(faces) == 0:
        mean = vertices.mean(0)
        cov = np.cov((vertices - mean).T)
    else:
        mean, cov = surface_moments(vertices, faces)
    _, vecs = np.linalg.eigh(cov)
    axes = vecs[:, ::-1].copy()
    for k in range(3):
        if axes[np.argmax(np.abs(axes[:, k])), k] < 0:
            axes[:, k] *= -1
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    local = (vertices - mean) @ axes
    centre = mean + axes @ (0.5 * (local.min(0) + local.max(0)))
    return centre, axes


# --------------------------------------------------------------------------------------------
# Rigid
# --------------------------------------------------------------------------------------------
def rigid_from_mesh(
    mesh: TriangleMesh,
    num_surface_points: int = DEFAULT_SURFACE_POINTS,
    num_boxes: int = DEFAULT_COLLISION_BOXES,
    recenter: bool = True,
    seed: int = 0,
) -> RigidSpec:
    """A kinematic rigid body from a mesh.

    Collision: the mesh's oriented bounding box (PCA frame) is cut into ``num_boxes`` slabs along
    its longest axis and each slab is replaced by the tight oriented box of the surface inside it,
    which follows tapered and bent shapes better than one box. Surface points are area-sampled.

    Args:
      mesh: a validated mesh [m].
      num_surface_points: ``N`` surface samples.
      num_boxes: number of collision boxes (>= 1).
      recenter: put the body origin at the centre of the oriented bounding box (else keep the file's).
      seed: sampling seed.

    Returns:
      A :class:`RigidSpec` in the body frame, no capsules.
    """
    if num_boxes < 1:
        raise ValueError(f"rigid_from_mesh: num_boxes must be >= 1, got {num_boxes}")
    dense = np.concatenate([sample_surface(mesh, max(4 * num_surface_points, 2000), seed + 1), mesh.vertices])
    centre, axes = principal_frame(mesh.vertices, mesh.faces)
    offset = centre if recenter else np.zeros(3)
    vertices = mesh.vertices - offset
    dense = dense - offset
    local = (dense - (centre - offset)) @ axes
    lo, hi = local[:, 0].min(), local[:, 0].max()
    edges = np.linspace(lo, hi, num_boxes + 1)
    quat = matrix_to_quat_np(axes)
    boxes = []
    for k in range(num_boxes):
        sel = (local[:, 0] >= edges[k]) & (local[:, 0] <= edges[k + 1])
        if not sel.any():
            continue
        bmin, bmax = local[sel].min(0), local[sel].max(0)
        bmin[0], bmax[0] = edges[k], edges[k + 1]
        half = np.maximum(0.5 * (bmax - bmin), 1e-4)
        c = (centre - offset) + axes @ (0.5 * (bmin + bmax))
        boxes.append(np.concatenate([c, quat, half]))
    surface = sample_surface(TriangleMesh(vertices, mesh.faces), num_surface_points, seed)
    return RigidSpec(
        capsules=np.zeros((0, 7)),
        boxes=np.asarray(boxes, np.float64),
        surface_points=surface,
        mesh_vertices=vertices,
        mesh_faces=mesh.faces.astype(np.int32),
    )


# --------------------------------------------------------------------------------------------
# Deformable
# --------------------------------------------------------------------------------------------
def _cluster_vertices(vertices: np.ndarray, faces: np.ndarray, cell: float):
    """Vertex-clustering decimation on a grid of ``cell`` [m]: merged vertices are averaged."""
    keys = np.floor((vertices - vertices.min(0)) / cell).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    n = int(inverse.max()) + 1
    new_v = np.zeros((n, 3))
    np.add.at(new_v, inverse, vertices)
    new_v /= np.bincount(inverse, minlength=n)[:, None]
    f = inverse[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)  # drop duplicate faces
    f = f[np.sort(first)]
    used = np.unique(f)
    remap = np.full(n, -1, np.int64)
    remap[used] = np.arange(used.size)
    return new_v[used], remap[f]


def _resample(mesh: TriangleMesh, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Subdivide (too coarse) or cluster (too fine) to about ``target`` vertices (at most 1.25x)."""
    import trimesh

    v, f = mesh.vertices, mesh.faces.astype(np.int64)
    if v.shape[0] < 0.5 * target:
        area = float(mesh.face_areas().sum())
        edge = np.sqrt(2.0 * area / max(target, 1)) * 1.2
        v, f = trimesh.remesh.subdivide_to_size(v, f, max_edge=edge)
        v = np.asarray(v, np.float64)
        f = np.asarray(f, np.int64)
        # subdivide_to_size leaves duplicate vertices on shared edges: weld them.
        keys = np.round((v - v.min(0)) / (1e-9 + mesh.diagonal * 1e-9)).astype(np.int64)
        _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        v, f = v[first], inverse.reshape(-1)[f]
    if v.shape[0] > 1.25 * target:
        lo, hi = 1e-6 * mesh.diagonal, mesh.diagonal
        best = None
        for _ in range(40):  # bisection on the cell size
            cell = np.sqrt(lo * hi)
            cv, cf = _cluster_vertices(v, f, cell)
            if cv.shape[0] > 1.25 * target:
                lo = cell
            else:
                best = (cv, cf)
                hi = cell
                if cv.shape[0] >= 0.8 * target:
                    break
        if best is None:
            best = _cluster_vertices(v, f, hi)
        v, f = best
    return v, f.astype(np.int32)


def cloth_from_mesh(
    mesh: TriangleMesh,
    target_particles: int = DEFAULT_CLOTH_PARTICLES,
    num_skeleton: int = DEFAULT_SKELETON_POINTS,
    family: str = "user",
) -> ClothMesh:
    """A simulable cloth from a (surface) mesh.

    The mesh is subdivided or vertex-clustered to about ``target_particles`` vertices, moved so
    that its oriented bounding box is centred on the origin in x, y with its lowest point on z = 0,
    and rotated so its two largest principal axes lie along x, y (laid out flat). Template
    coordinates are the vertices' normalised coordinates in that frame (``[0, 1]^3``; a planar
    parametrisation for flat garments, normalised bounding-box coordinates otherwise). Skeleton
    points are ``num_skeleton`` farthest-point samples (started at the vertex nearest the
    template origin, so the order is deterministic).

    Regions: ``all``; ``boundary`` (vertices on open edges, ordered by index); ``top`` / ``bottom``
    (vertices above / below the mid plane of the thickness axis).
    """
    from .geometry import farthest_point_sampling

    v, f = _resample(mesh, target_particles)
    centre, axes = principal_frame(v, f)
    local = (v - centre) @ axes
    local[:, 2] -= local[:, 2].min()
    lo, hi = local.min(0), local.max(0)
    extent = np.where(hi - lo > 1e-9, hi - lo, 1.0)
    template = (local - lo) / extent
    if np.ptp(local[:, 2]) < 1e-9:
        template[:, 2] = 0.0
    start = int(np.argmin(np.sum(template**2, axis=1)))
    k = min(num_skeleton, v.shape[0])
    skeleton = np.asarray(farthest_point_sampling(local.astype(np.float32), k, start_index=start))
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    boundary = np.unique(uniq[count == 1])
    mid = 0.5 * (local[:, 2].min() + local[:, 2].max())
    regions = {
        "all": np.arange(v.shape[0], dtype=np.int32),
        "boundary": boundary.astype(np.int32),
        "top": np.flatnonzero(local[:, 2] > mid).astype(np.int32),
        "bottom": np.flatnonzero(local[:, 2] <= mid).astype(np.int32),
    }
    return ClothMesh(
        vertices=local,
        faces=f.astype(np.int32),
        template=template,
        skeleton=skeleton.astype(np.int32),
        regions=regions,
        family=family,
    )
