"""Helpers shared by the hanger, book and peanuts tasks (not a task; nothing registered here).

Pure numpy functions: config merging, stage loading, scripted trajectories (smooth pose paths,
grasp targets with hold weights), the deformable's frame by a rigid fit to its rest shape, user
mesh hooks, and the *layer test* the success checks use.

The layer test: the simulated cloth has no self-collision, so two layers that lie flat coincide.
"Between the layers" is therefore judged on surfaces, not on nearest particles: for each query
point, the height of the upper layer's triangle mesh directly above it (vertical ray, in the
deformable's frame) must not be below the point, and the lower layer's height below it must not
be above it (both with a tolerance).
"""

from __future__ import annotations

import copy
import json

import numpy as np

from .. import geometry_np
from ..scenes import data_path
from ..scenes.cloth import ClothMesh
from ..scenes.primitives import sample_uniform

# Trimmed rigid fit of a deformable's frame: share of worst-fitting points dropped, refits.
FIT_TRIM = 0.3
# Surface points of a user rigid mesh that form its "grasp" region.
GENERIC_GRASP_POINTS = 32
FIT_ITERATIONS = 2
# Triangles whose xy-projection is smaller than this [m^2] are skipped by the layer test.
_MIN_PROJECTED_AREA = 1e-10


def merge_config(base: dict, override: dict | None) -> dict:
    """Deep-merge ``override`` into a copy of ``base`` (nested dicts merge, other values replace)."""
    out = copy.deepcopy(base)
    for k, v in (override or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_config(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_stages(task: str) -> list:
    """The stage list of ``scenes/stages/<task>.json`` (empty if the file does not exist)."""
    path = data_path("stages", f"{task}.json")
    if not path.is_file():
        return []
    return list(json.loads(path.read_text()).get("stages", []))


def sample_ranges(rng: np.random.Generator, ranges: dict, keys) -> dict:
    """Draw each of ``keys`` uniformly from ``ranges[key] = [low, high]`` (or a fixed number)."""
    return sample_uniform(rng, ranges, keys)


def yaw_quat(yaw: float) -> np.ndarray:
    """xyzw quaternion of a rotation by ``yaw`` [rad] about world z."""
    return np.array([0.0, 0.0, np.sin(0.5 * yaw), np.cos(0.5 * yaw)])


# The numpy pose math lives in smdjax.geometry_np; these are the names the task modules use.
pose = geometry_np.pose_from
compose = geometry_np.pose_compose
inverse = geometry_np.pose_inverse
quat_mul = geometry_np.quat_multiply
quat_rotate_np = geometry_np.quat_rotate
quat_to_matrix_np = geometry_np.quat_to_matrix
matrix_to_quat_np = geometry_np.matrix_to_quat
transform_points_np = geometry_np.transform_points


def smoothstep(n: int) -> np.ndarray:
    """``(n + 1,)`` smooth ramp from 0 to 1 (zero velocity at both ends)."""
    s = np.linspace(0.0, 1.0, n + 1)
    return 0.5 - 0.5 * np.cos(np.pi * s)


def interpolate_poses(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """``(n + 1, 7)`` smooth path from pose ``a`` to ``b``: linear position, slerp rotation."""
    s = smoothstep(n)
    qa, qb = a[3:], b[3:] if np.dot(a[3:], b[3:]) >= 0 else -b[3:]
    angle = np.arccos(np.clip(np.dot(qa, qb), -1.0, 1.0))
    out = np.zeros((n + 1, 7))
    for k, t in enumerate(s):
        if angle < 1e-6:
            q = (1 - t) * qa + t * qb
        else:
            q = (np.sin((1 - t) * angle) * qa + np.sin(t * angle) * qb) / np.sin(angle)
        out[k] = pose((1 - t) * a[:3] + t * b[:3], q)
    return out


def pose_path(waypoints: list, frames: list) -> np.ndarray:
    """Concatenate smooth segments: ``waypoints`` ``K`` poses, ``frames`` ``K - 1`` segment lengths.

    Returns ``(sum(frames) + 1, 7)``.
    """
    parts = [np.asarray(waypoints[0], np.float64)[None]]
    for a, b, n in zip(waypoints[:-1], waypoints[1:], frames):
        parts.append(interpolate_poses(np.asarray(a, np.float64), np.asarray(b, np.float64), int(n))[1:])
    return np.concatenate(parts)


def grasp_schedule(rest: np.ndarray, keyframes: list) -> np.ndarray:
    """Grasp targets ``(F + 1, G, 4)`` from keyframes of offsets and hold weights.

    Args:
      rest: ``(G, 3)`` [m] initial positions of the grasped particles.
      keyframes: list of ``(frames, offset (G, 3) or (3,), weight (G,) or scalar)``: over
        ``frames`` frames the targets move smoothly from the previous keyframe's offset to
        ``offset`` (relative to ``rest``) and the weights switch to ``weight`` at the segment's
        start (weights are 0/1 holds; a released particle keeps its last target). The first
        keyframe with ``frames == 0`` sets the initial state.
    """
    g = rest.shape[0]
    offset = np.zeros((g, 3))
    weight = np.zeros(g)
    rows = []
    for k, (n, new_offset, new_weight) in enumerate(keyframes):
        new_offset = np.broadcast_to(np.asarray(new_offset, np.float64), (g, 3))
        new_weight = np.broadcast_to(np.asarray(new_weight, np.float64), (g,))
        if k == 0:
            offset, weight = new_offset.copy(), new_weight.copy()
            rows.append(np.concatenate([rest + offset, weight[:, None]], 1))
            continue
        s = smoothstep(int(n))[1:]
        for t in s:
            cur = (1 - t) * offset + t * new_offset
            rows.append(np.concatenate([rest + cur, new_weight[:, None]], 1))
        offset, weight = new_offset.copy(), new_weight.copy()
    return np.asarray(rows, np.float32)


def lift_targets(
    instance, num_frames: int, height: float, pull: float = 0.0, frame_quat: np.ndarray | None = None
) -> np.ndarray:
    """Grasp targets ``(num_frames + 1, G, 4)``: move the instance's grasped particles from their
    initial positions by ``height`` [m] up and ``pull`` [m] along -x of the object frame whose
    orientation is ``frame_quat (4,)`` (xyzw; None: world axes), smoothly, held throughout.

    The pipeline's auxiliary "grasp_lift" stages call this through ``Task.lift_targets``.
    """
    offset = np.array([-pull, 0.0, height])
    if frame_quat is not None:
        offset = quat_rotate_np(frame_quat, offset)
    rest = np.asarray(instance.scene.cloth.vertices, np.float64)[np.asarray(instance.scene.grasp_indices)]
    return grasp_schedule(rest, [(0, np.zeros(3), 1.0), (int(num_frames), offset, 1.0)])


def fit_frame(
    rest_local: np.ndarray, current: np.ndarray, trim: float = FIT_TRIM, iterations: int = FIT_ITERATIONS
) -> np.ndarray:
    """Pose ``(7,)`` that best maps ``rest_local (N, 3)`` (canonical frame) onto ``current (N, 3)``.

    Trimmed least-squares rigid fit (Kabsch): after each fit the ``trim`` share of points with the
    largest residuals (cloth lifted or folded by the robots) is dropped and the fit repeated, so the
    frame follows the part of the object that still lies as it rests.
    """
    a = np.asarray(rest_local, np.float64)
    b = np.asarray(current, np.float64)
    keep = np.arange(a.shape[0])
    r, t = geometry_np.kabsch(a, b)
    for _ in range(iterations):
        resid = np.linalg.norm(a @ r.T + t - b, axis=1)
        n_keep = max(3, int(round((1.0 - trim) * a.shape[0])))
        keep = np.argsort(resid, kind="stable")[:n_keep]
        r, t = geometry_np.kabsch(a[keep], b[keep])
    return pose(t, matrix_to_quat_np(r))


def layer_heights(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Heights of a triangle layer straight above and below each point (vertical rays).

    Args:
      points: ``(N, 3)`` query points; vertices: ``(V, 3)``; faces: ``(F, 3)`` of the layer (same frame).

    Returns:
      ``(above (N,), below (N,))`` [m]: the highest z of the layer over the point's xy (``-inf`` if
      the layer does not cover the point's xy), and the lowest (``+inf`` if not covered).
    """
    t = vertices[faces]  # (F, 3, 3)
    a, b, c = t[:, 0, :2], t[:, 1, :2], t[:, 2, :2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > _MIN_PROJECTED_AREA
    a, b, c, det, t = a[ok], b[ok], c[ok], det[ok], t[ok]
    p = points[:, None, :2]
    w1 = ((p[..., 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (p[..., 1] - a[:, 1])) / det
    w2 = ((b[:, 0] - a[:, 0]) * (p[..., 1] - a[:, 1]) - (p[..., 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
    w0 = 1.0 - w1 - w2
    inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
    z = w0 * t[:, 0, 2] + w1 * t[:, 1, 2] + w2 * t[:, 2, 2]
    above = np.where(inside, z, -np.inf).max(axis=1)
    below = np.where(inside, z, np.inf).min(axis=1)
    return above, below


def between_layers(
    points: np.ndarray,
    vertices: np.ndarray,
    upper_faces: np.ndarray,
    lower_faces: np.ndarray,
    tolerance: float,
) -> np.ndarray:
    """``(N,)`` bool: the upper layer lies over each point and the lower layer under it.

    Both with slack ``tolerance`` [m]; see :func:`layer_heights`.
    """
    up, _ = layer_heights(points, vertices, upper_faces)
    _, low = layer_heights(points, vertices, lower_faces)
    return (up >= points[:, 2] - tolerance) & (low <= points[:, 2] + tolerance)


def layer_faces(mesh: ClothMesh, layer_vertices: np.ndarray) -> np.ndarray:
    """Faces of ``mesh`` whose three vertices all belong to ``layer_vertices``."""
    member = np.zeros(mesh.num_vertices, bool)
    member[np.asarray(layer_vertices)] = True
    return mesh.faces[np.all(member[mesh.faces], axis=1)]


def angle_deg(u: np.ndarray, v: np.ndarray, unsigned: bool = False) -> float:
    """Angle [deg] between two vectors (``unsigned``: between the lines, in [0, 90])."""
    c = float(np.dot(u, v) / max(np.linalg.norm(u) * np.linalg.norm(v), 1e-12))
    if unsigned:
        c = abs(c)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rigid_points_world(instance, rigid_pose: np.ndarray) -> np.ndarray:
    """``(N, 3)`` surface points of the instance's rigid body at ``rigid_pose``."""
    return transform_points_np(np.asarray(rigid_pose, np.float64), instance.scene.rigid.surface_points)


def generic_rigid_regions(surface_points: np.ndarray, count: int = GENERIC_GRASP_POINTS) -> dict:
    """Regions of a user rigid body: ``grasp`` = the ``count`` surface points nearest its origin."""
    d = np.linalg.norm(np.asarray(surface_points), axis=1)
    return {"grasp": np.argsort(d, kind="stable")[:count].astype(np.int32)}


def require_regions(task: str, mesh: ClothMesh, names) -> None:
    """Raise a clear error if a (user) deformable lacks regions the task's demonstration needs,
    saying which were found and how to set the missing ones."""
    missing = [n for n in names if n not in mesh.regions or len(mesh.regions[n]) == 0]
    if missing:
        found = sorted(n for n, ids in mesh.regions.items() if len(ids))
        raise ValueError(
            f"{task}: the deformable mesh has no region(s) {missing} (found: {found}). On an open mesh "
            "the regions opening, opening_top, opening_bottom, closed_end, top, bottom, front and back are "
            "found automatically (the longest boundary loop is the opening); set the others in the task "
            f"config: task_config.deformable_mesh.regions.{missing[0]}=[vertex ids of the file] or "
            f"{{box: [[x0, y0, z0], [x1, y1, z1]]}} in metres (docs/tasks.md, 'User objects')"
        )


def user_meshes(cfg: dict, seed: int, reference_rigid=None):
    """User mesh hooks: ``(rigid RigidSpec | None, cloth ClothMesh | None)`` from ``cfg``.

    ``cfg["rigid_mesh"]`` / ``cfg["deformable_mesh"]``: ``None``, a path, or a dict with the keys of
    :data:`smdjax.meshes.RIGID_MESH_OPTIONS` / :data:`~smdjax.meshes.DEFORMABLE_MESH_OPTIONS`
    (unknown keys are rejected by name). ``reference_rigid``: the task's procedural rigid body of
    this instance (a :class:`~smdjax.sim.base.RigidSpec`); a user rigid mesh is registered to its
    surface points (``align``, default ``"reference"``; see :func:`smdjax.meshes.align_rigid_mesh`).
    """
    from .. import meshes

    def load(entry, kind):
        spec = meshes.check_mesh_spec(entry, kind)
        if spec is None:
            return None, {}
        options = {k: spec.pop(k) for k in meshes.LOAD_OPTIONS[1:] if k in spec}
        return meshes.load_mesh(spec.pop("path"), **options), spec

    rigid = cloth = None
    mesh, options = load(cfg.get("rigid_mesh"), "rigid")
    if mesh is not None:
        reference = None if reference_rigid is None else np.asarray(reference_rigid.surface_points)
        mesh, _ = meshes.align_rigid_mesh(
            mesh, reference, options.pop("align", "reference"), options.pop("rotate_deg", (0.0, 0.0, 0.0)), seed
        )
        rigid = meshes.rigid_from_mesh(mesh, recenter=False, seed=seed, **options)
    mesh, options = load(cfg.get("deformable_mesh"), "deformable")
    if mesh is not None:
        cloth = meshes.cloth_from_mesh(mesh, **options)
    return rigid, cloth
