"""Dense correspondences at run time: embed clouds, match embeddings, track and transfer keypoints.

``embed`` runs the network on one cloud (padded to a bucket size so that nearby sizes share one
compiled program; padding never changes the result). Clouds larger than ``max_points`` are
embedded on a seeded random subset and the embeddings interpolated back to every point
(3-NN inverse distance, renormalised), which keeps a 4096-point cloud within the CPU budget.

``embed_batch`` embeds several clouds in one call of the network (one padded batch).

Keypoint transfer (:func:`transfer_keypoints`) places each keypoint by the displacement of its
neighbourhood: every source point within ``support`` (a fraction of the source diagonal) of the
keypoint is matched into the target (nearest neighbour in embedding space), and the keypoint
moves by the weighted median of those points' displacements (weights: Gaussian in the distance
to the keypoint times the match score). A keypoint hidden from the cameras (the bottom layer of a
bag under the seen top layer) thus moves with the surface above it and keeps its offset from it;
one wrong match does not move it. ``placement="match"`` is the plain best match of the keypoint's
own (interpolated) embedding. ``hidden="lowest"`` (opt-in) places a keypoint hidden in the source on
the lowest observed target surface under it when the seen layer above it has lifted away
(:func:`drop_hidden_to_lowest_surface`).

Confidence is never hidden: every keypoint result carries the best-match ``score`` (cosine
similarity in ``[-1, 1]``), a cycle-consistency error (match forward, then back, distance [m]
from the original keypoint) and ``confidence`` in ``[0, 1]``: for a checkpoint with a
calibration (``model.json`` metadata ``calibration``, fitted by
:func:`smdjax.dense.calibration.fit_calibration` on development data) the estimated probability
that the keypoint lies within 5% of the target's diagonal; otherwise the score clipped to
``[0, 1]``. ``low_confidence`` flags confidences under the calibration's threshold or scores under
``threshold`` (uncalibrated: the score under ``threshold``, default
:data:`LOW_CONFIDENCE_THRESHOLD`, or cycle errors above ``cycle_tol`` times the source diagonal),
and a :class:`LowConfidenceWarning` is issued whenever any keypoint is flagged.

Normals-aware models (``normal_features``) orient their normals towards the cameras: every
public function takes an optional ``camera_centres (C, 3)`` [m] in the clouds' frame (default: the
cameras are above, +z).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from smdjax.dense import ops
from smdjax.dense.network import PointNet2

# A best-match cosine score below this counts as a low-confidence match.
LOW_CONFIDENCE_THRESHOLD = 0.5
# Cycle error above this fraction of the source bounding-box diagonal counts as low confidence.
CYCLE_TOLERANCE = 0.05
# Padded cloud sizes (the network is compiled once per bucket).
BUCKETS = (256, 512, 1024, 2048, 4096, 8192)
# Clouds above this many points are embedded on a random subset of this size (see module doc).
DEFAULT_MAX_POINTS = 4096
# Seed of that subset (deterministic embeddings).
SUBSET_SEED = 0


class LowConfidenceWarning(UserWarning):
    """Some matched keypoints have a low score or fail the cycle-consistency check."""


@functools.partial(nnx.jit, static_argnames="offsets")
def _embed_padded(model: PointNet2, points: jax.Array, mask: jax.Array, viewpoints, offsets=False):
    return model(points, mask, viewpoints, offsets=offsets)


@jax.jit
def _interpolate_offsets(query, points, offsets):
    return ops.three_nn_interpolate(query, points, offsets)


@jax.jit
def _interpolate_embeddings(query, points, embeddings):
    e = ops.three_nn_interpolate(query, points, embeddings)
    return e / jnp.sqrt(jnp.sum(e * e, axis=-1, keepdims=True) + 1e-12)


def _bucket(n: int) -> int:
    for b in BUCKETS:
        if n <= b:
            return b
    return int(np.ceil(n / BUCKETS[-1]) * BUCKETS[-1])


def _check_cloud(points, mask, name="embed"):
    points = np.asarray(points, np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name}: points must be (N, 3), got {points.shape}")
    valid = np.ones(points.shape[0], bool) if mask is None else np.asarray(mask, bool)
    if valid.shape != (points.shape[0],):
        raise ValueError(f"{name}: mask must be ({points.shape[0]},), got {valid.shape}")
    return points, valid


def _viewpoints(camera_centres, count: int):
    if camera_centres is None:
        return None
    c = np.asarray(camera_centres, np.float32).reshape(-1, 3)
    if c.shape[0] == 0:
        raise ValueError("camera_centres must be (C, 3) with C >= 1 or None")
    return jnp.asarray(np.broadcast_to(c, (count, *c.shape)))


def embed_batch(
    model: PointNet2,
    clouds,
    masks=None,
    max_points=DEFAULT_MAX_POINTS,
    camera_centres=None,
    with_offsets=False,
    yaw_views_deg=(),
):
    """Embeddings of several clouds in one network call: a list of ``(N_i, D)`` arrays.

    Args:
      clouds: sequence of ``(N_i, 3)`` [m] clouds; masks: optional sequence of ``(N_i,)`` bool.
      max_points: as in :func:`embed`. camera_centres: optional ``(C, 3)`` [m], shared by all.
      with_offsets: also return the layer offsets (a model with ``NetworkConfig.layer_offset``):
        ``(embeddings, offsets)``, two lists, offsets ``(N_i, 3)`` [m] (zero for masked rows).
      yaw_views_deg: optional yaw angles [deg]: each cloud is also embedded turned by each angle
        about the vertical through its centroid (all copies in the same network call), and a
        point's embedding is the normalised mean over the views, its offset the mean of the views'
        offsets turned back (:func:`yaw_averaged`). Empty: one view, as given.
    """
    if with_offsets and not model.config.layer_offset:
        raise ValueError("embed_batch(with_offsets=True) needs a model with NetworkConfig.layer_offset")
    clouds = list(clouds)
    masks = [None] * len(clouds) if masks is None else list(masks)
    if len(masks) != len(clouds):
        raise ValueError(f"embed_batch: {len(masks)} masks for {len(clouds)} clouds")
    if len(yaw_views_deg):
        return yaw_averaged(model, clouds, masks, max_points, camera_centres, with_offsets, yaw_views_deg)
    checked = [_check_cloud(c, m, "embed_batch") for c, m in zip(clouds, masks)]
    subsets = []
    for _, valid in checked:
        idx = np.flatnonzero(valid)
        sub = idx
        if max_points is not None and idx.size > max_points:
            sub = np.sort(np.random.default_rng(SUBSET_SEED).choice(idx, max_points, replace=False))
        subsets.append((idx, sub))
    size = _bucket(max([max(sub.size, 4) for _, sub in subsets] + [4]))
    padded = np.zeros((len(clouds), size, 3), np.float32)
    pmask = np.zeros((len(clouds), size), bool)
    for b, ((points, _), (_, sub)) in enumerate(zip(checked, subsets)):
        padded[b, : sub.size] = points[sub]
        pmask[b, : sub.size] = True
    args = (model, jnp.asarray(padded), jnp.asarray(pmask), _viewpoints(camera_centres, len(clouds)))
    if with_offsets:
        emb, off = (np.asarray(x) for x in _embed_padded(*args, offsets=True))
    else:
        emb, off = np.asarray(_embed_padded(*args)), None
    out, offsets = [], []
    for b, ((points, _), (idx, sub)) in enumerate(zip(checked, subsets)):
        out.append(_unpad(emb[b], points, idx, sub, _interpolate_embeddings))
        if off is not None:
            offsets.append(_unpad(off[b], points, idx, sub, _interpolate_offsets))
    return (out, offsets) if with_offsets else out


def _yaw_matrix(angle_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32)


def yaw_averaged(model, clouds, masks, max_points, camera_centres, with_offsets, yaw_views_deg):
    """:func:`embed_batch` over yaw-turned copies of every cloud, averaged per point.

    The network is trained with yaw augmentation, so its embedding of a point should not depend on
    a small turn of the cloud; averaging the views cancels part of what does (development seeds:
    docs/dense.md "Results"). The copies turn about the vertical through each cloud's centroid of
    valid points. A model with normal features sees the camera centres, which would have to turn
    with each cloud: not supported.
    """
    if model.config.normal_features:
        raise ValueError("yaw_views_deg needs a model without normal_features (the cameras would turn with the clouds)")
    turns = [_yaw_matrix(a) for a in yaw_views_deg]
    views = []
    for points, mask in zip(clouds, masks):
        points, valid = _check_cloud(points, mask, "embed_batch")
        pivot = points[valid].mean(0) if valid.any() else np.zeros(3, np.float32)
        views += [((points - pivot) @ r.T + pivot).astype(np.float32) for r in turns]
    res = embed_batch(model, views, [m for m in masks for _ in turns], max_points, camera_centres, with_offsets)
    emb, off = res if with_offsets else (res, None)
    n = len(turns)
    out, offsets = [], []
    for i in range(len(clouds)):
        mean = np.mean(emb[i * n : (i + 1) * n], axis=0)
        out.append((mean / np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)).astype(np.float32))
        if off is not None:  # an offset turned with the cloud: turn it back (row vectors: o @ r)
            offsets.append(np.mean([o @ r for o, r in zip(off[i * n : (i + 1) * n], turns)], axis=0).astype(np.float32))
    return (out, offsets) if with_offsets else out


def _unpad(values, points, idx, sub, interpolate):
    """``(N, C)`` per-point values of one cloud from its padded network output ``values (S, C)`` on
    the subset ``sub`` of its valid rows ``idx`` (the rest interpolated from the subset)."""
    e = np.zeros((points.shape[0], values.shape[-1]), np.float32)
    if sub.size == idx.size:
        e[idx] = values[: sub.size]
    elif idx.size:
        e[idx] = np.asarray(
            interpolate(jnp.asarray(points[idx]), jnp.asarray(points[sub]), jnp.asarray(values[: sub.size]))
        )
    return e


def embed(model: PointNet2, points, mask=None, max_points: int | None = DEFAULT_MAX_POINTS, camera_centres=None):
    """Per-point unit-norm embeddings of one cloud.

    Args:
      model: a :class:`PointNet2` (see :func:`smdjax.dense.load_model`).
      points: ``(N, 3)`` [m], any frame. mask: optional ``(N,)`` bool; masked-out rows get zeros.
      max_points: embed at most this many points directly (seeded random subset, the rest by
        interpolation); ``None`` always embeds every point.
      camera_centres: optional ``(C, 3)`` [m] camera centres in the cloud's frame (orient the
        normals of a ``normal_features`` model; default: cameras above, +z).

    Returns:
      ``(N, D)`` float32 numpy array; rows of valid points have unit norm.
    """
    points, valid = _check_cloud(points, mask)
    if not valid.any():
        return np.zeros((points.shape[0], model.config.embed_dim), np.float32)
    return embed_batch(model, [points], [valid], max_points, camera_centres)[0]


def match(query_embeddings, target_points, target_embeddings, target_mask=None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbour in embedding space.

    Args:
      query_embeddings: ``(M, D)``; target_points: ``(N, 3)`` [m] (only its length is used, kept
        for a uniform signature); target_embeddings: ``(N, D)``; target_mask: optional ``(N,)``.

    Returns:
      ``(indices (M,) int, scores (M,))``: the best target point of each query and its score
      (dot product of unit embeddings, in ``[-1, 1]``).
    """
    q = np.asarray(query_embeddings, np.float32)
    t = np.asarray(target_embeddings, np.float32)
    if t.shape[0] != np.asarray(target_points).shape[0]:
        raise ValueError("match: target_points and target_embeddings differ in length")
    scores = q @ t.T
    if target_mask is not None:
        scores = np.where(np.asarray(target_mask, bool)[None, :], scores, -np.inf)
    idx = np.argmax(scores, axis=1)
    return idx.astype(np.int64), scores[np.arange(q.shape[0]), idx].astype(np.float32)


@dataclasses.dataclass(frozen=True)
class KeypointMatch:
    """Matched keypoints; unpacks as ``positions, confidence = result``.

    Attributes:
      positions: ``(K, 3)`` [m] keypoints on the target.
      confidence: ``(K,)`` in ``[0, 1]``: with a calibrated checkpoint the estimated probability
        that the keypoint is within 5% of the target's diagonal (see the module doc), else the
        score clipped to ``[0, 1]``.
      indices: ``(K,)`` indices of the best-matching target points.
      cycle_error: ``(K,)`` [m] distance between the source keypoint and the point the match maps
        back to on the source cloud.
      low_confidence: ``(K,)`` bool, not to be used as an anchor (see the module doc).
      score: ``(K,)`` best-match cosine score in ``[-1, 1]``.
      spread: ``(K,)`` [m] disagreement of the neighbourhood's displacements (0 for other placements).
      hidden: ``(K,)`` bool, the keypoints taken as hidden in the source (a calibration feature).
    """

    positions: np.ndarray
    confidence: np.ndarray
    indices: np.ndarray
    cycle_error: np.ndarray
    low_confidence: np.ndarray
    score: np.ndarray | None = None
    spread: np.ndarray | None = None
    hidden: np.ndarray | None = None

    def __iter__(self):
        yield self.positions
        yield self.confidence

    @property
    def any_low_confidence(self) -> bool:
        return bool(np.any(self.low_confidence))


def _diagonal(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.ptp(points, axis=0))) if points.shape[0] else 0.0


def displacement_positions(source_points, keypoints, match_idx, match_weight, target_points, support):
    """Keypoints moved by the weighted median displacement of their source neighbourhood.

    Args:
      source_points: ``(N, 3)`` [m]; keypoints: ``(K, 3)`` [m]; match_idx: ``(N,)`` target index
        of every source point; match_weight: ``(N,)`` >= 0 (e.g. the match score);
      target_points: ``(M, 3)`` [m]; support: radius [m] of the neighbourhood (Gaussian weights
        of scale ``support / 2``; the 8 nearest source points always count).

    Returns:
      ``(positions (K, 3) [m], spread (K,) [m])``: spread is the weighted median distance of the
      neighbourhood's displacements from the chosen one (how much they disagree).
    """
    disp = target_points[match_idx] - source_points  # (N, 3)
    d = np.linalg.norm(keypoints[:, None, :] - source_points[None, :, :], axis=-1)  # (K, N)
    near = np.argsort(d, axis=1)[:, : min(8, d.shape[1])]
    inside = d < support
    np.put_along_axis(inside, near, True, axis=1)
    w = np.where(inside, np.exp(-((2.0 * d / max(support, 1e-9)) ** 2)) + 1e-6, 0.0) * match_weight[None, :]
    w = np.maximum(w, 0.0)
    w = np.where(w.sum(1, keepdims=True) > 0, w, inside.astype(np.float64))
    shift = np.stack([_weighted_median(disp[:, a], w) for a in range(3)], axis=1)
    spread = _weighted_median(np.linalg.norm(disp[None, :, :] - shift[:, None, :], axis=-1), w, rowwise=True)
    return (keypoints + shift).astype(np.float32), spread.astype(np.float32)


def _weighted_median(values, weights, rowwise=False):
    """Weighted median of ``values (N,)`` (or ``(K, N)`` with ``rowwise``) under ``weights (K, N)``: ``(K,)``."""
    v = values if rowwise else np.broadcast_to(values, weights.shape)
    order = np.argsort(v, axis=1)
    vs = np.take_along_axis(v, order, axis=1)
    ws = np.take_along_axis(weights, order, axis=1)
    c = np.cumsum(ws, axis=1)
    k = np.argmax(c >= 0.5 * c[:, -1:], axis=1)
    return vs[np.arange(vs.shape[0]), k]


def _finish(model, positions, idx, score, cycle, spread, hidden, diag, threshold, cycle_tol, warn, what):
    from smdjax.dense.calibration import calibrated_confidence

    calibrated = calibrated_confidence(model, score, cycle, spread, hidden, diag)
    if calibrated is None:
        confidence = np.clip(score, 0.0, 1.0).astype(np.float32)
        low = (score < threshold) | (cycle > cycle_tol * diag)
    else:
        confidence, low = calibrated
        low = low | (score < threshold)
    result = KeypointMatch(
        positions=np.asarray(positions, np.float32),
        confidence=np.asarray(confidence, np.float32),
        indices=idx,
        cycle_error=cycle,
        low_confidence=np.asarray(low, bool),
        score=np.asarray(score, np.float32),
        spread=np.asarray(spread, np.float32),
        hidden=np.asarray(hidden, bool),
    )
    if warn and result.any_low_confidence:
        warnings.warn(
            f"dense {what}: {int(result.low_confidence.sum())} of {result.low_confidence.size} keypoints have low"
            f" confidence; min score {float(score.min()):.2f}",
            LowConfidenceWarning,
            stacklevel=3,
        )
    return result


def _hidden(points: np.ndarray, keypoints: np.ndarray, tol: float) -> np.ndarray:
    """``(K,)`` bool: keypoint farther than ``tol`` [m] from every point (not seen by the cameras)."""
    d = np.linalg.norm(keypoints[:, None, :] - points[None, :, :], axis=-1)
    return d.min(axis=1) > tol


def track_keypoints(
    model: PointNet2,
    demo_points,
    demo_keypoint_indices,
    current_points,
    threshold: float = LOW_CONFIDENCE_THRESHOLD,
    cycle_tol: float = CYCLE_TOLERANCE,
    warn: bool = True,
    camera_centres=None,
) -> KeypointMatch:
    """Track keypoints given as indices into the demonstration cloud onto today's observation.

    Args:
      model: dense model. demo_points: ``(N, 3)`` [m]. demo_keypoint_indices: ``(K,)`` ints into
      ``demo_points``. current_points: ``(M, 3)`` [m]. threshold / cycle_tol: low-confidence
      criteria of an uncalibrated model. warn: issue :class:`LowConfidenceWarning` when any
      keypoint is flagged. camera_centres: optional ``(C, 3)`` [m].

    Returns:
      :class:`KeypointMatch` (``positions (K, 3)``: the best-matching points, ``confidence (K,)``, ...).
    """
    demo_points = np.asarray(demo_points, np.float32)
    current_points = np.asarray(current_points, np.float32)
    kp = np.asarray(demo_keypoint_indices, np.int64)
    demo_emb, cur_emb = embed_batch(model, [demo_points, current_points], camera_centres=camera_centres)
    idx, score = match(demo_emb[kp], current_points, cur_emb)
    back, _ = match(cur_emb[idx], demo_points, demo_emb)
    cycle = np.linalg.norm(demo_points[back] - demo_points[kp], axis=-1).astype(np.float32)
    zeros = np.zeros(kp.size, np.float32)
    return _finish(model, current_points[idx], idx, score, cycle, zeros, zeros.astype(bool),
                   _diagonal(demo_points), threshold, cycle_tol, warn, "tracking")  # fmt: skip


#: Neighbourhood radius of the displacement placement, as a fraction of the source diagonal.
SUPPORT_FRACTION = 0.08
#: A keypoint farther than this [m] from every source point counts as hidden in the source.
HIDDEN_TOL = 0.015
#: ``hidden="lowest"``: the horizontal radius [m] searched under a hidden keypoint, and how far [m]
#: below its displaced position the lowest observed point must lie to move it (chosen on the
#: development seeds 500-501, docs/dense.md "Results").
LOWEST_RADIUS = 0.03
LOWEST_DROP = 0.01
#: ``hidden="offset_pooled"``: the other-layer neighbourhood's radius as a multiple of the seen
#: keypoints' ``support`` (chosen on the development seeds 500-501, docs/dense.md "Results").
POOLED_SUPPORT_SCALE = 1.5
HIDDEN_RULES = ("surface", "lowest", "offset", "offset_pooled")
OFFSET_RULES = ("offset", "offset_pooled")


def drop_hidden_to_lowest_surface(positions, hidden, target_points, radius=LOWEST_RADIUS, drop=LOWEST_DROP):
    """Hidden keypoints moved down onto the lowest observed surface under them.

    A keypoint the source cameras do not see lies under the seen surface (a bag's bottom layer);
    the displacement placement moves it with that surface. When the seen layer lifts away from it
    in the target (the opening lifted by a grasp, a tool pushed between the layers), the hidden
    layer stays on its support, and the cameras may see it through the gap: then the lowest target
    point within ``radius`` [m] horizontally lies more than ``drop`` [m] below the displaced keypoint,
    and the keypoint takes that height. World frame, +z up (the task scenes' frame).

    Args:
      positions: ``(K, 3)`` [m] displaced keypoints; hidden: ``(K,)`` bool (hidden in the source);
      target_points: ``(M, 3)`` [m].

    Returns:
      ``(K, 3)`` [m]: the keypoints, the hidden ones lowered where the target shows a lower surface.
    """
    out = np.array(positions, np.float32, copy=True)
    for k in np.flatnonzero(hidden):
        near = target_points[np.linalg.norm(target_points[:, :2] - out[k, :2], axis=1) < radius]
        if near.size and near[:, 2].min() < out[k, 2] - drop:
            out[k, 2] = near[:, 2].min()
    return out


def under_seen_layer(source_points, keypoints, source_offsets) -> np.ndarray:
    """``(K,)`` bool: the keypoint is nearer to the other layer of the seen surface (points + their
    predicted layer offsets ``(N, 3)`` [m]) than to the seen surface itself: it lies on the layer under
    it, not on a seen layer behind an occluder (a tool lying on the bag)."""
    kps = np.asarray(keypoints, np.float32).reshape(-1, 3)
    d_seen = np.linalg.norm(kps[:, None] - source_points[None], axis=-1).min(axis=1)
    d_other = np.linalg.norm(kps[:, None] - (source_points + source_offsets)[None], axis=-1).min(axis=1)
    return d_other < d_seen


def place_hidden_by_layer_offset(source_points, keypoints, match_idx, match_weight, target_points, offsets, support):
    """Keypoints hidden in the source placed on the target's other layer, by the layer-offset head.

    A keypoint the source cameras do not see lies on the layer under the seen surface (a bag's
    bottom layer). Its anchor is the seen source point whose predicted other-layer point (point +
    offset) is nearest to it; the anchor is placed on the target like any keypoint
    (:func:`displacement_positions`), and the target's predicted offset there (interpolated from its
    3 nearest target points) carries it to the other layer, which the target cameras may not see
    either.

    Args:
      source_points: ``(N, 3)`` [m]; keypoints: ``(K, 3)`` [m] (the hidden ones);
      match_idx, match_weight: ``(N,)`` as in :func:`displacement_positions`; target_points:
      ``(M, 3)`` [m]; offsets: ``(source (N, 3), target (M, 3))`` [m] predicted layer offsets
      (``embed_batch(..., with_offsets=True)``); support: [m] as in :func:`displacement_positions`.

    Returns:
      ``(K, 3)`` [m].
    """
    kps = np.asarray(keypoints, np.float32).reshape(-1, 3)
    if kps.shape[0] == 0:
        return np.zeros((0, 3), np.float32)
    src_off, tgt_off = (np.asarray(o, np.float32) for o in offsets)
    other = source_points + src_off
    anchor = np.argmin(np.linalg.norm(kps[:, None] - other[None], axis=-1), axis=1)
    placed, _ = displacement_positions(
        source_points, source_points[anchor], match_idx, match_weight, target_points, support
    )
    off = np.asarray(_interpolate_offsets(jnp.asarray(placed), jnp.asarray(target_points), jnp.asarray(tgt_off)))
    return (placed + off).astype(np.float32)


def place_hidden_by_pooled_layer_offset(
    source_points, keypoints, match_idx, match_weight, target_points, offsets, support
):
    """Keypoints hidden in the source moved with their neighbourhood on the other layer.

    Both clouds are carried to their other layer by the layer-offset head (point + offset). A hidden
    keypoint moves by the weighted median displacement (:func:`displacement_positions`) of its
    neighbours among the source's other-layer points, each displaced to its match's other-layer
    point: where :func:`place_hidden_by_layer_offset` follows one anchor and one predicted target
    offset, this pools every neighbour's match and both clouds' offsets, so one wrong match or one
    wrong offset does not carry the keypoint.

    Args:
      source_points: ``(N, 3)`` [m]; keypoints: ``(K, 3)`` [m] (the hidden ones); match_idx,
      match_weight: ``(N,)`` as in :func:`displacement_positions`; target_points: ``(M, 3)`` [m];
      offsets: ``(source (N, 3), target (M, 3))`` [m] predicted layer offsets; support: [m] radius of
      the other-layer neighbourhood.

    Returns:
      ``(K, 3)`` [m].
    """
    src_off, tgt_off = (np.asarray(o, np.float32) for o in offsets)
    kps = np.asarray(keypoints, np.float32).reshape(-1, 3)  # none: (0, 3)
    return displacement_positions(
        source_points + src_off, kps, match_idx, match_weight, target_points + tgt_off, support
    )[0]


def transfer_keypoints(
    model: PointNet2,
    source_points,
    source_keypoints,
    target_points,
    threshold: float = LOW_CONFIDENCE_THRESHOLD,
    cycle_tol: float = CYCLE_TOLERANCE,
    warn: bool = True,
    camera_centres=None,
    placement: str = "displacement",
    support: float = SUPPORT_FRACTION,
    embeddings=None,
    hidden: str = "surface",
    offsets=None,
    source_hidden=None,
    yaw_views_deg=(),
) -> KeypointMatch:
    """Transfer keypoints given as positions on a source cloud to a (novel) target object.

    Args:
      source_points: ``(N, 3)`` [m]. source_keypoints: ``(K, 3)`` [m] (need not be cloud points:
        skeleton vertices, hidden ones included). target_points: ``(M, 3)`` [m].
      threshold, cycle_tol: low-confidence criteria of an uncalibrated model.
      camera_centres: optional ``(C, 3)`` [m] camera centres (same frame as both clouds).
      placement: ``"displacement"`` (default: weighted median displacement of the keypoint's
        source neighbourhood within ``support`` x the source diagonal, see the module doc) or
        ``"match"`` (the best match of the keypoint's interpolated embedding).
      embeddings: optional precomputed ``(source (N, D), target (M, D))`` embeddings.
      hidden: keypoints hidden in the source: ``"surface"`` (default: as placed, with the surface
        above them), ``"lowest"`` (:func:`drop_hidden_to_lowest_surface` after the placement) or
        ``"offset"`` (:func:`place_hidden_by_layer_offset`; a model with ``layer_offset``) or
        ``"offset_pooled"`` (:func:`place_hidden_by_pooled_layer_offset`, the other-layer
        neighbourhood :data:`POOLED_SUPPORT_SCALE` x ``support``; a model with ``layer_offset``).
      offsets: optional precomputed ``(source (N, 3), target (M, 3))`` [m] layer offsets (either
        offset rule).
      source_hidden: optional ``(K,)`` bool, the keypoints known to lie under another layer of the
        source's cloth, when the caller knows the source object (a demonstration's own mesh seen
        from its cameras: :func:`smdjax.observe.hidden_by_surface`, and the keypoints whose nearest
        observed points lie on another layer, :func:`smdjax.observe.covered_by_other_layer`, such
        as a bag's bottom layer at its open edge, which moves with the other layer's seen points
        otherwise). They are hidden in addition to
        those farther than :data:`HIDDEN_TOL` from every source point (which misses a flat bag's
        bottom layer, 4 mm under the seen top), and either offset rule places them on the other
        layer without the :func:`under_seen_layer` test (which the far ones need: they may lie
        behind an occluder instead).
      yaw_views_deg: yaw views averaged when the embeddings are computed here (:func:`embed_batch`).

    Returns:
      :class:`KeypointMatch` on the target.
    """
    if placement not in ("displacement", "match"):
        raise ValueError(f"placement must be 'displacement' or 'match', got {placement!r}")
    if hidden not in HIDDEN_RULES:
        raise ValueError(f"hidden must be one of {HIDDEN_RULES}, got {hidden!r}")
    if hidden in OFFSET_RULES and not model.config.layer_offset:
        raise ValueError(f"hidden={hidden!r} needs a model with a layer-offset head (NetworkConfig.layer_offset)")
    source_points = np.asarray(source_points, np.float32)
    target_points = np.asarray(target_points, np.float32)
    kps = np.asarray(source_keypoints, np.float32).reshape(-1, 3)
    clouds = [source_points, target_points]
    need_offsets = hidden in OFFSET_RULES and offsets is None
    if embeddings is None and need_offsets:
        (src_emb, tgt_emb), offsets = embed_batch(
            model, clouds, camera_centres=camera_centres, with_offsets=True, yaw_views_deg=yaw_views_deg
        )
    elif embeddings is None:
        src_emb, tgt_emb = embed_batch(model, clouds, camera_centres=camera_centres, yaw_views_deg=yaw_views_deg)
    else:
        src_emb, tgt_emb = (np.asarray(e, np.float32) for e in embeddings)
        if need_offsets:
            _, offsets = embed_batch(
                model, clouds, camera_centres=camera_centres, with_offsets=True, yaw_views_deg=yaw_views_deg
            )
    query = np.asarray(_interpolate_embeddings(jnp.asarray(kps), jnp.asarray(source_points), jnp.asarray(src_emb)))
    idx, score = match(query, target_points, tgt_emb)
    back, _ = match(tgt_emb[idx], source_points, src_emb)
    cycle = np.linalg.norm(source_points[back] - kps, axis=-1).astype(np.float32)
    diag = _diagonal(source_points)
    hidden_rule, far = hidden, _hidden(source_points, kps, HIDDEN_TOL)
    known = np.zeros(kps.shape[0], bool) if source_hidden is None else np.asarray(source_hidden, bool).reshape(-1)
    if known.shape[0] != kps.shape[0]:
        raise ValueError(f"source_hidden has {known.shape[0]} entries for {kps.shape[0]} keypoints")
    hidden = far | known
    if placement == "displacement" or hidden_rule in OFFSET_RULES:
        all_idx, all_score = match(src_emb, target_points, tgt_emb)
    if placement == "match":
        positions, spread = target_points[idx], np.zeros(kps.shape[0], np.float32)
    else:
        positions, spread = displacement_positions(
            source_points, kps, all_idx, np.clip(all_score, 0.0, 1.0), target_points, support * diag
        )
    if hidden_rule == "lowest":
        positions = drop_hidden_to_lowest_surface(positions, hidden, target_points)
    if hidden_rule in OFFSET_RULES and hidden.any():
        # known ones lie under a layer; far ones may lie behind an occluder instead
        under = np.flatnonzero(known | (far & under_seen_layer(source_points, kps, offsets[0])))
        positions = np.array(positions, np.float32, copy=True)
        weight = np.clip(all_score, 0.0, 1.0)
        if hidden_rule == "offset":
            positions[under] = place_hidden_by_layer_offset(
                source_points, kps[under], all_idx, weight, target_points, offsets, support * diag
            )
        else:
            positions[under] = place_hidden_by_pooled_layer_offset(
                source_points,
                kps[under],
                all_idx,
                weight,
                target_points,
                offsets,
                POOLED_SUPPORT_SCALE * support * diag,
            )
    return _finish(model, positions, idx, score, cycle, spread, hidden, diag, threshold, cycle_tol, warn, "transfer")


def _refine(target_points: np.ndarray, scores: np.ndarray, idx: np.ndarray, k: int, temperature: float):
    """Softmax-weighted mean of the ``k`` best-scoring target points of each query (sub-point accuracy)."""
    if k <= 1:
        return target_points[idx]
    k = min(k, scores.shape[1])
    top = np.argpartition(-scores, k - 1, axis=1)[:, :k]
    s = np.take_along_axis(scores, top, axis=1)
    w = np.exp((s - s.max(axis=1, keepdims=True)) / temperature)
    w = w / w.sum(axis=1, keepdims=True)
    return np.einsum("qk,qkd->qd", w, target_points[top]).astype(np.float32)


class KeypointTracker:
    """Track keypoints from one reference observation through later observations (closed loop).

    The reference cloud (the demonstration's or the episode's first observed deformable cloud)
    and the keypoints' positions on it are embedded once; each call embeds only today's cloud::

        tracker = KeypointTracker(model, ref_points, ref_keypoints)   # (N, 3), (K, 3) [m]
        positions, confidence = tracker(current_points)               # (K, 3) [m], (K,)

    A call returns a :class:`KeypointMatch` (unpacks as ``positions, confidence``; also
    ``low_confidence``, ``cycle_error``, ``indices``). ``positions`` is the softmax-weighted mean
    (``refine_temperature``) of the ``refine_k`` best-matching points of today's cloud (``refine_k``
    = 1: the best point itself). Keypoints need not be cloud points: their embeddings are
    interpolated from the 3 nearest reference points, so a keypoint that is hidden in the
    reference view (the bottom layer of a bag seen from above) takes the embedding of the
    visible surface above it. With ``hidden_offset`` such a keypoint (farther than ``hidden_tol``
    [m] from every reference point) keeps its offset from its nearest reference point: it is
    tracked as "that surface point's match + the offset" (the bottom layer stays under the top
    one) instead of being put on the visible surface.
    """

    def __init__(
        self,
        model: PointNet2,
        reference_points,
        reference_keypoints,
        refine_k: int = 8,
        refine_temperature: float = 0.02,
        threshold: float = LOW_CONFIDENCE_THRESHOLD,
        cycle_tol: float = CYCLE_TOLERANCE,
        warn: bool = False,
        hidden_offset: bool = True,
        hidden_tol: float = 0.015,
        camera_centres=None,
    ):
        self.model = model
        self.camera_centres = camera_centres
        self.reference_points = np.asarray(reference_points, np.float32)
        self.reference_keypoints = np.asarray(reference_keypoints, np.float32).reshape(-1, 3)
        self.reference_embeddings = embed(model, self.reference_points, camera_centres=camera_centres)
        self.query = np.asarray(
            _interpolate_embeddings(
                jnp.asarray(self.reference_keypoints),
                jnp.asarray(self.reference_points),
                jnp.asarray(self.reference_embeddings),
            )
        )
        self.refine_k, self.refine_temperature = int(refine_k), float(refine_temperature)
        self.threshold, self.cycle_tol, self.warn = threshold, cycle_tol, warn
        self._diag = float(np.linalg.norm(np.ptp(self.reference_points, axis=0)))
        d = np.linalg.norm(self.reference_keypoints[:, None, :] - self.reference_points[None, :, :], axis=-1)
        nearest = np.argmin(d, axis=1)
        self.hidden = d[np.arange(nearest.size), nearest] > hidden_tol
        self.offset = np.zeros_like(self.reference_keypoints)
        if hidden_offset:
            self.offset[self.hidden] = (self.reference_keypoints - self.reference_points[nearest])[self.hidden]

    def __call__(self, current_points) -> KeypointMatch:
        pts = np.asarray(current_points, np.float32)
        emb = embed(self.model, pts, camera_centres=self.camera_centres)
        scores = self.query @ emb.T  # (K, M)
        idx = np.argmax(scores, axis=1)
        score = scores[np.arange(idx.size), idx].astype(np.float32)
        back = np.argmax(emb[idx] @ self.reference_embeddings.T, axis=1)
        cycle = np.linalg.norm(self.reference_points[back] - self.reference_keypoints, axis=-1).astype(np.float32)
        positions = _refine(pts, scores, idx, self.refine_k, self.refine_temperature) + self.offset
        zeros = np.zeros(idx.size, np.float32)
        return _finish(self.model, positions, idx, score, cycle, zeros, self.hidden, self._diag,
                       self.threshold, self.cycle_tol, self.warn, "tracking")  # fmt: skip
