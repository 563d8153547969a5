"""Backpack family: a pocket with depth (front, back and gusset panels), open on top.

The backpack lies flat in its canonical frame: the back panel on z = 0 spans
``x in [0, height]`` (bottom at x = 0, the opening at x = height) and ``|y| <= width/2``; the front
panel is the same rectangle at ``z = depth``; the gusset (a strip of width ``depth``) joins them
along the bottom (x = 0) and both sides (y = +-width/2). The top (x = height) stays open.
Panels share their edge vertices (one connected, consistently outward-wound surface).

Template coordinates: ``(x / height, y / width + 1/2, z / depth)``, so ``w`` = 0 on the back
panel and 1 on the front. The skeleton is a 6 x 4 grid on the back and on the front panel (back
first, ordered by u then v; its last row lies on the opening, so the opening regions hold skeleton
points) plus 4 points along the bottom gusset.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .cloth import ClothMesh, grid_faces
from .primitives import sample_uniform

DEFAULT_RANGES = {
    "height": [0.34, 0.44],  # bottom to opening [m]
    "width": [0.28, 0.36],  # [m]
    "depth": [0.025, 0.05],  # gusset width [m]
}
SKELETON_U = (0.1, 0.28, 0.46, 0.64, 0.82, 1.0)  # the last row lies on the opening
SKELETON_V = (0.15, 0.38, 0.62, 0.85)
# Vertex positions are merged across panels when closer than this [m].
MERGE_TOL = 1e-9


@dataclasses.dataclass(frozen=True)
class BackpackParams:
    """Backpack size [m]; see :data:`DEFAULT_RANGES`."""

    height: float = 0.40
    width: float = 0.32
    depth: float = 0.04


def sample_backpack_params(rng: np.random.Generator, ranges: dict | None = None) -> BackpackParams:
    """Draw a backpack from the family (``ranges`` overrides :data:`DEFAULT_RANGES` per key)."""
    r = {**DEFAULT_RANGES, **(ranges or {})}
    return BackpackParams(**sample_uniform(rng, r, ["height", "width", "depth"]))


def make_backpack(p: BackpackParams, spacing: float = 0.03) -> ClothMesh:
    """The backpack mesh with grid ``spacing`` [m] (at least one cell across the gusset).

    Regions: ``opening_front`` / ``opening_back`` (vertices on the open edge of the front / back
    panel, excluding the corners where the gusset joins, ordered -y to +y), ``opening_top`` /
    ``opening_bottom`` (aliases of front / back, the names the bag family uses: the front panel is
    the upper layer when lying flat), ``front``, ``back``, ``gusset`` (vertices of the gusset strip,
    its seams with front and back included), ``closed_end`` (the bottom gusset), ``opening`` (whole rim).
    """
    nx = max(2, int(round(p.height / spacing)))
    ny = max(2, int(round(p.width / spacing)))
    nz = max(1, int(round(p.depth / spacing)))
    xs = np.linspace(0.0, p.height, nx + 1)
    ys = np.linspace(-0.5 * p.width, 0.5 * p.width, ny + 1)
    zs = np.linspace(0.0, p.depth, nz + 1)
    verts: list = []
    key_to_index: dict = {}

    def vid(x, y, z):
        key = (round(x / MERGE_TOL), round(y / MERGE_TOL), round(z / MERGE_TOL))
        if key not in key_to_index:
            key_to_index[key] = len(verts)
            verts.append((x, y, z))
        return key_to_index[key]

    back = np.array([[vid(x, y, 0.0) for y in ys] for x in xs])
    front = np.array([[vid(x, y, p.depth) for y in ys] for x in xs])
    bottom = np.array([[vid(0.0, y, z) for z in zs] for y in ys])
    left = np.array([[vid(x, -0.5 * p.width, z) for z in zs] for x in xs])
    right = np.array([[vid(x, 0.5 * p.width, z) for z in zs] for x in xs])
    # (index grid, flip) so that every face normal points out of the pocket.
    panels = [(back, True), (front, False), (bottom, True), (left, False), (right, True)]
    faces = []
    for grid, flip in panels:
        f = grid_faces(grid)
        faces.append(f[:, ::-1] if flip else f)
    verts = np.asarray(verts, np.float64)
    faces = np.concatenate(faces).astype(np.int32)
    tmpl = np.stack([verts[:, 0] / p.height, verts[:, 1] / p.width + 0.5, verts[:, 2] / p.depth], 1)

    interior_y = slice(1, ny)
    gusset = np.unique(np.concatenate([bottom.ravel(), left.ravel(), right.ravel()]))
    rim = np.unique(np.concatenate([back[-1], front[-1], left[-1], right[-1]]))
    regions = {
        "opening_front": front[-1, interior_y].copy(),
        "opening_back": back[-1, interior_y].copy(),
        "front": np.unique(front),
        "back": np.unique(back),
        "gusset": gusset,
        "closed_end": np.unique(bottom),
        "opening": rim,
    }
    regions["opening_top"] = regions["opening_front"]
    regions["opening_bottom"] = regions["opening_back"]
    regions = {k: np.asarray(v, np.int32) for k, v in regions.items()}

    def nearest(grid, u, v):
        g = grid.ravel()
        return int(g[np.argmin(np.sum((tmpl[g, :2] - (u, v)) ** 2, axis=1))])

    skeleton = [nearest(layer, u, v) for layer in (back, front) for u in SKELETON_U for v in SKELETON_V]
    skeleton += [int(bottom[k, nz // 2]) for k in np.round(np.linspace(1, ny - 1, 4)).astype(int)]
    return ClothMesh(verts, faces, tmpl, np.asarray(skeleton, np.int32), regions, "backpack")
