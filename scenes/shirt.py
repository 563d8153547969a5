"""Shirt family: a T-shirt of two cloth layers stitched at the shoulders and sides.

The shirt lies flat in its canonical frame: x runs from the hem (x = 0) to the shoulders
(x = length), y across the body (``|y| <= body_width/2``; the sleeves extend to
``|y| <= body_width/2 + sleeve_length`` for ``x >= length - sleeve_width``). "Left" is -y. The
back layer lies at z = 0, the front layer ``layer_gap`` above it. Both layers share the vertices
of the seams (shoulders, sides, sleeve top and bottom edges); the hem (x = 0), the collar
(``x = length, |y| < neck_width/2``) and the sleeve ends stay open.

Template coordinates (shared by the family): ``u = x / length``; ``v`` maps the left sleeve to
``[0, 0.25]``, the body to ``[0.25, 0.75]`` and the right sleeve to ``[0.75, 1]``; ``w`` = 0 back,
1 front. The skeleton is a fixed list of template points per layer (body grid plus sleeves),
each snapped to the nearest vertex of that layer; two of them lie on the collar opening.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .cloth import ClothMesh
from .primitives import sample_uniform

DEFAULT_RANGES = {
    "length": [0.50, 0.62],  # hem to shoulder [m]
    "body_width": [0.40, 0.50],  # [m]
    "sleeve_length": [0.10, 0.16],  # [m]
    "sleeve_width": [0.14, 0.18],  # [m] (along x)
    "neck_width": [0.14, 0.18],  # collar opening [m]
}
DEFAULT_LAYER_GAP = 0.006  # [m]
# Skeleton template points per layer: a (u, v) grid on the body plus two points per sleeve.
SKELETON_BODY_U = (0.1, 0.3, 0.5, 0.7, 0.9)
SKELETON_BODY_V = (0.3, 0.4, 0.5, 0.6, 0.7)
# Two skeleton points per layer on the collar opening, at v = 0.5 -+ this (inside every neck width).
SKELETON_COLLAR_DV = 0.05
# Collar regions: front-layer vertices within this distance [m] of the collar opening.
COLLAR_DEPTH = 0.035


@dataclasses.dataclass(frozen=True)
class ShirtParams:
    """Shirt shape [m]; see :data:`DEFAULT_RANGES`."""

    length: float = 0.56
    body_width: float = 0.45
    sleeve_length: float = 0.13
    sleeve_width: float = 0.16
    neck_width: float = 0.16


def sample_shirt_params(rng: np.random.Generator, ranges: dict | None = None) -> ShirtParams:
    """Draw a shirt from the family (``ranges`` overrides :data:`DEFAULT_RANGES` per key)."""
    r = {**DEFAULT_RANGES, **(ranges or {})}
    return ShirtParams(**sample_uniform(rng, r, [f.name for f in dataclasses.fields(ShirtParams)]))


def _template_v(y: np.ndarray, p: ShirtParams) -> np.ndarray:
    half = 0.5 * p.body_width
    body = 0.25 + 0.5 * (y + half) / p.body_width
    left = 0.25 * (y + half + p.sleeve_length) / p.sleeve_length
    right = 0.75 + 0.25 * (y - half) / p.sleeve_length
    return np.where(y < -half, left, np.where(y > half, right, body))


def make_shirt(p: ShirtParams, spacing: float = 0.03, layer_gap: float = DEFAULT_LAYER_GAP) -> ClothMesh:
    """A two-layer T-shirt mesh with grid ``spacing`` [m] (approximately; the grid fits the outline).

    Regions (vertex indices): ``collar_left`` / ``collar_right`` (front-layer vertices within
    :data:`COLLAR_DEPTH` of the collar opening, y < 0 / y > 0, nearest to the opening centre of
    each half first), ``collar`` (both halves), ``collar_back``, ``hem`` / ``hem_back`` (open hem
    edge of the front / back layer), ``sleeve_left`` / ``sleeve_right`` (open sleeve ends, both
    layers), ``shoulder_left`` / ``shoulder_right`` (stitched shoulder seam), ``left_side`` /
    ``right_side`` (all vertices with y < 0 / y > 0), ``front`` / ``back`` (layers), ``seams``.
    """
    half = 0.5 * p.body_width
    span = half + p.sleeve_length
    # Grid lines: the outline's corners must be grid nodes.
    y_knots = [-span, -half, -0.5 * p.neck_width, 0.5 * p.neck_width, half, span]
    x_knots = [0.0, p.length - p.sleeve_width, p.length]
    ys = _lines(y_knots, spacing)
    xs = _lines(x_knots, spacing)
    nx, ny = xs.size, ys.size
    xc, yc = 0.5 * (xs[1:] + xs[:-1]), 0.5 * (ys[1:] + ys[:-1])
    body = np.abs(yc)[None, :] < half
    sleeve = (xc[:, None] > p.length - p.sleeve_width) & (np.abs(yc)[None, :] < span)
    inside = body | sleeve  # (nx-1, ny-1) cells
    node_in = np.zeros((nx, ny), bool)
    for di in (0, 1):
        for dj in (0, 1):
            node_in[di : nx - 1 + di, dj : ny - 1 + dj] |= inside
    # Boundary edges and their type. An edge is open (hem, collar, sleeve end) or a seam.
    seam_node = np.zeros((nx, ny), bool)
    pad = np.pad(inside, 1)
    for i in range(nx):  # edges along y at x = xs[i], between nodes (i, j) and (i, j+1)
        for j in range(ny - 1):
            if pad[i, j + 1] != pad[i + 1, j + 1]:
                ym = yc[j]
                opening = i == 0 or (i == nx - 1 and abs(ym) < 0.5 * p.neck_width)
                if not opening:
                    seam_node[i, j] = seam_node[i, j + 1] = True
    for j in range(ny):  # edges along x at y = ys[j], between nodes (i, j) and (i+1, j)
        for i in range(nx - 1):
            if pad[i + 1, j] != pad[i + 1, j + 1]:
                opening = j in (0, ny - 1)  # sleeve ends
                if not opening:
                    seam_node[i, j] = seam_node[i + 1, j] = True
    verts, tmpl = [], []
    back = np.full((nx, ny), -1, np.int32)
    front = np.full((nx, ny), -1, np.int32)
    for layer, index, z in ((0, back, 0.0), (1, front, layer_gap)):
        for i in range(nx):
            for j in range(ny):
                if not node_in[i, j]:
                    continue
                if layer == 1 and seam_node[i, j]:
                    index[i, j] = back[i, j]
                    continue
                index[i, j] = len(verts)
                verts.append((xs[i], ys[j], z))
                tmpl.append((xs[i] / p.length, float(_template_v(np.array(ys[j]), p)), float(layer)))
    faces = []
    for index, flip in ((back, True), (front, False)):
        for i in range(nx - 1):
            for j in range(ny - 1):
                if not inside[i, j]:
                    continue
                a, b, c, d = index[i, j], index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]
                tris = [(a, b, c), (a, c, d)] if (i + j) % 2 == 0 else [(a, b, d), (b, c, d)]
                faces += [t[::-1] for t in tris] if flip else tris
    verts = np.asarray(verts, np.float64)
    tmpl = np.asarray(tmpl, np.float64)
    faces = np.asarray(faces, np.int32)

    front_only = np.unique(front[node_in & ~seam_node])
    back_all = np.unique(back[node_in])
    x, y = verts[:, 0], verts[:, 1]
    collar_zone = np.flatnonzero((x > p.length - COLLAR_DEPTH - 1e-9) & (np.abs(y) < 0.5 * p.neck_width + 1e-9))
    collar_front = np.intersect1d(collar_zone, front_only)

    def order_from(idx, centre):
        return idx[np.argsort(np.linalg.norm(verts[idx, :2] - centre, axis=1), kind="stable")]

    quarter = 0.25 * p.neck_width
    regions = {
        "collar_left": order_from(collar_front[y[collar_front] < 0], (p.length, -quarter)),
        "collar_right": order_from(collar_front[y[collar_front] > 0], (p.length, quarter)),
        "collar": collar_front,
        "collar_back": np.intersect1d(collar_zone, np.setdiff1d(back_all, front_only)),
        "hem": front[0, node_in[0] & ~seam_node[0]],
        "hem_back": back[0, node_in[0] & ~seam_node[0]],
        "sleeve_left": np.unique(np.concatenate([back[node_in[:, 0], 0], front[node_in[:, 0], 0]])),
        "sleeve_right": np.unique(np.concatenate([back[node_in[:, -1], -1], front[node_in[:, -1], -1]])),
        "shoulder_left": back[-1, seam_node[-1] & (ys < 0)],
        "shoulder_right": back[-1, seam_node[-1] & (ys > 0)],
        "left_side": np.flatnonzero(y < 0),
        "right_side": np.flatnonzero(y > 0),
        "front": np.unique(front[node_in]),
        "back": back_all,
        "seams": np.unique(back[seam_node]),
    }
    regions = {k: np.asarray(v, np.int32) for k, v in regions.items()}
    skeleton = _skeleton(tmpl, back_all, np.unique(front[node_in]))
    return ClothMesh(verts, faces, tmpl, skeleton, regions, "shirt")


def _lines(knots, spacing: float) -> np.ndarray:
    """Grid coordinates through every knot, each interval split into near-``spacing`` steps."""
    out = [knots[0]]
    for a, b in zip(knots[:-1], knots[1:]):
        n = max(1, int(round((b - a) / spacing)))
        out += list(np.linspace(a, b, n + 1)[1:])
    return np.asarray(out)


def _skeleton(tmpl: np.ndarray, back: np.ndarray, front: np.ndarray) -> np.ndarray:
    """Template-ordered skeleton vertices: per layer (back first) the body grid then sleeves."""
    targets = [(u, v) for u in SKELETON_BODY_U for v in SKELETON_BODY_V]
    targets += [(0.9, 0.05), (0.9, 0.18), (0.9, 0.82), (0.9, 0.95)]
    targets += [(1.0, 0.5 - SKELETON_COLLAR_DV), (1.0, 0.5 + SKELETON_COLLAR_DV)]  # collar left / right
    targets = np.asarray(targets)
    out, chosen = [], set()
    for layer in (back, front):
        for t in targets:
            d = np.linalg.norm(tmpl[layer, :2] - t, axis=1)
            for k in np.argsort(d, kind="stable"):
                if int(layer[k]) not in chosen:
                    chosen.add(int(layer[k]))
                    out.append(int(layer[k]))
                    break
    return np.asarray(out, np.int32)
