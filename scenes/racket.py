"""Procedural rackets (tennis, badminton, table tennis) as kinematic rigid bodies.

Body frame: origin at the middle of the handle (where robot B grips), +x along the racket towards
the head, +z normal to the string bed (the face), +y across the head. All sizes in metres.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from smdjax.sim.base import RigidSpec

# Segments used to approximate the head's elliptical frame with capsules.
HEAD_SEGMENTS = 16


@dataclasses.dataclass(frozen=True)
class RacketParams:
    """Racket dimensions [m]: head is an ellipse with semi-axes (head_length/2, head_width/2)."""

    subtype: str
    total_length: float
    head_length: float
    head_width: float
    frame_radius: float
    handle_length: float
    handle_radius: float
    throat_radius: float
    strung: bool = True  # table-tennis blades are solid

    @property
    def throat_length(self) -> float:
        return self.total_length - self.head_length - self.handle_length


SUBTYPES = {
    # Typical dimensions of each sub-type (mean values; the task config samples around them).
    "tennis": RacketParams("tennis", 0.685, 0.32, 0.25, 0.011, 0.20, 0.016, 0.010),
    "badminton": RacketParams("badminton", 0.665, 0.23, 0.20, 0.006, 0.20, 0.013, 0.004),
    "table_tennis": RacketParams("table_tennis", 0.26, 0.16, 0.15, 0.006, 0.10, 0.015, 0.010, strung=False),
}


def sample_racket(subtype: str, rng: np.random.Generator, scale_range: tuple[float, float]) -> RacketParams:
    """Draw a racket of ``subtype`` with its lengths scaled by a factor from ``scale_range``
    and its head aspect ratio perturbed by up to 8%."""
    if subtype not in SUBTYPES:
        raise ValueError(f"unknown racket subtype {subtype!r}; choose one of {sorted(SUBTYPES)}")
    base = SUBTYPES[subtype]
    s = rng.uniform(*scale_range)
    aspect = rng.uniform(0.92, 1.08)
    return dataclasses.replace(
        base,
        total_length=base.total_length * s,
        head_length=base.head_length * s * aspect,
        head_width=base.head_width * s / aspect,
        handle_length=base.handle_length * s,
    )


def _capsule_mesh(a, b, radius):
    import trimesh

    a, b = np.asarray(a, float), np.asarray(b, float)
    length = np.linalg.norm(b - a)
    mesh = trimesh.creation.capsule(height=max(length, 1e-6), radius=radius, count=[6, 6])
    # trimesh capsules run along z, centred on the origin
    z = np.array([0.0, 0.0, 1.0])
    d = (b - a) / max(length, 1e-9)
    v = np.cross(z, d)
    c = float(np.dot(z, d))
    if np.linalg.norm(v) < 1e-9:
        rot = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        rot = np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))
    tf = np.eye(4)
    tf[:3, :3] = rot
    tf[:3, 3] = 0.5 * (a + b)
    mesh.apply_transform(tf)
    return mesh


def make_racket(params: RacketParams, num_surface_points: int = 600, seed: int = 0) -> RigidSpec:
    """Collision capsules/boxes, surface samples and a render mesh of a racket (body frame above)."""
    import trimesh

    rng = np.random.default_rng(seed)
    a, b = 0.5 * params.head_length, 0.5 * params.head_width
    handle_end = 0.5 * params.handle_length
    head_start = handle_end + params.throat_length
    head_center = np.array([head_start + a, 0.0, 0.0])

    capsules = [[-handle_end, 0, 0, handle_end, 0, 0, params.handle_radius]]
    if params.subtype == "tennis":
        # open throat: two arms from the handle to the lower head
        for side in (-1.0, 1.0):
            ang = np.pi + side * 0.55
            pt = head_center + np.array([a * np.cos(ang), b * np.sin(ang), 0.0])
            capsules.append([handle_end, 0, 0, *pt, params.throat_radius])
    else:
        capsules.append([handle_end, 0, 0, head_start, 0, 0, params.throat_radius])
    angles = np.linspace(0.0, 2.0 * np.pi, HEAD_SEGMENTS + 1)
    ring = head_center + np.stack([a * np.cos(angles), b * np.sin(angles), np.zeros_like(angles)], axis=1)
    for i in range(HEAD_SEGMENTS):
        capsules.append([*ring[i], *ring[i + 1], params.frame_radius])
    capsules = np.asarray(capsules, np.float64)
    # string bed / blade: a thin box inscribed in the ellipse (covers its central 70%)
    bed_half = np.array([0.84 * a, 0.84 * b, 0.5 * (0.004 if params.strung else 0.012)])
    boxes = np.asarray([[*head_center, 0.0, 0.0, 0.0, 1.0, *bed_half]], np.float64)

    # surface samples: frame ring, string bed (ellipse disc), throat and handle
    n_ring = num_surface_points // 3
    t = rng.uniform(0, 2 * np.pi, n_ring)
    ring_pts = head_center + np.stack(
        [a * np.cos(t), b * np.sin(t), rng.uniform(-1, 1, n_ring) * params.frame_radius], 1
    )
    n_bed = num_surface_points // 3
    rr = np.sqrt(rng.uniform(0, 1, n_bed))
    tb = rng.uniform(0, 2 * np.pi, n_bed)
    bed_pts = head_center + np.stack([a * rr * np.cos(tb), b * rr * np.sin(tb), np.zeros(n_bed)], 1)
    n_rest = num_surface_points - n_ring - n_bed
    seg = capsules[: len(capsules) - HEAD_SEGMENTS]
    which = rng.integers(0, len(seg), n_rest)
    u = rng.uniform(0, 1, n_rest)[:, None]
    rest_pts = seg[which, :3] * (1 - u) + seg[which, 3:6] * u
    surface = np.concatenate([ring_pts, bed_pts, rest_pts])

    meshes = [_capsule_mesh(c[:3], c[3:6], c[6]) for c in capsules]
    bed = trimesh.creation.box(extents=2 * bed_half)
    bed.apply_translation(head_center)
    meshes.append(bed)
    mesh = trimesh.util.concatenate(meshes)
    return RigidSpec(
        capsules=capsules,
        boxes=boxes,
        surface_points=surface,
        mesh_vertices=np.asarray(mesh.vertices),
        mesh_faces=np.asarray(mesh.faces, np.int32),
    )


def racket_axis_points(params: RacketParams) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame points of the handle end and the head tip (the racket's long axis) [m]."""
    tip = 0.5 * params.handle_length + params.throat_length + params.head_length
    return np.array([-0.5 * params.handle_length, 0.0, 0.0]), np.array([tip, 0.0, 0.0])
