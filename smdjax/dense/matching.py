"""Dense correspondences at run time: embed clouds, match embeddings, track and transfer keypoints.

``embed`` runs the network on one cloud (padded to a bucket size so that nearby sizes share one
compiled program; padding never changes the result). Clouds larger than ``max_points`` are
embedded on a seeded random subset and the embeddings interpolated back to every point
(3-NN inverse distance, renormalised), which keeps a 4096-point cloud within the CPU budget.

Confidence is never hidden: every keypoint result carries the best-match score (cosine
similarity in ``[-1, 1]``) and a cycle-consistency error (match forward, then back, distance [m]
from the original keypoint); ``low_confidence`` flags scores under :data:`LOW_CONFIDENCE_THRESHOLD`
or cycle errors above ``cycle_tol`` times the source cloud's bounding-box diagonal, and a
:class:`LowConfidenceWarning` is issued whenever any keypoint is flagged.
"""

from __future__ import annotations

import dataclasses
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


@nnx.jit
def _embed_padded(model: PointNet2, points: jax.Array, mask: jax.Array) -> jax.Array:
    return model(points[None], mask[None])[0]


@jax.jit
def _interpolate_embeddings(query, points, embeddings):
    e = ops.three_nn_interpolate(query, points, embeddings)
    return e / jnp.sqrt(jnp.sum(e * e, axis=-1, keepdims=True) + 1e-12)


def _bucket(n: int) -> int:
    for b in BUCKETS:
        if n <= b:
            return b
    return int(np.ceil(n / BUCKETS[-1]) * BUCKETS[-1])


def embed(model: PointNet2, points, mask=None, max_points: int | None = DEFAULT_MAX_POINTS) -> np.ndarray:
    """Per-point unit-norm embeddings of one cloud.

    Args:
      model: a :class:`PointNet2` (see :func:`smdjax.dense.load_model`).
      points: ``(N, 3)`` [m], any frame. mask: optional ``(N,)`` bool; masked-out rows get zeros.
      max_points: embed at most this many points directly (seeded random subset, the rest by
        interpolation); ``None`` always embeds every point.

    Returns:
      ``(N, D)`` float32 numpy array; rows of valid points have unit norm.
    """
    points = np.asarray(points, np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"embed: points must be (N, 3), got {points.shape}")
    n = points.shape[0]
    valid = np.ones(n, bool) if mask is None else np.asarray(mask, bool)
    if valid.shape != (n,):
        raise ValueError(f"embed: mask must be ({n},), got {valid.shape}")
    dim = model.config.embed_dim
    out = np.zeros((n, dim), np.float32)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return out
    sub = idx
    if max_points is not None and idx.size > max_points:
        sub = np.sort(np.random.default_rng(SUBSET_SEED).choice(idx, max_points, replace=False))
    size = _bucket(max(sub.size, 4))
    padded = np.zeros((size, 3), np.float32)
    padded[: sub.size] = points[sub]
    pmask = np.zeros(size, bool)
    pmask[: sub.size] = True
    e = np.asarray(_embed_padded(model, jnp.asarray(padded), jnp.asarray(pmask)))[: sub.size]
    if sub.size == idx.size:
        out[idx] = e
        return out
    out[idx] = np.asarray(_interpolate_embeddings(jnp.asarray(points[idx]), jnp.asarray(points[sub]), jnp.asarray(e)))
    return out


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
      positions: ``(K, 3)`` [m] matched points on the target cloud.
      confidence: ``(K,)`` best-match score in ``[-1, 1]``.
      indices: ``(K,)`` indices of the matched target points.
      cycle_error: ``(K,)`` [m] distance between the source keypoint and the point the match maps
        back to on the source cloud.
      low_confidence: ``(K,)`` bool, score below threshold or cycle error above tolerance.
    """

    positions: np.ndarray
    confidence: np.ndarray
    indices: np.ndarray
    cycle_error: np.ndarray
    low_confidence: np.ndarray

    def __iter__(self):
        yield self.positions
        yield self.confidence

    @property
    def any_low_confidence(self) -> bool:
        return bool(np.any(self.low_confidence))


def _keypoint_match(
    source_points, source_emb, query_emb, query_pos, target_points, target_emb, threshold, cycle_tol, warn
) -> KeypointMatch:
    idx, score = match(query_emb, target_points, target_emb)
    back, _ = match(target_emb[idx], source_points, source_emb)
    cycle = np.linalg.norm(source_points[back] - query_pos, axis=-1).astype(np.float32)
    diag = float(np.linalg.norm(np.ptp(source_points, axis=0)))
    low = (score < threshold) | (cycle > cycle_tol * diag)
    result = KeypointMatch(
        positions=np.asarray(target_points, np.float32)[idx],
        confidence=score,
        indices=idx,
        cycle_error=cycle,
        low_confidence=low,
    )
    if warn and result.any_low_confidence:
        warnings.warn(
            f"dense matching: {int(low.sum())} of {low.size} keypoints have low confidence "
            f"(score < {threshold} or cycle error > {cycle_tol:.0%} of the diagonal); "
            f"min score {float(score.min()):.2f}",
            LowConfidenceWarning,
            stacklevel=3,
        )
    return result


def track_keypoints(
    model: PointNet2,
    demo_points,
    demo_keypoint_indices,
    current_points,
    threshold: float = LOW_CONFIDENCE_THRESHOLD,
    cycle_tol: float = CYCLE_TOLERANCE,
    warn: bool = True,
) -> KeypointMatch:
    """Track keypoints given as indices into the demonstration cloud onto today's observation.

    Args:
      model: dense model. demo_points: ``(N, 3)`` [m]. demo_keypoint_indices: ``(K,)`` ints into
      ``demo_points``. current_points: ``(M, 3)`` [m]. threshold / cycle_tol: low-confidence
      criteria. warn: issue :class:`LowConfidenceWarning` when any keypoint is flagged.

    Returns:
      :class:`KeypointMatch` (``positions (K, 3)``, ``confidence (K,)``, ...).
    """
    demo_points = np.asarray(demo_points, np.float32)
    current_points = np.asarray(current_points, np.float32)
    kp = np.asarray(demo_keypoint_indices, np.int64)
    demo_emb = embed(model, demo_points)
    cur_emb = embed(model, current_points)
    return _keypoint_match(
        demo_points, demo_emb, demo_emb[kp], demo_points[kp], current_points, cur_emb, threshold, cycle_tol, warn
    )


def transfer_keypoints(
    model: PointNet2,
    source_points,
    source_keypoints,
    target_points,
    threshold: float = LOW_CONFIDENCE_THRESHOLD,
    cycle_tol: float = CYCLE_TOLERANCE,
    warn: bool = True,
) -> KeypointMatch:
    """Transfer keypoints given as positions on a source cloud to a (novel) target object.

    The embedding at each keypoint is interpolated from its 3 nearest source points, so the
    keypoints need not be cloud points (mesh skeleton vertices, user annotations).

    Args:
      source_points: ``(N, 3)`` [m]. source_keypoints: ``(K, 3)`` [m]. target_points: ``(M, 3)`` [m].

    Returns:
      :class:`KeypointMatch` on the target cloud.
    """
    source_points = np.asarray(source_points, np.float32)
    target_points = np.asarray(target_points, np.float32)
    kps = np.asarray(source_keypoints, np.float32).reshape(-1, 3)
    src_emb = embed(model, source_points)
    query = np.asarray(_interpolate_embeddings(jnp.asarray(kps), jnp.asarray(source_points), jnp.asarray(src_emb)))
    tgt_emb = embed(model, target_points)
    return _keypoint_match(source_points, src_emb, query, kps, target_points, tgt_emb, threshold, cycle_tol, warn)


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
    ):
        self.model = model
        self.reference_points = np.asarray(reference_points, np.float32)
        self.reference_keypoints = np.asarray(reference_keypoints, np.float32).reshape(-1, 3)
        self.reference_embeddings = embed(model, self.reference_points)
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
        emb = embed(self.model, pts)
        scores = self.query @ emb.T  # (K, M)
        idx = np.argmax(scores, axis=1)
        score = scores[np.arange(idx.size), idx].astype(np.float32)
        back = np.argmax(emb[idx] @ self.reference_embeddings.T, axis=1)
        cycle = np.linalg.norm(self.reference_points[back] - self.reference_keypoints, axis=-1).astype(np.float32)
        low = (score < self.threshold) | (cycle > self.cycle_tol * self._diag)
        result = KeypointMatch(
            positions=_refine(pts, scores, idx, self.refine_k, self.refine_temperature) + self.offset,
            confidence=score,
            indices=idx,
            cycle_error=cycle,
            low_confidence=low,
        )
        if self.warn and result.any_low_confidence:
            warnings.warn(
                f"dense tracking: {int(low.sum())} of {low.size} keypoints have low confidence",
                LowConfidenceWarning,
                stacklevel=2,
            )
        return result
