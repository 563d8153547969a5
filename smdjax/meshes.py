"""User meshes: load, validate, and turn into a simulated rigid body or cloth.

Researchers bring their own objects as mesh files (OBJ, STL, PLY, GLB; read with trimesh).
:func:`load_mesh` converts units and the up axis to smdjax's convention (metres, z up) and
rejects broken meshes with a :class:`MeshError` that says what is wrong.

* Rigid: :func:`align_rigid_mesh` puts the mesh into its family's body frame (registered to the
  task's procedural reference shape, so the modelling direction of the file does not matter) and
  :func:`rigid_from_mesh` turns it into a kinematic :class:`~smdjax.sim.base.RigidSpec`
  (area-sampled surface points; oriented boxes fitted to clusters of its solid as collision
  primitives, :func:`collision_boxes`).
* Deformable: :func:`cloth_from_mesh` turns a mesh into a :class:`~smdjax.scenes.cloth.ClothMesh`
  (resampled to a simulable particle count, laid out flat with an opening towards +x, template
  coordinates, skeleton points by farthest point sampling) with named regions found on the
  geometry (:func:`automatic_regions`) or set by the user (:func:`select_region`).

A task config names user meshes with a spec (:func:`check_mesh_spec` lists the keys). All
functions are pure: same inputs and seed, same outputs.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from .geometry_np import matrix_to_quat as matrix_to_quat_np
from .geometry_np import ray_triangle_distances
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
DEFAULT_COLLISION_BOXES = 32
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
def _area_samples(mesh: TriangleMesh, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points ``(count, 3)`` [m] uniformly by area on the surface and their faces ``(count,)``."""
    rng = np.random.default_rng(seed)
    areas = mesh.face_areas()
    face = rng.choice(areas.size, size=count, p=areas / areas.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, mesh.vertices[mesh.faces[face]]), face


def sample_surface(mesh: TriangleMesh, count: int, seed: int = 0) -> np.ndarray:
    """``count`` points ``(count, 3)`` [m] uniformly by area on the mesh surface (seeded)."""
    return _area_samples(mesh, count, seed)[0]


def mid_surface_points(mesh: TriangleMesh, count: int, seed: int = 0) -> np.ndarray:
    """``count`` points ``(count, 3)`` [m] on the mid-surface of a closed shell's parts.

    Each area sample (:func:`sample_surface`'s draw for ``seed``) moves half-way across the solid:
    along its face's normal, to either side, to the nearest other sheet of the surface, so a tube's
    samples land on its axis and a plate's on its mid-plane (what a procedural tool built from
    tubes and plates samples directly). The nearest sheet is the solid's other side wherever the
    parts are thinner than the gaps between them; a sample with no surface across stays put.
    """
    points, face = _area_samples(mesh, count, seed)
    triangles = mesh.vertices[mesh.faces]
    normal = np.cross(triangles[face, 1] - triangles[face, 0], triangles[face, 2] - triangles[face, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
    lift = 1e-6 * mesh.diagonal  # off the sample's own face
    forward = ray_triangle_distances(points + lift * normal, normal, triangles)
    backward = ray_triangle_distances(points - lift * normal, -normal, triangles)
    side = np.where(backward <= forward, -1.0, 1.0)
    across = np.minimum(forward, backward) + lift
    across = np.where(np.isfinite(across), across, 0.0)
    return points + (0.5 * side * across)[:, None] * normal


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
# Collision model of a user rigid body: oriented boxes fitted to clusters of its solid
# (:func:`collision_boxes`).
#: Voxels along the bounding-box diagonal: the resolution of the solid the boxes are fitted to.
COLLISION_VOXELS_PER_DIAGONAL = 128
#: Surface samples per voxel face area (every surface voxel gets several samples).
COLLISION_SAMPLES_PER_VOXEL_AREA = 4.0
COLLISION_MAX_SAMPLES = 200_000
#: Least half thickness of a collision box [m]: an open sheet (zero thickness) collides as a 4 mm
#: plate, like the procedural racket's string bed.
MIN_BOX_HALF_THICKNESS = 0.002
#: Clusters the solid is first cut into (k-means), before neighbouring clusters are merged.
INITIAL_CLUSTERS = 384
#: Each cluster may merge with one of its this many nearest clusters (by centre).
MERGE_NEIGHBOURS = 8
#: Once at most ``max_boxes`` remain, a merge still happens while the volume it adds is below a
#: layer this many voxels thick over the merged box's surface (sampling noise, a face's own plate).
MERGE_SLACK_VOXELS = 0.1


def _principal_axes(points: np.ndarray) -> np.ndarray:
    """Right-handed principal axes ``(3, 3)`` (columns, largest variance first) of ``points (N, 3)``."""
    if len(points) < 3:
        return np.eye(3)
    _, vecs = np.linalg.eigh(np.cov((points - points.mean(0)).T))
    axes = vecs[:, ::-1].copy()
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return axes


def _oriented_box(points: np.ndarray, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tight box of ``points (N, 3)`` [m] along ``axes (3, 3)``: ``(centre (3,), half extents (3,))``,
    each half extent at least :data:`MIN_BOX_HALF_THICKNESS`."""
    local = points @ axes
    lo, hi = local.min(0), local.max(0)
    return axes @ (0.5 * (lo + hi)), np.maximum(0.5 * (hi - lo), MIN_BOX_HALF_THICKNESS)


def _box_volume(half: np.ndarray) -> float:
    return float(np.prod(2.0 * half))


def _box_area(half: np.ndarray) -> float:
    a, b, c = 2.0 * half
    return float(2.0 * (a * b + b * c + c * a))


def _smallest_box(points: np.ndarray, frames: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``(axes (3, 3), half extents (3,))`` of the smallest tight box of ``points`` along its principal
    axes or one of ``frames`` (the merged clusters' own: the principal axes of a merged cluster tilt
    when one part is sampled more densely, which would inflate its box)."""
    best = None
    for axes in [_principal_axes(points), *frames]:
        half = _oriented_box(points, axes)[1]
        if best is None or _box_volume(half) < _box_volume(best[1]):
            best = (axes, half)
    return best


def solid_points(mesh: TriangleMesh, seed: int = 0) -> tuple[np.ndarray, float]:
    """Points filling the solid of ``mesh`` and the voxel size [m] they were found at.

    The surface is sampled densely and voxelised (:data:`COLLISION_VOXELS_PER_DIAGONAL`); voxels
    enclosed by surface voxels are the inside of a closed shell. Returns ``(points (N, 3) [m]: the
    surface samples and the centres of the enclosed voxels, voxel)``; an open sheet stays a sheet.
    """
    from scipy import ndimage

    voxel = mesh.diagonal / COLLISION_VOXELS_PER_DIAGONAL
    area = float(mesh.face_areas().sum())
    count = int(min(COLLISION_MAX_SAMPLES, max(2000, COLLISION_SAMPLES_PER_VOXEL_AREA * area / voxel**2)))
    samples = np.concatenate([sample_surface(mesh, count, seed), mesh.vertices])
    origin = samples.min(0) - voxel
    index = np.floor((samples - origin) / voxel).astype(np.int64)
    surface = np.zeros(index.max(0) + 2, bool)
    surface[tuple(index.T)] = True
    interior = np.argwhere(ndimage.binary_fill_holes(surface) & ~surface)
    return np.concatenate([samples, origin + (interior + 0.5) * voxel]), voxel


def _kmeans(points: np.ndarray, k: int, iterations: int = 8) -> np.ndarray:
    """Cluster labels ``(N,)`` of k-means started at farthest-point samples (deterministic)."""
    k = min(k, len(points))
    chosen = [0]
    d2 = ((points - points[0]) ** 2).sum(-1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(d2)))
        d2 = np.minimum(d2, ((points - points[chosen[-1]]) ** 2).sum(-1))
    centres = points[chosen]
    labels = np.zeros(len(points), np.int64)
    for _ in range(iterations):
        d2 = (points**2).sum(-1)[:, None] - 2.0 * points @ centres.T + (centres**2).sum(-1)[None]
        labels = np.argmin(d2, axis=1)
        counts = np.bincount(labels, minlength=k)
        sums = np.stack([np.bincount(labels, weights=points[:, i], minlength=k) for i in range(3)], -1)
        centres = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], centres)
    return labels


def collision_boxes(
    mesh: TriangleMesh, max_boxes: int = DEFAULT_COLLISION_BOXES, seed: int = 0, rounded: bool = False
) -> np.ndarray:
    """Oriented boxes ``(K, 10)`` (centre [m], quaternion xyzw, half extents [m]) approximating the
    solid of ``mesh``, ``K <= max_boxes``, each with its longest side along its own x axis;
    ``rounded``: ``(K, 11)``, each row with the rounding radius [m] of its edges along x appended (the
    largest that keeps the box's points inside, :func:`_largest_rounding`).

    The solid (:func:`solid_points`) is cut into :data:`INITIAL_CLUSTERS` small clusters (k-means),
    each with its tight principal-frame box; then, bottom-up, the pair of neighbouring clusters whose
    merged box adds the least volume (merged box minus both boxes) is merged, while more than
    ``max_boxes`` remain or a merge adds less than a thin layer (:data:`MERGE_SLACK_VOXELS`) over
    the merged box. A racket's string bed thus merges into
    plates of its own thickness and its frame ring into arcs, instead of one box as thick as the
    frame over the whole head; a box-shaped mesh ends as one box.
    """
    import heapq

    if max_boxes < 1:
        raise ValueError(f"collision_boxes: max_boxes must be >= 1, got {max_boxes}")
    points, voxel = solid_points(mesh, seed)
    labels = _kmeans(points, INITIAL_CLUSTERS)
    clusters = {int(i): points[labels == i] for i in np.unique(labels)}
    # the solid's own principal frame is a candidate for every box: a flat object's boxes then stay
    # within its thickness where a cluster's own axes would tilt out of its plane
    whole = _principal_axes(points)
    boxes = {i: _smallest_box(c, [whole]) for i, c in clusters.items()}  # id -> (axes, half extents)
    heap: list = []

    def push_pairs(ids):
        alive = np.array(sorted(clusters))
        centres = np.stack([clusters[int(i)].mean(0) for i in alive])
        for i in ids:
            nearest = alive[np.argsort(((centres - clusters[i].mean(0)) ** 2).sum(-1))[1 : MERGE_NEIGHBOURS + 1]]
            for j in (int(j) for j in nearest):
                frames = [boxes[i][0], boxes[j][0], whole]
                axes, half = _smallest_box(np.concatenate([clusters[i], clusters[j]]), frames)
                added = _box_volume(half) - _box_volume(boxes[i][1]) - _box_volume(boxes[j][1])
                heapq.heappush(heap, (added, min(i, j), max(i, j), _box_area(half)))

    push_pairs(list(clusters))
    next_id = max(clusters) + 1
    while len(clusters) > 1:
        if not heap:  # every queued pair is gone: pair the remaining clusters anew
            push_pairs(list(clusters))
        added, i, j, area = heapq.heappop(heap)
        if i not in clusters or j not in clusters:
            continue
        if len(clusters) <= max_boxes and added > MERGE_SLACK_VOXELS * voxel * area:
            break
        clusters[next_id] = np.concatenate([clusters.pop(i), clusters.pop(j)])
        boxes[next_id] = _smallest_box(clusters[next_id], [boxes.pop(i)[0], boxes.pop(j)[0], whole])
        push_pairs([next_id])
        next_id += 1
    result = []
    for i in sorted(clusters):
        axes, half = boxes[i]
        centre = _oriented_box(clusters[i], axes)[0]
        # the longest side first (local x: the axis the rounded edges run along), right-handed
        order = np.argsort(-half, kind="stable")
        axes, half = axes[:, order], half[order]
        axes[:, 2] *= np.sign(np.linalg.det(axes))
        rounding = _largest_rounding(clusters[i] @ axes - centre @ axes, half, ROUNDING_TOLERANCE_VOXELS * voxel)
        result.append(np.concatenate([centre, matrix_to_quat_np(axes), half, [rounding]]))
    rows = np.asarray(result, np.float64)
    return rows if rounded else rows[:, :10]


#: Rounding radii tried for a collision box, as fractions of its smallest half extent, and how far
#: [voxels] a point of the box's solid may end outside the rounded box.
ROUNDING_STEPS = 8
ROUNDING_TOLERANCE_VOXELS = 0.25


def rounded_box_distance(local: np.ndarray, half: np.ndarray, rounding: float) -> np.ndarray:
    """Signed distance ``(N,)`` [m] of box-frame points ``local (N, 3)`` [m] to a box of half extents
    ``half (3,)`` whose four edges along its x axis are rounded by ``rounding`` [m] (the numpy twin of
    the contact kernel's ``rounded_box_distance``; ``rounding = 0``: the sharp box)."""
    q = np.abs(local[:, 1:]) - (half[1:] - rounding)
    section = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0) - rounding
    ends = np.abs(local[:, 0]) - half[0]
    both = np.stack([section, ends], axis=1)
    return np.linalg.norm(np.maximum(both, 0.0), axis=1) + np.minimum(both.max(axis=1), 0.0)


def _largest_rounding(local: np.ndarray, half: np.ndarray, tolerance: float) -> float:
    """The largest rounding radius [m] of the box's edges along its x axis (a multiple of
    ``min(half[1:]) / ROUNDING_STEPS``) at which every point of ``local (N, 3)`` [m] (box frame,
    centred) stays within ``tolerance`` [m] of the rounded box: a tube's box becomes the tube, a
    block keeps its edges."""
    for k in range(ROUNDING_STEPS, 0, -1):
        r = float(half[1:].min()) * k / ROUNDING_STEPS
        if rounded_box_distance(local, half, r).max() <= tolerance:
            return r
    return 0.0


def rigid_from_mesh(
    mesh: TriangleMesh,
    num_surface_points: int = DEFAULT_SURFACE_POINTS,
    num_boxes: int = DEFAULT_COLLISION_BOXES,
    recenter: bool = True,
    seed: int = 0,
) -> RigidSpec:
    """A kinematic rigid body from a mesh.

    Collision: at most ``num_boxes`` oriented boxes fitted to clusters of the mesh's solid, each
    rounded as far as its part of the solid allows (:func:`collision_boxes`): a round handle or frame
    tube collides as the tube, not as the square prism around it; surface points are area-sampled.

    Args:
      mesh: a validated mesh [m].
      num_surface_points: ``N`` surface samples.
      num_boxes: most collision boxes (>= 1).
      recenter: put the body origin at the centre of the oriented bounding box (else keep the file's).
      seed: sampling seed.

    Returns:
      A :class:`RigidSpec` in the body frame, no capsules.
    """
    if num_boxes < 1:
        raise ValueError(f"rigid_from_mesh: num_boxes must be >= 1, got {num_boxes}")
    centre, _ = principal_frame(mesh.vertices, mesh.faces)
    offset = centre if recenter else np.zeros(3)
    body = TriangleMesh(mesh.vertices - offset, mesh.faces, mesh.source)
    rows = collision_boxes(body, num_boxes, seed + 1, rounded=True)
    return RigidSpec(
        capsules=np.zeros((0, 7)),
        boxes=rows[:, :10],
        surface_points=sample_surface(body, num_surface_points, seed),
        mesh_vertices=body.vertices,
        mesh_faces=mesh.faces.astype(np.int32),
        box_radii=rows[:, 10],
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


# --------------------------------------------------------------------------------------------
# Deformable regions: found on an open mesh, or set by the user
# --------------------------------------------------------------------------------------------
def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Loops of a mesh's open edges (edges of one face): ``[(L_k,) vertex ids in walking order]``,
    longest first. A closed (watertight) mesh has none; a bag with one opening has one."""
    f = np.asarray(faces, np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    open_edges = uniq[count == 1]
    neighbours: dict[int, list[int]] = {}
    for a, b in open_edges.tolist():
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    loops, seen = [], set()
    for start in sorted(neighbours):
        if start in seen:
            continue
        loop, prev, cur = [start], -1, start
        seen.add(start)
        while True:
            nxt = [n for n in neighbours[cur] if n != prev and n not in seen]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
            loop.append(cur)
            seen.add(cur)
        loops.append(np.asarray(loop, np.int64))
    return sorted(loops, key=len, reverse=True)


# An opening is one-sided when its centroid lies this share of the cloth's length off the cloth's
# centroid (a bag's mouth); a flat sheet's boundary loop surrounds its centroid and is no opening.
OPENING_OFFSET_SHARE = 0.2


def opening_loop(local: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
    """The opening of a cloth laid out flat: its longest boundary loop if that loop lies to one
    side of the cloth (see :data:`OPENING_OFFSET_SHARE`), else None (a closed mesh, a flat sheet)."""
    loops = boundary_loops(faces)
    if not loops:
        return None
    offset = np.linalg.norm(local[loops[0]].mean(0)[:2] - local.mean(0)[:2])
    return loops[0] if offset >= OPENING_OFFSET_SHARE * np.ptp(local[:, 0]) else None


def _yaw_matrix(direction_xy: np.ndarray) -> np.ndarray:
    """Rotation about z taking the xy direction ``direction_xy (2,)`` to +x."""
    c, s = direction_xy / np.linalg.norm(direction_xy)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def _order_across(ids: np.ndarray, local: np.ndarray) -> np.ndarray:
    """``ids`` sorted by their y in the laid-out frame (across the opening, -y to +y)."""
    ids = np.unique(np.asarray(ids, np.int64))
    return ids[np.argsort(local[ids, 1], kind="stable")].astype(np.int32)


def automatic_regions(local: np.ndarray, faces: np.ndarray, opening: np.ndarray | None = None) -> dict:
    """Regions of a cloth laid out flat (``local (V, 3)`` [m], thickness along z, lowest at z = 0).

    Always: ``all``; ``top`` / ``bottom`` (vertices above / at or below the mid plane of the
    thickness); ``boundary`` (vertices on open edges). With an ``opening`` (the vertex loop of a
    bag's opening, at +x; see :func:`opening_loop`): ``opening`` (the loop),
    ``opening_top`` / ``opening_bottom`` (its vertices in each layer, ordered -y to +y),
    ``closed_end`` (the vertices within half an edge length of the far end, x = 0), and the aliases
    ``front`` = ``top``, ``back`` = ``bottom`` (the layer that faces up is the front panel).
    """
    v = np.asarray(local)
    mid = 0.5 * (v[:, 2].min() + v[:, 2].max())
    top = np.flatnonzero(v[:, 2] > mid).astype(np.int32)
    bottom = np.flatnonzero(v[:, 2] <= mid).astype(np.int32)
    loops = boundary_loops(faces)
    regions = {
        "all": np.arange(v.shape[0], dtype=np.int32),
        "top": top,
        "bottom": bottom,
        "boundary": np.unique(np.concatenate(loops)).astype(np.int32) if loops else np.zeros(0, np.int32),
    }
    if opening is None:
        return regions
    is_top = np.zeros(v.shape[0], bool)
    is_top[top] = True
    f = np.asarray(faces)
    edge = float(np.median(np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1)))
    regions.update(
        opening=opening.astype(np.int32),
        opening_top=_order_across(opening[is_top[opening]], v),
        opening_bottom=_order_across(opening[~is_top[opening]], v),
        closed_end=_order_across(np.flatnonzero(v[:, 0] <= v[:, 0].min() + 0.5 * edge), v),
        front=top,
        back=bottom,
    )
    return regions


REGION_RULE_KEYS = ("ids", "box")


def select_region(rule, file_vertices: np.ndarray, source_vertices: np.ndarray | None, name: str) -> np.ndarray:
    """Particle ids ``(K,)`` of one user region rule.

    Args:
      rule: a list of vertex ids of the mesh FILE (``[3, 17, ...]`` or ``{"ids": [...]}``; each is
        mapped to the nearest particle of the resampled cloth), or ``{"box": [[x0, y0, z0],
        [x1, y1, z1]]}``: the particles inside that box, in the file's coordinates after unit and
        up-axis conversion [m].
      file_vertices: ``(P, 3)`` [m] the cloth's particles in the file's coordinates.
      source_vertices: ``(V, 3)`` [m] the file's vertices (for ``ids``).
      name: region name (for errors).
    """
    if isinstance(rule, (list, tuple)):
        rule = {"ids": list(rule)}
    if not isinstance(rule, dict) or len(rule) != 1 or next(iter(rule)) not in REGION_RULE_KEYS:
        raise MeshError(
            f"regions.{name}: {rule!r} is not a region rule; use a list of vertex ids, {{'ids': [...]}} or "
            "{'box': [[x0, y0, z0], [x1, y1, z1]]}"
        )
    if "ids" in rule:
        ids = np.asarray(rule["ids"])
        if ids.size == 0 or ids.dtype.kind not in "iu" or ids.min() < 0 or ids.max() >= len(source_vertices):
            raise MeshError(
                f"regions.{name}: vertex ids must be integers in [0, {len(source_vertices)}), got {rule['ids']}"
            )
        d2 = ((source_vertices[ids][:, None] - file_vertices[None]) ** 2).sum(-1)
        chosen = np.argmin(d2, axis=1)
        return chosen[np.sort(np.unique(chosen, return_index=True)[1])].astype(np.int32)
    box = np.asarray(rule["box"], np.float64)
    if box.shape != (2, 3) or not np.all(np.isfinite(box)) or np.any(box[0] > box[1]):
        raise MeshError(
            f"regions.{name}: box must be [[x0, y0, z0], [x1, y1, z1]] with x0 <= x1 etc., got {rule['box']}"
        )
    inside = np.all((file_vertices >= box[0]) & (file_vertices <= box[1]), axis=1)
    if not inside.any():
        raise MeshError(f"regions.{name}: no particle of the cloth lies inside the box {box.tolist()} [m]")
    return np.flatnonzero(inside).astype(np.int32)


def cloth_from_mesh(
    mesh: TriangleMesh,
    target_particles: int = DEFAULT_CLOTH_PARTICLES,
    num_skeleton: int = DEFAULT_SKELETON_POINTS,
    family: str = "user",
    regions: dict | None = None,
) -> ClothMesh:
    """A simulable cloth from a (surface) mesh.

    The mesh is subdivided or vertex-clustered to about ``target_particles`` vertices and laid out
    flat: its two largest principal axes along x, y, its thickness along z, its lowest point on
    z = 0. A bag (a mesh with an opening, :func:`opening_loop`) is then turned about z so that its
    opening faces +x, and moved so that its far (closed) end is at x = 0, centred in y: the frame of
    the procedural bags. Any other mesh is centred on the origin in x, y. Template coordinates are
    the vertices' normalised coordinates in that frame (``[0, 1]^3``). Skeleton points are
    ``num_skeleton`` farthest-point samples (started at the vertex nearest the template origin,
    so the order is deterministic).

    Regions: those of :func:`automatic_regions`, then the user's ``regions`` (name -> rule, see
    :func:`select_region`), which add to them or replace them. Regions named ``opening*`` and
    ``closed_end`` are ordered across the bag (-y to +y).
    """
    from .geometry import farthest_point_sampling

    v, f = _resample(mesh, target_particles)
    if boundary_loops(f) == [] and boundary_loops(mesh.faces) != []:
        raise MeshError(
            f"{mesh.source}: resampling to {v.shape[0]} particles closed the mesh's open edges (its opening); "
            f"raise target_particles (the file has {mesh.vertices.shape[0]} vertices)"
        )
    centre, axes = principal_frame(v, f)
    local = (v - centre) @ axes
    local[:, 2] -= local[:, 2].min()
    opening = opening_loop(local, f)
    if opening is not None:
        local = local @ _yaw_matrix(local[opening].mean(0)[:2] - local.mean(0)[:2]).T
        local[:, 0] -= local[:, 0].min()
        local[:, 1] -= 0.5 * (local[:, 1].min() + local[:, 1].max())
    lo, hi = local.min(0), local.max(0)
    extent = np.where(hi - lo > 1e-9, hi - lo, 1.0)
    template = (local - lo) / extent
    if np.ptp(local[:, 2]) < 1e-9:
        template[:, 2] = 0.0
    start = int(np.argmin(np.sum(template**2, axis=1)))
    k = min(num_skeleton, v.shape[0])
    skeleton = np.asarray(farthest_point_sampling(local.astype(np.float32), k, start_index=start))
    found = automatic_regions(local, f, opening)
    for name, rule in (regions or {}).items():
        ids = select_region(rule, v, mesh.vertices, str(name))
        found[str(name)] = _order_across(ids, local) if str(name).startswith(("opening", "closed_end")) else ids
    return ClothMesh(
        vertices=local,
        faces=f.astype(np.int32),
        template=template,
        skeleton=skeleton.astype(np.int32),
        regions=found,
        family=family,
    )


# --------------------------------------------------------------------------------------------
# Rigid frames: aligned to the family's reference shape
# --------------------------------------------------------------------------------------------
ALIGN_CHOICES = ("reference", "principal", "none")
# Proper rotations that flip the signs of two principal axes (the ambiguity of a PCA frame).
_AXIS_FLIPS = tuple(np.diag(s) for s in ((1, 1, 1), (-1, -1, 1), (-1, 1, -1), (1, -1, -1)))


def euler_matrix(rotate_deg) -> np.ndarray:
    """``(3, 3)`` rotation by ``rotate_deg = [rx, ry, rz]`` [deg] about the fixed x, then y, then z axes."""
    rx, ry, rz = np.radians(np.asarray(rotate_deg, np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return z @ y @ x


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    d2 = ((a[:, None] - b[None]) ** 2).sum(-1)
    return float(np.sqrt(d2.min(1)).mean() + np.sqrt(d2.min(0)).mean())


#: Reference extents within this fraction of each other count as equal (see :func:`_reference_axes`).
_EXTENT_TIE = 0.05


def _reference_axes(points: np.ndarray) -> np.ndarray:
    """``(3, 3)`` the reference's principal axes as columns: its body axes (the procedural shapes are
    axis-aligned) ordered by extent, largest first. Extents within :data:`_EXTENT_TIE` of each other
    keep the body order, so a near-square reference (a book of equal height and width) does not
    hand the user's mesh an arbitrary in-plane angle, as its principal component analysis would."""
    extent = np.ptp(np.asarray(points, np.float64), axis=0)
    order = [0, 1, 2]
    for i in range(3):
        for j in range(2 - i):
            a, b = order[j], order[j + 1]
            if extent[b] > (1.0 + _EXTENT_TIE) * extent[a]:
                order[j], order[j + 1] = b, a
    return np.eye(3)[:, order]


def _normalised(points: np.ndarray) -> np.ndarray:
    """Points of a principal frame scaled per axis to the unit box (sizes differ within a family)."""
    lo, hi = points.min(0), points.max(0)
    return (points - 0.5 * (lo + hi)) / np.maximum(hi - lo, 1e-9)


def align_rigid_mesh(
    mesh: TriangleMesh,
    reference_points: np.ndarray | None = None,
    align: str = "reference",
    rotate_deg=(0.0, 0.0, 0.0),
    seed: int = 0,
) -> tuple[TriangleMesh, dict]:
    """The mesh moved into the body frame of its task's rigid family.

    ``align="reference"`` (with ``reference_points (M, 3)`` [m], surface samples of the family's
    procedural shape in its body frame): both principal frames are matched, and of the four proper
    sign flips of the principal axes the one whose per-axis normalised shape is nearest (Chamfer)
    to the reference is kept, so a racket modelled head along -x ends head along +x like the
    procedural one; the origin goes where the reference's origin sits in its bounding box (the
    grip). ``"principal"``: principal axes along x, y, z (largest first), centred. ``"none"``: the
    file's frame. ``rotate_deg`` ``[rx, ry, rz]`` [deg] is applied after the alignment (about the
    body's x, y, z; e.g. ``[0, 0, 180]`` turns a wrongly matched racket round).

    Returns ``(mesh in the body frame, info)``; ``info`` records the alignment and the Chamfer
    distance of each candidate flip (``reference`` mode).
    """
    if align not in ALIGN_CHOICES:
        raise MeshError(f"{mesh.source}: align must be one of {ALIGN_CHOICES}, got {align!r}")
    if align == "reference" and reference_points is None:
        align = "principal"
    v = mesh.vertices
    info: dict = {"align": align, "rotate_deg": [float(a) for a in rotate_deg]}
    if align == "none":
        rotation, origin = np.eye(3), np.zeros(3)
    else:
        centre, axes = principal_frame(v, mesh.faces)
        rotation, origin = axes.T, centre
        if align == "reference":
            ref = np.asarray(reference_points, np.float64)
            ref_centre, _ = principal_frame(ref)
            ref_axes = _reference_axes(ref)
            ref_local = (ref - ref_centre) @ ref_axes
            samples = (sample_surface(mesh, min(len(ref), 600), seed) - centre) @ axes
            scores = [_chamfer(_normalised(samples @ s), _normalised(ref_local)) for s in _AXIS_FLIPS]
            best = int(np.argmin(scores))
            # user principal frame -> flip -> reference principal frame -> reference body frame
            rotation = ref_axes @ _AXIS_FLIPS[best] @ axes.T
            local = (v - centre) @ axes @ _AXIS_FLIPS[best]
            ref_lo, ref_hi = ref_local.min(0), ref_local.max(0)
            lo, hi = local.min(0), local.max(0)
            # the reference's origin, in normalised box coordinates of its principal frame
            u = (-ref_centre @ ref_axes - ref_lo) / np.maximum(ref_hi - ref_lo, 1e-9)
            origin_local = lo + u * (hi - lo)
            origin = centre + axes @ _AXIS_FLIPS[best] @ origin_local
            info.update(flip=best, chamfer=[round(c, 5) for c in scores])
    rotation = euler_matrix(rotate_deg) @ rotation
    body = (v - origin) @ rotation.T
    return TriangleMesh(body, mesh.faces, mesh.source), info


# --------------------------------------------------------------------------------------------
# Mesh specs of a task config (``rigid_mesh`` / ``deformable_mesh``)
# --------------------------------------------------------------------------------------------
LOAD_OPTIONS = ("path", "units", "up_axis", "drop_degenerate")
RIGID_MESH_OPTIONS = LOAD_OPTIONS + ("num_surface_points", "num_boxes", "align", "rotate_deg")
DEFORMABLE_MESH_OPTIONS = LOAD_OPTIONS + ("target_particles", "num_skeleton", "regions")


def normalise_mesh_spec(spec, kind: str) -> dict | None:
    """A mesh spec as a dict (a bare path becomes ``{"path": path}``); None stays None."""
    if spec is None:
        return None
    if isinstance(spec, (str, bytes)) or hasattr(spec, "__fspath__"):
        return {"path": os.fspath(spec)}
    if not isinstance(spec, dict):
        raise MeshError(f"a {kind} mesh spec must be a path or a mapping with keys {_options(kind)}, got {spec!r}")
    return dict(spec)


def _options(kind: str) -> tuple[str, ...]:
    return RIGID_MESH_OPTIONS if kind == "rigid" else DEFORMABLE_MESH_OPTIONS


def _is_count(value, minimum: int) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= minimum


def check_mesh_spec(spec, kind: str, check_file: bool = True) -> dict | None:
    """Check a ``rigid_mesh`` / ``deformable_mesh`` spec without reading the mesh; returns it as a
    dict (None: no user mesh). Raises :class:`MeshError` naming the key: unknown keys, a missing
    path (or file, with ``check_file``), units, up axis, counts, alignment, region rules."""
    if kind not in ("rigid", "deformable"):
        raise ValueError(f"kind must be 'rigid' or 'deformable', got {kind!r}")
    spec = normalise_mesh_spec(spec, kind)
    if spec is None:
        return None
    known = _options(kind)
    unknown = sorted(set(spec) - set(known))
    if unknown:
        raise MeshError(f"unknown {kind} mesh option(s) {unknown}; known: {list(known)}")
    if "path" not in spec or not spec["path"]:
        raise MeshError(f"a {kind} mesh spec needs 'path'")
    path = os.fspath(spec["path"])
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MeshError(f"{path}: unsupported file type {suffix!r}; use one of {SUPPORTED_SUFFIXES}")
    if check_file and not os.path.isfile(path):
        raise MeshError(f"{path}: no such file")
    if spec.get("units", "m") not in UNIT_SCALE:
        raise MeshError(f"units must be one of {sorted(UNIT_SCALE)}, got {spec['units']!r}")
    if spec.get("up_axis", "z") not in UP_AXES:
        raise MeshError(f"up_axis must be one of {UP_AXES}, got {spec['up_axis']!r}")
    if not isinstance(spec.get("drop_degenerate", False), bool):
        raise MeshError(f"drop_degenerate must be true or false, got {spec['drop_degenerate']!r}")
    minimum = {"num_surface_points": 20, "num_boxes": 1, "target_particles": 16, "num_skeleton": 3}
    for key, low in minimum.items():
        if key in spec and not _is_count(spec[key], low):
            raise MeshError(f"{key} must be an integer >= {low}, got {spec[key]!r}")
    if spec.get("align", "reference") not in ALIGN_CHOICES:
        raise MeshError(f"align must be one of {ALIGN_CHOICES}, got {spec['align']!r}")
    if "rotate_deg" in spec:
        r = spec["rotate_deg"]
        if not (isinstance(r, (list, tuple)) and len(r) == 3 and all(np.isfinite(np.asarray(r, float)))):
            raise MeshError(f"rotate_deg must be 3 angles [rx, ry, rz] in degrees, got {r!r}")
    regions = spec.get("regions") or {}
    if not isinstance(regions, dict):
        raise MeshError(f"regions must map region names to rules, got {regions!r}")
    for name, rule in regions.items():
        if isinstance(rule, (list, tuple)):
            rule = {"ids": list(rule)}
        if not isinstance(rule, dict) or len(rule) != 1 or next(iter(rule)) not in REGION_RULE_KEYS:
            raise MeshError(
                f"regions.{name}: {rule!r} is not a region rule; use a list of vertex ids, {{'ids': [...]}} or "
                "{'box': [[x0, y0, z0], [x1, y1, z1]]}"
            )
    return spec
