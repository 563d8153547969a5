"""Generic point features: the stand-in for DINOv2 in the baselines and ablations (FPFH, numpy + scipy).

The paper's baselines and its "w/o C_sparse" / "w/o C_dense" ablations use DINOv2 image features,
whose weights cannot be downloaded here. Their stand-in must be *generic* (not trained on this
project's objects, unlike C_dense) and run from pip alone, so we use a classical geometric
descriptor on the observed point clouds: FPFH (Fast Point Feature Histograms, Rusu et al., ICRA
2009), as in PCL and Open3D. It is rotation invariant and local, and like DINOv2 on a deforming
cloth it knows nothing of the object's topology: flat cloth regions look alike. Every table that
reports these methods names the substitute (``GENERIC_FEATURE_NAME``).

Per point ``p`` (neighbours ``q`` within ``radius``, normals ``n`` by PCA of the ``NORMAL_NEIGHBORS``
nearest points):

* Darboux frame ``u = n_p``, ``v = u x d``, ``w = u x v`` with ``d = (q - p) / |q - p|``;
  features ``alpha = v . n_q``, ``phi = u . d``, ``theta = atan2(w . n_q, u . n_q)``. PCA normals
  have no sign, so the histogrammed values are ``|alpha|``, ``|phi|`` and ``theta`` folded to
  ``[0, pi/2]``, which no normal flip changes.
* SPFH(p): the three features' histograms (``BINS`` each) over p's neighbours, normalised.
* FPFH(p) = SPFH(p) + 1/k sum_q SPFH(q) radius / |q - p| (neighbours weighted by inverse distance;
  the factor ``radius`` keeps both terms dimensionless).

Two changes to the textbook FPFH make it continuous, so that a rigid motion changes a descriptor
only by rounding and an exact copy matches itself: each value is split linearly between its two
nearest bins, and each neighbour is weighted by ``1 - (|q - p| / radius)^2``, which falls to zero at
the radius. The descriptor concatenates FPFH at ``radius`` and at ``2 radius`` (each unit length):
one scale alone leaves many places of a smooth surface alike.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from .dense.matching import KeypointMatch

#: Name of the substitute in tables and summaries.
GENERIC_FEATURE_NAME = "FPFH (geometric, in place of DINOv2)"
#: Neighbourhood radius of the descriptor [m] (about three times the spacing of an observed cloud).
DEFAULT_RADIUS = 0.04
#: Points used for each PCA normal (24 rather than 12: on a resampled copy of the test surface with
#: 1 mm noise the median match error was 0.15 m rather than 0.17 m; generic features are weak).
NORMAL_NEIGHBORS = 24
#: Histogram bins per feature (FPFH's 11: 33 dimensions per scale, two scales).
BINS = 11
#: Frame-to-frame tracking searches this far [m] around a keypoint's last position (see the tracker).
DEFAULT_SEARCH_RADIUS = 0.05
#: Descriptor similarity below which a generic match counts as low confidence.
LOW_SIMILARITY = 0.8


def _check_points(points, name: str) -> np.ndarray:
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 3:
        raise ValueError(f"{name} must be an (N, 3) array with N >= 3, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError(f"{name} has non-finite coordinates")
    return points


def estimate_normals(points: np.ndarray, neighbors: int = NORMAL_NEIGHBORS) -> np.ndarray:
    """Unit normals ``(N, 3)`` (no sign) of ``points (N, 3)`` [m]: the least-variance direction of
    each point's ``neighbors`` nearest points."""
    points = _check_points(points, "points")
    k = min(neighbors, points.shape[0])
    _, idx = cKDTree(points).query(points, k=k)
    local = points[idx] - points[idx].mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))
    return vecs[:, :, 0]


def _pair_features(points, normals, src, dst):
    d = points[dst] - points[src]
    dist = np.linalg.norm(d, axis=1)
    d = d / np.maximum(dist, 1e-12)[:, None]
    u = normals[src]
    v = np.cross(u, d)
    v = v / np.maximum(np.linalg.norm(v, axis=1), 1e-12)[:, None]
    w = np.cross(u, v)
    nq = normals[dst]
    alpha = np.abs(np.sum(v * nq, axis=1))
    phi = np.abs(np.sum(u * d, axis=1))
    theta = np.arctan2(np.abs(np.sum(w * nq, axis=1)), np.abs(np.sum(u * nq, axis=1)))
    return alpha, phi, theta / (0.5 * np.pi), dist


def _soft_histograms(values: np.ndarray, weights: np.ndarray, rows: np.ndarray, n: int) -> np.ndarray:
    """``(n, BINS)`` histograms of ``values`` in ``[0, 1]``, each value split linearly between its two
    nearest bin centres (so a value moving by rounding moves the histogram by rounding)."""
    x = np.clip(values * BINS - 0.5, 0.0, BINS - 1.0)
    lo = np.floor(x).astype(np.int64)
    hi = np.minimum(lo + 1, BINS - 1)
    frac = x - lo
    flat = np.bincount(rows * BINS + lo, weights * (1.0 - frac), minlength=n * BINS)
    flat += np.bincount(rows * BINS + hi, weights * frac, minlength=n * BINS)
    return flat.reshape(n, BINS)


def _fpfh(points: np.ndarray, normals: np.ndarray, radius: float) -> np.ndarray:
    """Unnormalised FPFH ``(N, 3 * BINS)`` at one radius (module docstring)."""
    n = points.shape[0]
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    src = np.concatenate([pairs[:, 0], pairs[:, 1]])
    dst = np.concatenate([pairs[:, 1], pairs[:, 0]])
    if src.size == 0:
        return np.zeros((n, 3 * BINS))
    alpha, phi, theta, dist = _pair_features(points, normals, src, dst)
    window = 1.0 - (dist / radius) ** 2  # falls smoothly to zero at the radius
    spfh = np.concatenate([_soft_histograms(v, window, src, n) for v in (alpha, phi, theta)], axis=1)
    spfh = spfh / np.maximum(np.bincount(src, window, minlength=n), 1e-12)[:, None]
    count = np.bincount(src, minlength=n)
    inverse_distance = window * radius / np.maximum(dist, 1e-3 * radius) / np.maximum(count[src], 1)
    neighbours = sparse.csr_matrix((inverse_distance, (src, dst)), shape=(n, n))
    return spfh + neighbours @ spfh


def generic_descriptors(points: np.ndarray, radius: float = DEFAULT_RADIUS) -> np.ndarray:
    """FPFH descriptors ``(N, 2 * 3 * BINS)`` of ``points (N, 3)`` [m] at ``radius`` and twice it,
    each scale unit length (zero for a point without neighbours), scaled by 1/sqrt(2) so the whole
    descriptor has unit length and similarity is a cosine in ``[0, 1]``; see the module docstring."""
    points = _check_points(points, "points")
    if radius <= 0:
        raise ValueError(f"radius must be > 0 [m], got {radius}")
    normals = estimate_normals(points)
    scales = []
    for r in (radius, 2.0 * radius):
        f = _fpfh(points, normals, r)
        norm = np.linalg.norm(f, axis=1, keepdims=True)
        scales.append(f / np.maximum(norm, 1e-12))
    return np.concatenate(scales, axis=1) / np.sqrt(len(scales))


def _nearest(points: np.ndarray, queries: np.ndarray) -> np.ndarray:
    return cKDTree(points).query(queries, k=1)[1]


def match_generic(
    source_points: np.ndarray, source_keypoints: np.ndarray, target_points: np.ndarray, radius: float = DEFAULT_RADIUS
) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints on a source cloud found on a target cloud by FPFH similarity alone (no position prior).

    Args:
      source_points: ``(N, 3)`` [m]; source_keypoints: ``(K, 3)`` [m] (each takes the descriptor of
        its nearest source point); target_points: ``(M, 3)`` [m], any pose.

    Returns:
      ``(positions (K, 3) [m], score (K,))``: the best target point of each keypoint and its cosine
      similarity in ``[0, 1]``.
    """
    source_points = _check_points(source_points, "source_points")
    target_points = _check_points(target_points, "target_points")
    keypoints = np.asarray(source_keypoints, np.float64).reshape(-1, 3)
    query = generic_descriptors(source_points, radius)[_nearest(source_points, keypoints)]
    similarity = query @ generic_descriptors(target_points, radius).T
    best = np.argmax(similarity, axis=1)
    return target_points[best].astype(np.float32), similarity[np.arange(best.size), best].astype(np.float32)


class GenericKeypointTracker:
    """Frame-to-frame keypoint tracking by FPFH matching (the "w/o C_dense" ablation's tracker).

    Each call matches the keypoints' descriptors in the previous cloud to the new cloud, among the
    new points within ``search_radius`` [m] of each keypoint's last position (all points when none
    is that close), then makes the new cloud the reference: errors accumulate as in DINOv2 feature
    tracking across frames. The search window is the generous part of the substitute: a geometric
    descriptor cannot tell flat cloth regions apart, so an unbounded search jumps across the object.
    A keypoint off the reference cloud (a hidden layer) keeps its offset from its nearest point.
    Drop-in for :class:`smdjax.dense.KeypointTracker`::

        tracker = GenericKeypointTracker(points0, keypoints0)   # (N, 3), (K, 3) [m]
        positions, similarity = tracker(points_t)               # (K, 3) [m], (K,)

    A call returns a :class:`~smdjax.dense.KeypointMatch` (``low_confidence``: similarity under
    :data:`LOW_SIMILARITY`; ``cycle_error``: distance [m] from the keypoint's last position of the
    reference point its match maps back to).
    """

    def __init__(
        self,
        points0: np.ndarray,
        keypoints0: np.ndarray,
        radius: float = DEFAULT_RADIUS,
        search_radius: float | None = DEFAULT_SEARCH_RADIUS,
    ):
        self.radius, self.search_radius = float(radius), search_radius
        self.points = _check_points(points0, "points0")
        self.keypoints = np.asarray(keypoints0, np.float64).reshape(-1, 3)
        self.descriptors = generic_descriptors(self.points, self.radius)
        nearest = _nearest(self.points, self.keypoints)
        self.anchors = nearest  # reference point of each keypoint
        self.offsets = self.keypoints - self.points[nearest]

    def __call__(self, points_t: np.ndarray) -> KeypointMatch:
        points = _check_points(points_t, "points_t")
        descriptors = generic_descriptors(points, self.radius)
        similarity = self.descriptors[self.anchors] @ descriptors.T  # (K, M)
        if self.search_radius is not None:
            dist = np.linalg.norm(self.keypoints[:, None, :] - points[None, :, :], axis=-1)
            window = dist <= self.search_radius
            window[~window.any(axis=1)] = True
            similarity = np.where(window, similarity, -np.inf)
        best = np.argmax(similarity, axis=1)
        score = similarity[np.arange(best.size), best].astype(np.float32)
        back = np.argmax(descriptors[best] @ self.descriptors.T, axis=1)
        cycle = np.linalg.norm(self.points[back] - self.keypoints, axis=1).astype(np.float32)
        positions = points[best] + self.offsets
        self.points, self.descriptors, self.anchors, self.keypoints = points, descriptors, best, positions
        return KeypointMatch(
            positions=positions.astype(np.float32),
            confidence=score,
            indices=best,
            cycle_error=cycle,
            low_confidence=score < LOW_SIMILARITY,
        )
