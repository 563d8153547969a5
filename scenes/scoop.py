"""Scoop family (rigid tray with walls and a handle) and peanut piles (loose particles).

Scoop body frame: the tray floor's top surface is the z = 0 plane, the floor spans
``x in [0, length]`` (open front lip at ``x = length``) and ``y in [-width/2, width/2]``; side walls
at ``y = +-width/2`` and a back wall at ``x = 0`` rise to ``z = wall_height``; the handle runs from
the back wall towards -x and rises by ``handle_rise``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .primitives import rigid_from_primitives, sample_uniform

DEFAULT_RANGES = {
    "length": [0.11, 0.15],  # tray depth, back wall to lip [m]
    "width": [0.09, 0.12],  # [m]
    "wall_height": [0.025, 0.04],  # [m]
    "handle_length": [0.12, 0.18],  # [m]
    "handle_rise": [0.01, 0.04],  # [m]
}
PLATE_THICKNESS = 0.003  # [m] floor and walls
HANDLE_RADIUS = 0.008  # [m]
# Pile packing: lattice spacing as a multiple of the particle diameter (no initial overlap).
PILE_SPACING = 1.05
PILE_JITTER = 0.02  # [fraction of the radius]


@dataclasses.dataclass(frozen=True)
class ScoopParams:
    """Scoop shape [m]."""

    length: float = 0.13
    width: float = 0.105
    wall_height: float = 0.03
    handle_length: float = 0.15
    handle_rise: float = 0.025


def sample_scoop_params(rng: np.random.Generator, ranges: dict | None = None) -> ScoopParams:
    """Draw a scoop from the family (``ranges`` overrides :data:`DEFAULT_RANGES` per key)."""
    r = {**DEFAULT_RANGES, **(ranges or {})}
    return ScoopParams(**sample_uniform(rng, r, [f.name for f in dataclasses.fields(ScoopParams)]))


def scoop_primitives(p: ScoopParams) -> tuple[np.ndarray, np.ndarray]:
    """``(capsules (1, 7), boxes (4, 10))``: handle; floor, two side walls, back wall."""
    t, q = PLATE_THICKNESS, [0.0, 0.0, 0.0, 1.0]
    h = p.wall_height
    boxes = [
        [0.5 * p.length, 0.0, -0.5 * t, *q, 0.5 * p.length, 0.5 * p.width + t, 0.5 * t],
        [0.5 * p.length, -0.5 * p.width - 0.5 * t, 0.5 * h, *q, 0.5 * p.length, 0.5 * t, 0.5 * h],
        [0.5 * p.length, 0.5 * p.width + 0.5 * t, 0.5 * h, *q, 0.5 * p.length, 0.5 * t, 0.5 * h],
        [-0.5 * t, 0.0, 0.5 * h - 0.5 * t, *q, 0.5 * t, 0.5 * p.width + t, 0.5 * h + 0.5 * t],
    ]
    start = [-t, 0.0, 0.5 * h]
    end = [-t - p.handle_length, 0.0, 0.5 * h + p.handle_rise]
    capsules = [[*start, *end, HANDLE_RADIUS]]
    return np.asarray(capsules, np.float64), np.asarray(boxes, np.float64)


def make_scoop(p: ScoopParams, num_surface_points: int = 512, seed: int = 0):
    """The scoop as a :class:`~smdjax.sim.base.RigidSpec`."""
    capsules, boxes = scoop_primitives(p)
    return rigid_from_primitives(capsules, boxes, num_surface_points, seed)


def scoop_regions(p: ScoopParams, surface_points: np.ndarray) -> dict:
    """Named index sets of ``surface_points (N, 3)``: ``grasp`` (handle, outer half, nearest to
    its end first), ``handle``, ``tray`` (floor top inside the walls), ``rim`` (floor top within
    2 cm of the lip), ``walls``."""
    x, y, z = surface_points.T
    handle = np.flatnonzero(x < -PLATE_THICKNESS - 1e-6)
    end_x = -PLATE_THICKNESS - p.handle_length
    grasp = handle[x[handle] < end_x + 0.5 * p.handle_length]
    grasp = grasp[np.argsort(np.abs(x[grasp] - (end_x + 0.25 * p.handle_length)))]
    floor_top = (np.abs(z) < 1e-6) & (x >= 0) & (np.abs(y) <= 0.5 * p.width)
    regions = {
        "grasp": grasp,
        "handle": handle,
        "tray": np.flatnonzero(floor_top),
        "rim": np.flatnonzero(floor_top & (x > p.length - 0.02)),
        "walls": np.flatnonzero((z > 1e-6) & (x >= -PLATE_THICKNESS - 1e-6)),
    }
    return {k: v.astype(np.int32) for k, v in regions.items()}


def peanut_pile(
    rng: np.random.Generator,
    count: int,
    center: tuple[float, float],
    radius: float,
    ground_height: float = 0.0,
) -> np.ndarray:
    """Positions ``(count, 3)`` [m] of a compact, non-overlapping pile of spheres of ``radius``.

    Hexagonal layers (the second sits in the hollows of the first) with a random in-plane
    rotation and a small jitter, filled from the pile centre outwards; the lowest layer rests on
    ``ground_height``.
    """
    if count < 1:
        raise ValueError(f"peanut_pile: count must be >= 1, got {count}")
    d = 2.0 * radius * PILE_SPACING
    side = int(np.ceil(np.sqrt(count))) + 3
    i, j = np.meshgrid(np.arange(-side, side + 1), np.arange(-side, side + 1), indexing="ij")
    lattice = np.stack([d * (i + 0.5 * j), d * (np.sqrt(3.0) / 2.0) * j], -1).reshape(-1, 2)
    per_layer = max(1, int(np.ceil(0.7 * count)))
    layers = []
    dz = d * np.sqrt(2.0 / 3.0)
    for k, n in enumerate((per_layer, count - per_layer)):
        if n <= 0:
            continue
        shift = np.array([0.5 * d, d * np.sqrt(3.0) / 6.0]) * k
        pts = lattice + shift
        pts = pts[np.argsort(np.linalg.norm(pts, axis=1), kind="stable")[:n]]
        layers.append(np.concatenate([pts, np.full((n, 1), ground_height + radius + k * dz)], 1))
    pts = np.concatenate(layers)
    a = rng.uniform(0.0, 2.0 * np.pi)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    pts[:, :2] = pts[:, :2] @ rot.T + np.asarray(center)
    pts[:, :2] += rng.uniform(-1.0, 1.0, (count, 2)) * PILE_JITTER * radius
    return pts
