"""Keypoint pairs of the baselines and ablations (pure functions; the episode selects them by
``sparse.selection``, see :mod:`smdjax.evaluation.methods`).

* ``generic`` ("Ours w/o C_sparse"): pairs by generic-feature similarity alone
  (:func:`generic_sparse_correspondences`), where C_sparse uses the demonstration's geometry (mutual
  nearest neighbours closer than tau, :func:`smdjax.sparse.sparse_correspondences`);
* ``dense_all`` (UniGarment, "wholly dense"): every rigid keypoint paired with its nearest
  deformable keypoint in the demonstration's final state, no mutual test and no FPS subset, minus
  the pairs whose deformable keypoint the dense model cannot find confidently today
  (:func:`dense_all_correspondences`).

Both return :class:`smdjax.sparse.SparseCorrespondences`, so the costs and the optimiser use them
unchanged; the plane triple of the directional cost is chosen as C_sparse chooses it.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import geometry, sparse
from ..dense.matching import LOW_CONFIDENCE_THRESHOLD
from ..features import DEFAULT_RADIUS, generic_descriptors

#: The directional plane is chosen among the first this many pairs (FPS order) of a large pair set.
PLANE_CANDIDATES = 6


def _descriptors_at(cloud: np.ndarray, keypoints: np.ndarray, radius: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    return generic_descriptors(cloud, radius)[cKDTree(np.asarray(cloud)).query(keypoints, k=1)[1]]


def _fps_order(points: np.ndarray, count: int) -> np.ndarray:
    """``count`` distinct indices of ``points`` in FPS order (repeated points come last)."""
    order = np.asarray(geometry.farthest_point_sampling(jnp.asarray(points, jnp.float32), count, 0))
    _, first = np.unique(order, return_index=True)
    distinct = order[np.sort(first)]
    rest = np.setdiff1d(np.arange(points.shape[0]), distinct)
    return np.concatenate([distinct, rest])[:count]


def _correspondences(rigid_idx, deform_idx, kr, kd, rigid_body, tau) -> sparse.SparseCorrespondences:
    head = min(PLANE_CANDIDATES, rigid_idx.size)
    plane = sparse.best_plane_triple(kr[rigid_idx[:head]], kd[deform_idx[:head]])
    return sparse.SparseCorrespondences(
        rigid_indices=rigid_idx.astype(np.int32),
        deformable_indices=deform_idx.astype(np.int32),
        rigid_body_points=np.asarray(rigid_body)[rigid_idx],
        demo_distances=np.linalg.norm(kr[rigid_idx] - kd[deform_idx], axis=1),
        tau=float(tau),
        plane_order=plane.astype(np.int32),
    )


def generic_sparse_correspondences(
    rigid_points_world: np.ndarray,
    deformable_points_world: np.ndarray,
    rigid_points_body: np.ndarray,
    rigid_cloud: np.ndarray,
    deformable_cloud: np.ndarray,
    num_pairs: int = 4,
    radius: float = DEFAULT_RADIUS,
) -> sparse.SparseCorrespondences:
    """Keypoint pairs from generic features: K_r and K_d paired by FPFH similarity, FPS to N_s.

    Each keypoint takes the descriptor of its nearest point of its object's cloud; the candidates
    are the mutual best matches in descriptor space (if fewer than 3, the ``3 N_s`` rigid keypoints
    with the most similar partner); FPS over their rigid keypoints keeps ``num_pairs``. The
    demonstration's distances between the objects play no part (``tau`` is NaN).

    Args:
      rigid_points_world: ``(N_r, 3)`` [m] K_r in the demonstration's final state.
      deformable_points_world: ``(N_d, 3)`` [m] K_d in the same state.
      rigid_points_body: ``(N_r, 3)`` [m] K_r in the rigid body frame.
      rigid_cloud, deformable_cloud: ``(M, 3)`` [m] the objects' clouds in that state (descriptor context).
      num_pairs: N_s in [3, 6]. radius: FPFH radius [m].

    Raises:
      ValueError: N_s outside [3, 6]. DegenerateKeypointsError: every candidate triple is collinear.
    """
    lo, hi = sparse.SPARSE_PAIR_RANGE
    if not lo <= num_pairs <= hi:
        raise ValueError(f"N_s must be in [{lo}, {hi}], got {num_pairs}")
    kr = np.asarray(rigid_points_world, np.float64)
    kd = np.asarray(deformable_points_world, np.float64)
    similarity = _descriptors_at(rigid_cloud, kr, radius) @ _descriptors_at(deformable_cloud, kd, radius).T
    best_d = np.argmax(similarity, axis=1)
    best_r = np.argmax(similarity, axis=0)
    candidates = np.flatnonzero(best_r[best_d] == np.arange(kr.shape[0]))
    if candidates.size < lo:
        candidates = np.argsort(-similarity.max(axis=1), kind="stable")[: 3 * num_pairs]
    chosen = candidates[_fps_order(kr[candidates], min(num_pairs, candidates.size))]
    return _correspondences(chosen, best_d[chosen], kr, kd, rigid_points_body, float("nan"))


def dense_all_correspondences(
    rigid_points_world: np.ndarray,
    deformable_points_world: np.ndarray,
    rigid_points_body: np.ndarray,
    tau: float,
    deformable_embeddings: np.ndarray | None = None,
    target_embeddings: np.ndarray | None = None,
    min_score: float = LOW_CONFIDENCE_THRESHOLD,
) -> sparse.SparseCorrespondences:
    """All confident dense pairs: every K_r point with its nearest K_d point closer than ``tau``.

    Args:
      rigid_points_world: ``(N_r, 3)`` [m] K_r in the demonstration's final state.
      deformable_points_world: ``(N_d, 3)`` [m] K_d in the same state.
      rigid_points_body: ``(N_r, 3)`` [m] K_r in the rigid body frame.
      tau: pair distance threshold [m].
      deformable_embeddings: optional ``(N_d, D)`` unit dense embeddings of the K_d points (on the
        demonstration cloud, ``smdjax.dense.embed``); with ``target_embeddings (M, D)`` of today's
        observed deformable cloud, a pair is kept only if its deformable keypoint's best match there
        scores at least ``min_score`` (cosine).

    Returns:
      :class:`~smdjax.sparse.SparseCorrespondences` with every kept pair, in FPS order of the rigid
      keypoints (the plane triple among the first :data:`PLANE_CANDIDATES`).

    Raises:
      DegenerateKeypointsError: fewer than 3 pairs are left (the message says how many were dropped).
    """
    kr = np.asarray(rigid_points_world, np.float64)
    kd = np.asarray(deformable_points_world, np.float64)
    d2 = ((kr[:, None, :] - kd[None, :, :]) ** 2).sum(-1)
    nearest = np.argmin(d2, axis=1)
    close = np.sqrt(d2[np.arange(kr.shape[0]), nearest]) < tau
    confident = np.ones(kd.shape[0], bool)
    if (deformable_embeddings is None) != (target_embeddings is None):
        raise ValueError("dense_all_correspondences: give both deformable_embeddings and target_embeddings, or neither")
    if deformable_embeddings is not None:
        score = (np.asarray(deformable_embeddings) @ np.asarray(target_embeddings).T).max(axis=1)
        confident = score >= min_score
    keep = np.flatnonzero(close & confident[nearest])
    if keep.size < sparse.SPARSE_PAIR_RANGE[0]:
        raise sparse.DegenerateKeypointsError(
            f"dense_all: {keep.size} pairs left ({int(close.sum())} rigid keypoints within tau={tau:.4f} m, "
            f"{int((close & ~confident[nearest]).sum())} of them dropped for a match score < {min_score})"
        )
    ordered = keep[_fps_order(kr[keep], keep.size)]
    return _correspondences(ordered, nearest[ordered], kr, kd, rigid_points_body, tau)
