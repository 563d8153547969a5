"""Rigid bodies from collision primitives: capsules and boxes -> :class:`~smdjax.sim.base.RigidSpec`.

The procedural rigid families (hanger, book, scoop) are unions of capsules and oriented boxes. This
module builds the camera mesh of such a union (one closed triangle mesh per primitive,
concatenated) and samples its *outer* surface: area-sampled points of each primitive that lie
inside another primitive are discarded, so keypoints and observations see the union's skin only.
Pure numpy; body frame; metres.
"""

from __future__ import annotations

import numpy as np

from smdjax.geometry_np import quat_from_axis_angle as quat_about  # noqa: F401  (task modules' name)
from smdjax.geometry_np import quat_multiply as quat_mul  # noqa: F401  (task modules' name)
from smdjax.geometry_np import quat_rotate as quat_rotate_np
from smdjax.geometry_np import transform_points as transform_points_np  # noqa: F401  (task modules' name)
from smdjax.sim.base import RigidSpec

# Tessellation of a capsule's cross-section and of its hemispheres (camera mesh only).
CAPSULE_SEGMENTS = 12
CAPSULE_RINGS = 3
# Points closer than this inside another primitive [m] count as interior.
INTERIOR_MARGIN = 1e-6


def box_mesh(center, quat, half) -> tuple[np.ndarray, np.ndarray]:
    """Closed box mesh (8 vertices, 12 outward triangles) of an oriented box [m]."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
        np.int32,
    )  # fmt: skip
    v = quat_rotate_np(quat, corners * np.asarray(half)) + np.asarray(center)
    return v, faces


def capsule_mesh(a, b, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed capsule mesh around segment ``a -> b`` [m] with ``radius`` [m]."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    axis = b - a
    length = np.linalg.norm(axis)
    z = axis / length if length > 1e-12 else np.array([0.0, 0.0, 1.0])
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    seg, rings = CAPSULE_SEGMENTS, CAPSULE_RINGS
    phi = 2.0 * np.pi * np.arange(seg) / seg
    circle = np.cos(phi)[:, None] * x + np.sin(phi)[:, None] * y  # (seg, 3)
    verts = [a - radius * z]  # bottom pole
    # bottom hemisphere rings (from pole to equator), then top hemisphere rings
    for k in range(1, rings + 1):
        th = 0.5 * np.pi * k / rings
        verts += list(a - radius * np.cos(th) * z + radius * np.sin(th) * circle)
    for k in range(rings, 0, -1):
        th = 0.5 * np.pi * k / rings
        verts += list(b + radius * np.cos(th) * z + radius * np.sin(th) * circle)
    verts.append(b + radius * z)
    verts = np.asarray(verts)
    n_ring = 2 * rings
    faces = []
    for j in range(seg):  # bottom cap fan
        faces.append((0, 1 + (j + 1) % seg, 1 + j))
    for r in range(n_ring - 1):
        o0, o1 = 1 + r * seg, 1 + (r + 1) * seg
        for j in range(seg):
            j1 = (j + 1) % seg
            faces += [(o0 + j, o0 + j1, o1 + j1), (o0 + j, o1 + j1, o1 + j)]
    top = verts.shape[0] - 1
    o = 1 + (n_ring - 1) * seg
    for j in range(seg):
        faces.append((top, o + j, o + (j + 1) % seg))
    return verts, np.asarray(faces, np.int32)


def _inside_capsule(points, cap, margin) -> np.ndarray:
    a, b, r = cap[:3], cap[3:6], cap[6]
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(ab @ ab, 1e-18), 0.0, 1.0)
    d = np.linalg.norm(points - (a + t[:, None] * ab), axis=1)
    return d < r - margin


def _inside_box(points, box, margin) -> np.ndarray:
    c, q, h = box[:3], box[3:7], box[7:10]
    qc = q * np.array([-1.0, -1.0, -1.0, 1.0])
    local = quat_rotate_np(qc, points - c)
    return np.all(np.abs(local) < h - margin, axis=1)


def _sample_mesh(vertices, faces, count, rng) -> np.ndarray:
    t = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    idx = rng.choice(area.size, size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, t[idx]), idx


def rigid_from_primitives(
    capsules: np.ndarray, boxes: np.ndarray, num_surface_points: int = 512, seed: int = 0
) -> RigidSpec:
    """A :class:`RigidSpec` of a union of capsules ``(C, 7)`` and boxes ``(K, 10)`` (body frame).

    The camera mesh concatenates one closed mesh per primitive. ``num_surface_points`` surface
    points are drawn by area over the union's outer surface (seeded, deterministic).
    """
    capsules = np.asarray(capsules, np.float64).reshape(-1, 7)
    boxes = np.asarray(boxes, np.float64).reshape(-1, 10)
    parts = [capsule_mesh(c[:3], c[3:6], c[6]) for c in capsules]
    parts += [box_mesh(b[:3], b[3:7], b[7:10]) for b in boxes]
    if not parts:
        raise ValueError("rigid_from_primitives: need at least one capsule or box")
    verts, faces, owner, offset = [], [], [], 0
    for k, (v, f) in enumerate(parts):
        verts.append(v)
        faces.append(f + offset)
        owner.append(np.full(f.shape[0], k))
        offset += v.shape[0]
    verts = np.concatenate(verts)
    faces = np.concatenate(faces).astype(np.int32)
    owner = np.concatenate(owner)
    rng = np.random.default_rng(seed)
    out = np.zeros((0, 3))
    for _ in range(50):  # rejection of interior samples; a few rounds suffice for any real body
        cand, face = _sample_mesh(verts, faces, 2 * num_surface_points, rng)
        prim = owner[face]
        for k, c in enumerate(capsules):  # onto the exact capsule (the mesh is inscribed)
            sel = prim == k
            a, ab = c[:3], c[3:6] - c[:3]
            t = np.clip(((cand[sel] - a) @ ab) / max(ab @ ab, 1e-18), 0.0, 1.0)
            axis_pt = a + t[:, None] * ab
            d = cand[sel] - axis_pt
            cand[sel] = axis_pt + c[6] * d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        inside = np.zeros(cand.shape[0], bool)
        for k, c in enumerate(capsules):
            inside |= _inside_capsule(cand, c, INTERIOR_MARGIN) & (prim != k)
        for k, b in enumerate(boxes):
            inside |= _inside_box(cand, b, INTERIOR_MARGIN) & (prim != k + len(capsules))
        out = np.concatenate([out, cand[~inside]])
        if out.shape[0] >= num_surface_points:
            break
    if out.shape[0] < num_surface_points:
        raise ValueError("rigid_from_primitives: the primitives' union has (almost) no outer surface")
    return RigidSpec(
        capsules=capsules,
        boxes=boxes,
        surface_points=out[:num_surface_points],
        mesh_vertices=verts,
        mesh_faces=faces,
    )


def sample_uniform(rng: np.random.Generator, ranges: dict, keys) -> dict:
    """Draw each ``key`` uniformly from ``ranges[key] = [low, high]`` (or a fixed number)."""
    out = {}
    for k in keys:
        r = ranges[k]
        if isinstance(r, (int, float)):
            out[k] = float(r)
        else:
            lo, hi = float(r[0]), float(r[1])
            if hi < lo:
                raise ValueError(f"range {k!r}: high {hi} < low {lo}")
            out[k] = float(rng.uniform(lo, hi))
    return out
