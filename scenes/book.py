"""Book family: a box (rigid, kinematic) with sizes drawn from a range.

Body frame: the book lies flat, centred at the origin; x along its height (the *leading edge*, the
one that enters the backpack first, at ``x = -height/2``), y across its width (the spine at
``y = -width/2``), z through its thickness.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .primitives import rigid_from_primitives, sample_uniform

DEFAULT_RANGES = {
    "height": [0.18, 0.26],  # [m]
    "width": [0.13, 0.19],  # [m]
    "thickness": [0.012, 0.035],  # [m]
}
# Surface points within this distance [m] of a face form that face's region.
FACE_REGION_TOL = 1e-6


@dataclasses.dataclass(frozen=True)
class BookParams:
    """Book size [m]."""

    height: float = 0.22
    width: float = 0.16
    thickness: float = 0.025


def sample_book_params(rng: np.random.Generator, ranges: dict | None = None) -> BookParams:
    """Draw a book from the family (``ranges`` overrides :data:`DEFAULT_RANGES` per key)."""
    r = {**DEFAULT_RANGES, **(ranges or {})}
    return BookParams(**sample_uniform(rng, r, ["height", "width", "thickness"]))


def make_book(p: BookParams, num_surface_points: int = 512, seed: int = 0):
    """The book as a :class:`~smdjax.sim.base.RigidSpec` (one box, surface points, mesh)."""
    half = [0.5 * p.height, 0.5 * p.width, 0.5 * p.thickness]
    box = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, *half]])
    return rigid_from_primitives(np.zeros((0, 7)), box, num_surface_points, seed)


def book_regions(p: BookParams, surface_points: np.ndarray) -> dict:
    """Named index sets of ``surface_points (N, 3)``: ``spine``, ``leading_edge``,
    ``trailing_edge``, ``cover_top``, ``cover_bottom``; ``grasp`` = spine points near its middle,
    nearest first."""
    x, y, z = surface_points.T
    h, w, t = 0.5 * p.height, 0.5 * p.width, 0.5 * p.thickness
    spine = np.flatnonzero(np.abs(y + w) < FACE_REGION_TOL)
    grasp = spine[np.argsort(np.abs(x[spine]))]
    grasp = grasp[np.abs(x[grasp]) < 0.25 * p.height]
    regions = {
        "spine": spine,
        "grasp": grasp,
        "leading_edge": np.flatnonzero(np.abs(x + h) < FACE_REGION_TOL),
        "trailing_edge": np.flatnonzero(np.abs(x - h) < FACE_REGION_TOL),
        "cover_top": np.flatnonzero(np.abs(z - t) < FACE_REGION_TOL),
        "cover_bottom": np.flatnonzero(np.abs(z + t) < FACE_REGION_TOL),
    }
    return {k: v.astype(np.int32) for k, v in regions.items()}
