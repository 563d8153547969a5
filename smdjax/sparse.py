"""Sparse correspondences C_sparse (paper section 4.B).

1. Structural keypoints of objects: K_r by farthest point sampling of the rigid object's points
   (N_r in [20, 100]); K_d the deformable's N_d in [40, 200] skeleton points (the procedural
   template skeleton of the cloth family, or the dense model's transfer of it).
2. Structural keypoints of interactions: with both objects placed by the demonstration's final
   relative pose, keep the pairs (k_r, k_d) that are mutual nearest neighbours closer than tau,
   then farthest point sampling down to N_s in [3, 6] pairs.

The first three pairs of the FPS order define the planes of the directional cost; see
:func:`smdjax.costs.orientation_cost` for the policy on near-collinear triples.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from . import geometry

RIGID_KEYPOINT_RANGE = (20, 100)
DEFORMABLE_KEYPOINT_RANGE = (40, 200)
SPARSE_PAIR_RANGE = (3, 6)
# Minimum triangle quality (smdjax.geometry.triangle_quality) of the plane triples.
MIN_PLANE_QUALITY = 0.05


class DegenerateKeypointsError(ValueError):
    """Keypoints cannot define the sparse correspondences (too few pairs, collinear planes)."""


@dataclasses.dataclass(frozen=True)
class SparseCorrespondences:
    """C_sparse: ``N_s`` keypoint pairs.

    Attributes:
      rigid_indices: ``(N_s,)`` indices into K_r.
      deformable_indices: ``(N_s,)`` indices into K_d.
      rigid_body_points: ``(N_s, 3)`` [m] the rigid keypoints in the rigid body frame, so
        ``k_r = phi_r(P_ee)`` is a rigid transform of the end-effector pose.
      demo_distances: ``(N_s,)`` [m] pair distances in the demonstration's final state.
      tau: the distance threshold used [m].
      plane_order: ``(3,)`` positions (into the N_s pairs) of the triple spanning the planes.
    """

    rigid_indices: np.ndarray
    deformable_indices: np.ndarray
    rigid_body_points: np.ndarray
    demo_distances: np.ndarray
    tau: float
    plane_order: np.ndarray

    @property
    def num_pairs(self) -> int:
        return int(self.rigid_indices.shape[0])


def rigid_keypoints(points: np.ndarray, num_keypoints: int = 40, start_index: int = 0) -> np.ndarray:
    """K_r: indices ``(N_r,)`` of ``points (N, 3)`` by farthest point sampling."""
    lo, hi = RIGID_KEYPOINT_RANGE
    if not lo <= num_keypoints <= hi:
        raise ValueError(f"sparse.num_rigid_keypoints (N_r) must be in [{lo}, {hi}], got {num_keypoints}")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[0] < num_keypoints or not np.all(np.isfinite(points)):
        raise DegenerateKeypointsError(
            f"rigid point cloud of shape {points.shape} cannot give {num_keypoints} keypoints (need finite points)"
        )
    return np.asarray(geometry.farthest_point_sampling(jnp.asarray(points), num_keypoints, start_index))


def check_deformable_keypoints(skeleton: np.ndarray) -> np.ndarray:
    """Validate K_d's count (N_d in [40, 200])."""
    lo, hi = DEFORMABLE_KEYPOINT_RANGE
    if not lo <= len(skeleton) <= hi:
        raise ValueError(f"N_d must be in [{lo}, {hi}], got {len(skeleton)}")
    return np.asarray(skeleton)


def sparse_correspondences(
    rigid_points_world: np.ndarray,
    deformable_points_world: np.ndarray,
    rigid_points_body: np.ndarray,
    tau: float,
    num_pairs: int = 4,
) -> SparseCorrespondences:
    """Build C_sparse from K_r and K_d placed by the demonstration's final relative pose.

    Args:
      rigid_points_world: ``(N_r, 3)`` [m] K_r in the final demonstration state.
      deformable_points_world: ``(N_d, 3)`` [m] K_d in the same frame.
      rigid_points_body: ``(N_r, 3)`` [m] K_r in the rigid body frame.
      tau: distance threshold [m].
      num_pairs: N_s in [3, 6].

    Raises:
      ValueError: ``tau`` or ``num_pairs`` out of range, or a keypoint set that is not ``(N, 3)``
        of finite values (the message names the set and the first bad row).
      DegenerateKeypointsError: fewer than 3 mutual pairs under tau (the message names tau and
        the closest distance found), or every candidate triple is collinear.
    """
    lo, hi = SPARSE_PAIR_RANGE
    if isinstance(num_pairs, bool) or not isinstance(num_pairs, (int, np.integer)) or not lo <= num_pairs <= hi:
        raise ValueError(f"sparse.num_pairs (N_s) must be an integer in [{lo}, {hi}], got {num_pairs!r}")
    if isinstance(tau, bool) or not isinstance(tau, (int, float, np.integer, np.floating)) or not 0 < tau < np.inf:
        raise ValueError(f"sparse.tau must be a finite distance > 0 [m], got {tau!r}")
    _check_keypoint_set("rigid_points_world (K_r in the demonstration's final state)", rigid_points_world)
    _check_keypoint_set("deformable_points_world (K_d in the demonstration's final state)", deformable_points_world)
    _check_keypoint_set("rigid_points_body (K_r in the rigid body frame)", rigid_points_body)
    if np.shape(rigid_points_body) != np.shape(rigid_points_world):
        raise ValueError(
            f"rigid_points_body {np.shape(rigid_points_body)} and rigid_points_world "
            f"{np.shape(rigid_points_world)} must hold the same keypoints"
        )
    kr = jnp.asarray(rigid_points_world, jnp.float32)
    kd = jnp.asarray(deformable_points_world, jnp.float32)
    keep, nearest_d, dist = (np.asarray(x) for x in geometry.mutual_nearest_neighbors(kr, kd, tau))
    candidates = np.flatnonzero(keep)
    if candidates.size < lo:
        raise DegenerateKeypointsError(
            f"only {candidates.size} mutual keypoint pairs closer than tau={tau:.4f} m (need >= {lo}); "
            f"the closest rigid-deformable keypoint distance is {dist.min():.4f} m: raise sparse.tau "
            "or check the demonstration's final relative pose"
        )
    n = min(num_pairs, candidates.size)
    chosen = np.asarray(geometry.farthest_point_sampling(kr[candidates], n, 0))
    rigid_idx = candidates[chosen]
    deform_idx = nearest_d[rigid_idx]
    plane_order = best_plane_triple(np.asarray(kr)[rigid_idx], np.asarray(kd)[deform_idx])
    return SparseCorrespondences(
        rigid_indices=rigid_idx.astype(np.int32),
        deformable_indices=deform_idx.astype(np.int32),
        rigid_body_points=np.asarray(rigid_points_body)[rigid_idx],
        demo_distances=dist[rigid_idx],
        tau=float(tau),
        plane_order=plane_order,
    )


def _check_keypoint_set(name: str, points) -> None:
    """Raise a ValueError naming ``name`` unless ``points`` is a non-empty ``(N, 3)`` finite array."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[0] == 0 or points.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array with N >= 1 [m], got shape {points.shape}")
    bad = ~np.all(np.isfinite(points), axis=1)
    if bad.any():
        raise ValueError(
            f"{name} has {int(bad.sum())} non-finite (NaN/inf) keypoint(s) of {points.shape[0]}, first at row "
            f"{int(np.argmax(bad))}: {points[int(np.argmax(bad))].tolist()}; the demonstration or its observation "
            "produced invalid positions"
        )


def best_plane_triple(rigid: np.ndarray, deformable: np.ndarray) -> np.ndarray:
    """Indices of the triple (FPS order first) whose two triangles are both well shaped.

    The paper uses the first three FPS-selected pairs; if that triple is (nearly) collinear on
    either object we take the triple maximising the worse of the two triangle qualities.
    """
    from itertools import combinations

    n = rigid.shape[0]
    best, best_q = None, -1.0
    for triple in combinations(range(n), 3):
        q = min(
            float(geometry.triangle_quality(*[jnp.asarray(rigid[i]) for i in triple])),
            float(geometry.triangle_quality(*[jnp.asarray(deformable[i]) for i in triple])),
        )
        if triple == (0, 1, 2) and q >= MIN_PLANE_QUALITY:
            return np.array(triple, np.int32)
        if q > best_q:
            best, best_q = triple, q
    if best_q < MIN_PLANE_QUALITY:
        raise DegenerateKeypointsError(
            f"all keypoint triples are nearly collinear (best triangle quality {best_q:.3f} < "
            f"{MIN_PLANE_QUALITY}); the directional constraint needs a plane: use more pairs (sparse.num_pairs)"
        )
    return np.array(best, np.int32)
