"""Keypoint constraint costs of the paper (section 4.C), as jit-compiled JAX functions.

* Positional: ``c_pos = 1/N_s sum_i |k_r^i - k_d^i|`` [m].
* Directional: ``c_ori = arccos(n_r . n_d)`` [rad], with ``n = (k2 - k1) x (k3 - k1) / |...|`` on each
  object for the three plane keypoints.

Directional target (an option beyond the paper): the paper's ``c_ori`` is zero when the two planes
are parallel, but in a demonstration they rarely are (the rigid keypoints' plane is 2-15 deg off
the deformable keypoints' in the four tasks' demonstrations), so minimising it turns the tool away
from the demonstrated relative orientation. With a ``plane_target`` ``u (3,)``, the rigid normal's
coordinates in the deformable triangle's frame (:func:`smdjax.geometry.plane_frame`) at the
demonstration's end (:func:`demonstration_plane_target`), the cost is the angle between ``n_r`` and
``F_d u``: zero in the demonstrated relative orientation. ``u = (0, 0, 1)`` is the paper's cost.

Positional target (the same idea for ``c_pos``): the paper's ``c_pos`` pulls each rigid keypoint onto
its deformable one, though in a demonstration the pairs are up to ``tau`` apart, and pairs on
opposite sides of the tool (a racket between a bag's two layers) pull it in opposite directions.
With ``pair_offsets`` ``o (N_s, 3)``, each pair's demonstrated offset ``k_r - k_d`` in the deformable
triangle's frame (:func:`demonstration_pair_offsets`), ``c_pos`` is the mean distance of ``k_r`` to
``k_d + F_d o``: zero in the demonstrated relative position.

Numerics (both values equal the paper's equations up to O(eps)):

* distances use ``safe_norm`` so the gradient is finite (zero) at zero distance;
* the angle is evaluated as ``atan2(|n_r x n_d|, n_r . n_d)`` of the unit normals
  (:func:`smdjax.geometry.plane_normal`), which equals ``arccos(n_r . n_d)`` but has finite
  gradients at parallel and anti-parallel normals, where ``arccos`` has an infinite derivative.
  Normalising first makes the angle scale-free: triangles with 1 mm legs give the same angle as
  triangles with 1 m legs (an epsilon on the unnormalised vectors, in m^4, would bias small ones).

Near-collinear policy: a triple is chosen at construction time so both triangles have quality
>= ``smdjax.sparse.MIN_PLANE_QUALITY`` (else an error). At run time a triangle can still collapse
(the cloth folds): then its normal is meaningless, so ``orientation_cost`` is multiplied by a
confidence ``g = smoothstep(quality / COLLINEAR_QUALITY)`` of the worse triangle, which fades the
directional term out (to zero at collinear points) instead of feeding noise to the optimiser.
``orientation_confidence`` returns that factor so callers can report it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import geometry

# Safe-norm epsilon for distances [m] and for the sine between unit normals [].
DISTANCE_EPS = 1e-9
SINE_EPS = 1e-12
# Triangle quality below which the directional cost fades out (see module docstring).
COLLINEAR_QUALITY = 0.05


@jax.jit
def position_cost(rigid_keypoints: jax.Array, deformable_keypoints: jax.Array) -> jax.Array:
    """c_pos [m]: mean distance of ``(N_s, 3)`` rigid and deformable keypoint pairs [m] (``N_s >= 1``)."""
    if (
        rigid_keypoints.shape != deformable_keypoints.shape
        or rigid_keypoints.ndim != 2
        or rigid_keypoints.shape[0] == 0
    ):
        raise ValueError(
            "position_cost needs rigid and deformable keypoints of one shape (N_s, 3) with N_s >= 1 pairs, got "
            f"{rigid_keypoints.shape} and {deformable_keypoints.shape}"
        )
    return jnp.mean(geometry.safe_norm(rigid_keypoints - deformable_keypoints, eps=DISTANCE_EPS))


def _angle_between_normals(n_r: jax.Array, n_d: jax.Array) -> jax.Array:
    """Angle [rad] in ``[0, pi]`` between unit normals ``(3,)``; 0 where either is the zero vector."""
    sine = geometry.safe_norm(jnp.cross(n_r, n_d), eps=SINE_EPS)
    cosine = jnp.dot(n_r, n_d)
    # Unit vectors have sine^2 + cosine^2 = 1, so sine + |cosine| >= 1. A zero normal (collinear
    # keypoints, see geometry.plane_normal) leaves atan2(0, 0), whose gradient is NaN; the angle is
    # meaningless there and the confidence fades it out, so return 0 with a zero gradient (double
    # `where`, so the unused branch sees safe inputs).
    degenerate = sine + jnp.abs(cosine) < 0.5
    angle = jnp.arctan2(jnp.where(degenerate, 0.0, sine), jnp.where(degenerate, 1.0, cosine))
    return jnp.where(degenerate, 0.0, angle)


def orientation_confidence(rigid_plane: jax.Array, deformable_plane: jax.Array) -> jax.Array:
    """Weight in [0, 1] of the directional cost from the worse of the two ``(3, 3)`` triangles."""
    q = jnp.minimum(geometry.triangle_quality(*rigid_plane), geometry.triangle_quality(*deformable_plane))
    x = jnp.clip(q / COLLINEAR_QUALITY, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _target_normal(deformable_plane: jax.Array, plane_target: jax.Array | None) -> jax.Array:
    """The normal ``(3,)`` the rigid plane's should match: ``n_d`` (paper) or ``F_d u`` (module docstring)."""
    if plane_target is None:
        return geometry.plane_normal(*deformable_plane)
    return geometry.plane_frame(*deformable_plane) @ plane_target


@jax.jit
def orientation_angle(
    rigid_plane: jax.Array, deformable_plane: jax.Array, plane_target: jax.Array | None = None
) -> jax.Array:
    """Raw ``arccos(n_r . n_d)`` [rad] for ``(3, 3)`` plane keypoints (rows k1, k2, k3); with
    ``plane_target (3,)`` the angle to ``F_d u`` instead (module docstring)."""
    return _angle_between_normals(geometry.plane_normal(*rigid_plane), _target_normal(deformable_plane, plane_target))


@jax.jit
def orientation_cost(
    rigid_plane: jax.Array, deformable_plane: jax.Array, plane_target: jax.Array | None = None
) -> jax.Array:
    """c_ori [rad] with the near-collinear fade-out (module docstring)."""
    angle = orientation_angle(rigid_plane, deformable_plane, plane_target)
    return angle * orientation_confidence(rigid_plane, deformable_plane)


def demonstration_pair_offsets(
    rigid_keypoints: np.ndarray, deformable_keypoints: np.ndarray, plane_order: np.ndarray
) -> np.ndarray:
    """``o (N_s, 3)`` [m]: each pair's ``k_r - k_d`` in the frame of the deformable plane triple
    ``plane_order (3,)``, for ``(N_s, 3)`` keypoints [m] of the demonstration's final state (module docstring).

    Raises:
      ValueError: the deformable plane triple is collinear.
    """
    kr, kd = np.asarray(rigid_keypoints, np.float64), np.asarray(deformable_keypoints, np.float64)
    plane = kd[np.asarray(plane_order)]
    if not float(geometry.triangle_quality(*jnp.asarray(plane))) > 0.0:
        raise ValueError("demonstration_pair_offsets needs a non-collinear deformable plane triple (3, 3) [m]")
    frame = np.asarray(geometry.plane_frame(*jnp.asarray(plane)), np.float64)
    return ((kr - kd) @ frame).astype(np.float32)


def demonstration_plane_target(rigid_plane: np.ndarray, deformable_plane: np.ndarray) -> np.ndarray:
    """``u (3,)``: the unit rigid normal in the deformable triangle's frame, for ``(3, 3)`` plane
    keypoints [m] of the demonstration's final state (module docstring).

    Raises:
      ValueError: either triangle is collinear (no plane, so no relative orientation to keep).
    """
    rigid_plane, deformable_plane = (np.asarray(x, np.float64) for x in (rigid_plane, deformable_plane))
    quality = min(float(geometry.triangle_quality(*jnp.asarray(p))) for p in (rigid_plane, deformable_plane))
    if not quality > 0.0:
        raise ValueError("demonstration_plane_target needs two non-collinear triangles (3, 3) [m]")
    n_r = np.asarray(geometry.plane_normal(*jnp.asarray(rigid_plane)), np.float64)
    frame = np.asarray(geometry.plane_frame(*jnp.asarray(deformable_plane)), np.float64)
    u = frame.T @ n_r
    return (u / np.linalg.norm(u)).astype(np.float32)


@jax.jit
def keypoint_cost(
    rigid_keypoints: jax.Array,
    deformable_keypoints: jax.Array,
    plane_order: jax.Array,
    w_pos: float | jax.Array = 1.0,
    w_ori: float | jax.Array = 0.1,
    plane_target: jax.Array | None = None,
    pair_offsets: jax.Array | None = None,
) -> tuple[jax.Array, dict]:
    """``w_pos c_pos + w_ori c_ori`` for ``(N_s, 3)`` keypoint pairs; ``plane_order (3,)`` picks the plane
    triple; ``plane_target (3,)`` and ``pair_offsets (N_s, 3)`` [m]: the directional and positional
    targets (module docstring; None: the paper's).

    Returns ``(cost, {"c_pos": [m], "c_ori": [rad], "ori_confidence": []})``.
    """
    rp, dp = rigid_keypoints[plane_order], deformable_keypoints[plane_order]
    targets = deformable_keypoints
    if pair_offsets is not None:
        targets = deformable_keypoints + pair_offsets @ geometry.plane_frame(*dp).T
    c_pos = position_cost(rigid_keypoints, targets)
    c_ori = orientation_cost(rp, dp, plane_target)
    return w_pos * c_pos + w_ori * c_ori, {
        "c_pos": c_pos,
        "c_ori": c_ori,
        "ori_confidence": orientation_confidence(rp, dp),
    }
