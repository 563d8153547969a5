"""C_dense^r: keypoints of a rigid tool moved to a new shape of its family by scaled ICP.

The robot knows its own tool's pose, so both clouds are the tool's observed points expressed in
its body frame (possibly accumulated over a few views), and the body frames of one family agree
(the racket's handle along the same axis, the hanger's hook up, ...). A new shape of the family
differs mainly by its proportions, so the map from the demonstration's tool to today's is taken
as ``y = R diag(s) x + t``: per-axis scale ``s``, a rotation ``R`` (identity unless
``rotate``) and a translation ``t``, taken from the clouds' robust boxes (2-98% percentiles per
body axis). With ``refine`` it is refined by trimmed iterative closest points in both directions
(each cloud may be partial), kept only if it lowers the trimmed symmetric residual. The box map is
the default: on the development seed (500) the refinement lowered the scoop's keypoints within 5%
of the diagonal from 1.00 to 0.47 (and the racket's from 1.00 to 0.97) while lowering the
residual: a thin shell slides along itself. Each keypoint is mapped by it; its confidence is the
share of the source points around it (within ``support`` x the source diagonal) that land on the target cloud (within
``tolerance`` x the target diagonal): a keypoint on a part that does not fit, or was not seen, gets
a low confidence.

With ``axis_warp`` the box map is followed by a monotonic piecewise-linear warp of the longest body
axis (:func:`fit_axis_warp`): a tool made of parts whose lengths change independently (a scoop's
handle and bowl, a racket's handle and head) is not a per-axis scaling of another, and one knot
lets the two parts scale differently. The knot sits where the source's cross-section profile (the
widths across the other two axes along the long one) changes most, a part boundary; its place on
the target is where the two profiles agree best.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class RigidTransfer:
    """Rigid keypoints on a new tool shape (body frame).

    Attributes:
      positions: ``(K, 3)`` [m] keypoints in the target's body frame.
      confidence: ``(K,)`` in ``[0, 1]``: share of the source points near the keypoint that the
        fitted map puts on the target cloud.
      fitness: share of target points within the tolerance of a mapped source point.
      residual_m: RMS distance [m] of the kept (trimmed) closest-point pairs.
      scale: ``(3,)`` per-axis scale; rotation: ``(3, 3)``; translation: ``(3,)`` [m].
    """

    positions: np.ndarray
    confidence: np.ndarray
    fitness: float
    residual_m: float
    scale: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray


def _nearest(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index into ``b`` and distance of the nearest ``b`` point of every ``a`` point."""
    d2 = np.sum(a * a, 1)[:, None] + np.sum(b * b, 1)[None, :] - 2.0 * a @ b.T
    idx = np.argmin(d2, axis=1)
    return idx, np.sqrt(np.maximum(d2[np.arange(a.shape[0]), idx], 0.0))


def _robust_box(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.percentile(x, 2, axis=0), np.percentile(x, 98, axis=0)
    return 0.5 * (lo + hi), np.maximum(hi - lo, 1e-6)


def _fit(src, dst, scale, rotate: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares ``R, s, t`` of ``dst ~ R diag(s) src + t``: rotation by Kabsch at fixed scale
    (identity unless ``rotate``), then the per-axis scale and the translation at fixed rotation."""
    rot = np.eye(3)
    my = dst.mean(0)
    if rotate:
        xs = src * scale
        u, _, vt = np.linalg.svd((xs - xs.mean(0)).T @ (dst - my))
        d = np.sign(np.linalg.det(vt.T @ u.T))
        rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    local = (dst - my) @ rot  # dst in the source's axes
    c = src - src.mean(0)
    scale = np.clip(np.sum(c * local, 0) / np.maximum(np.sum(c * c, 0), 1e-12), 0.25, 4.0)
    t = my - rot @ (scale * src.mean(0))
    return rot, scale, t


#: Bins of the cross-section profile along the long axis, and the grid of the knot's target
#: position (normalised positions along the target's robust box).
PROFILE_BINS = 30
WARP_KNOTS = np.linspace(0.05, 0.95, 91)


def _profile(points: np.ndarray, axis: int, lo: float, length: float) -> np.ndarray | None:
    """``(PROFILE_BINS, 2)`` [m] widths (5-95% percentiles) across the other two axes in bins of
    ``axis`` over ``[lo, lo + length]``; empty bins interpolated; ``None`` with fewer than 2 filled."""
    others = [a for a in range(3) if a != axis]
    b = np.clip(((points[:, axis] - lo) / length * PROFILE_BINS).astype(int), 0, PROFILE_BINS - 1)
    widths = np.zeros((PROFILE_BINS, 2))
    filled = np.zeros(PROFILE_BINS, bool)
    for i in range(PROFILE_BINS):
        sel = points[b == i][:, others]
        if sel.shape[0] >= 3:
            widths[i] = np.percentile(sel, 95, axis=0) - np.percentile(sel, 5, axis=0)
            filled[i] = True
    if filled.sum() < 2:
        return None
    idx = np.arange(PROFILE_BINS)
    return np.stack([np.interp(idx, idx[filled], widths[filled, j]) for j in range(2)], axis=1)


def _warp(u: np.ndarray, knot_u: float, knot_v: float) -> np.ndarray:
    """The piecewise-linear map of normalised positions through ``(0,0), (knot_u, knot_v), (1,1)``,
    extended linearly beyond both ends."""
    return np.where(u < knot_u, u * knot_v / knot_u, knot_v + (u - knot_u) * (1.0 - knot_v) / (1.0 - knot_u))


def fit_axis_warp(moved_source: np.ndarray, target: np.ndarray) -> tuple[int, float, float, float, float]:
    """The one-knot warp of the longest axis of ``target``'s robust box that best aligns the
    cross-section profiles of ``moved_source (N, 3)`` (the source after the box map) and ``target
    (M, 3)`` [m]. The knot sits where the source's profile changes most (between 10% and 90% of the
    length: the boundary of two parts; inside a part of constant section the knot's place would
    not be determined by the profiles); its target position is the one of :data:`WARP_KNOTS` with the
    least mean distance of the two profiles over the bins (the identity wins ties).

    Returns ``(axis, lo [m], length [m], knot_u, knot_v)``: a point's coordinate ``x`` on ``axis`` maps
    to ``lo + length * _warp((x - lo) / length, knot_u, knot_v)``; ``knot_u == knot_v`` (the identity)
    when a profile cannot be taken.
    """
    centre, extent = _robust_box(target)
    axis = int(np.argmax(extent))
    lo, length = float(centre[axis] - extent[axis] / 2), float(extent[axis])
    fs, ft = _profile(moved_source, axis, lo, length), _profile(target, axis, lo, length)
    if fs is None or ft is None:
        return axis, lo, length, 0.5, 0.5
    u = (np.arange(PROFILE_BINS) + 0.5) / PROFILE_BINS
    change = np.linalg.norm(np.diff(fs, axis=0), axis=1)  # between bins i and i + 1, at (i + 1) / BINS
    edges = np.arange(1, PROFILE_BINS) / PROFILE_BINS
    inner = (edges >= 0.1) & (edges <= 0.9)
    knot_u = float(edges[inner][np.argmax(change[inner])])
    best = (np.mean(np.linalg.norm(fs - ft, axis=1)), knot_u)
    for knot_v in WARP_KNOTS:
        v = _warp(u, knot_u, knot_v)
        warped = np.stack([np.interp(v, u, ft[:, j]) for j in range(2)], axis=1)
        cost = np.mean(np.linalg.norm(fs - warped, axis=1))
        if cost < best[0] - 1e-12:
            best = (cost, float(knot_v))
    return axis, lo, length, knot_u, best[1]


def _apply_axis_warp(points: np.ndarray, warp: tuple[int, float, float, float, float]) -> np.ndarray:
    axis, lo, length, knot_u, knot_v = warp
    out = np.array(points, np.float64, copy=True)
    out[:, axis] = lo + length * _warp((out[:, axis] - lo) / length, knot_u, knot_v)
    return out


def _residual(src, dst, rot, scale, t, trim) -> float:
    moved = (src * scale) @ rot.T + t
    d = np.sort(np.concatenate([_nearest(moved, dst)[1], _nearest(dst, moved)[1]]))
    return float(np.sqrt(np.mean(d[: max(1, int(trim * d.size))] ** 2)))


def transfer_rigid_keypoints(
    source_cloud_body,
    source_keypoints_body,
    target_cloud_body,
    iterations: int = 20,
    trim: float = 0.8,
    support: float = 0.1,
    tolerance: float = 0.02,
    max_points: int = 600,
    rotate: bool = False,
    refine: bool = False,
    axis_warp: bool = False,
) -> RigidTransfer:
    """Move rigid keypoints from the demonstration's tool to a new tool of the family.

    Args:
      source_cloud_body: ``(N, 3)`` [m] the demonstration tool's observed points, its body frame.
      source_keypoints_body: ``(K, 3)`` [m] its keypoints (K_r), body frame.
      target_cloud_body: ``(M, 3)`` [m] today's tool's observed points, its body frame.
      iterations: ICP iterations; trim: share of closest-point pairs kept (the closest);
      support, tolerance: keypoint neighbourhood and "on the cloud" distance, as fractions of the
        source and target diagonals; max_points: clouds are subsampled (seeded) to this size.
      rotate, refine: the ICP refinement (off by default, see the module doc).
      axis_warp: follow the map by the one-knot warp of the long axis (:func:`fit_axis_warp`);
        ``scale``, ``rotation`` and ``translation`` stay those of the map before the warp.

    Returns:
      :class:`RigidTransfer`.
    """
    src = np.asarray(source_cloud_body, np.float64).reshape(-1, 3)
    dst = np.asarray(target_cloud_body, np.float64).reshape(-1, 3)
    kps = np.asarray(source_keypoints_body, np.float64).reshape(-1, 3)
    for name, arr in (("source cloud", src), ("target cloud", dst)):
        if arr.shape[0] < 4 or not np.all(np.isfinite(arr)):
            raise ValueError(f"transfer_rigid_keypoints: the {name} needs >= 4 finite points, got {arr.shape[0]}")
    rng = np.random.default_rng(0)
    if src.shape[0] > max_points:
        src = src[rng.choice(src.shape[0], max_points, replace=False)]
    if dst.shape[0] > max_points:
        dst = dst[rng.choice(dst.shape[0], max_points, replace=False)]
    (cs, es), (cd, ed) = _robust_box(src), _robust_box(dst)
    box = (np.eye(3), ed / es, cd - ed / es * cs)
    rot, scale, t = box
    for _ in range(iterations if refine else 0):
        moved = (src * scale) @ rot.T + t
        fwd, d_fwd = _nearest(moved, dst)
        bwd, d_bwd = _nearest(dst, moved)
        a = np.concatenate([src, src[bwd]])
        b = np.concatenate([dst[fwd], dst])
        dist = np.concatenate([d_fwd, d_bwd])
        keep = dist <= np.quantile(dist, trim)
        rot, scale, t = _fit(a[keep], b[keep], scale, rotate)
    if _residual(src, dst, *box, trim) <= _residual(src, dst, rot, scale, t, trim):
        rot, scale, t = box
    moved = (src * scale) @ rot.T + t
    positions = (kps * scale) @ rot.T + t
    if axis_warp:
        warp = fit_axis_warp(moved, dst)
        moved, positions = _apply_axis_warp(moved, warp), _apply_axis_warp(positions, warp)
    _, d_fwd = _nearest(moved, dst)
    _, d_bwd = _nearest(dst, moved)
    diag_s = float(np.linalg.norm(np.ptp(src, 0)))
    tol = tolerance * float(np.linalg.norm(np.ptp(dst, 0)))
    near = np.linalg.norm(kps[:, None, :] - src[None, :, :], axis=-1) < support * diag_s
    on = (d_fwd < tol)[None, :]
    confidence = np.where(near.any(1), (near & on).sum(1) / np.maximum(near.sum(1), 1), 0.0)
    kept = np.sort(np.concatenate([d_fwd, d_bwd]))[: int(trim * (d_fwd.size + d_bwd.size))]
    return RigidTransfer(
        positions=positions.astype(np.float32),
        confidence=confidence.astype(np.float32),
        fitness=float(np.mean(d_bwd < tol)),
        residual_m=float(np.sqrt(np.mean(kept**2))),
        scale=scale.astype(np.float32),
        rotation=rot.astype(np.float32),
        translation=t.astype(np.float32),
    )
