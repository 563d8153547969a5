"""Geometry primitives: SE(3) poses, farthest point sampling, nearest neighbours, plane normals.

Conventions (used by every module of smdjax):

* Points are ``(..., 3)`` arrays in metres [m], world frame unless a name says otherwise.
* A pose is a ``(7,)`` array ``[px, py, pz, qx, qy, qz, qw]``: translation [m] then a unit
  quaternion in ``xyzw`` order. This is Warp's ``wp.transform`` layout, so poses cross the Newton
  bridge without reordering. A pose maps body-frame points to the world: ``x_w = R(q) x_b + p``.
* The optimisation tangent space of a pose is a ``(6,)`` vector ``[dp (3) [m], dw (3) [rad]]``;
  :func:`pose_retract` applies it as ``p + dp`` and ``exp(dw) * q`` (world-frame rotation), which is
  smooth at ``delta = 0`` and keeps quaternions unit-norm.

Everything here is a pure ``jax.numpy`` function and jit-able; index outputs are ``int32``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Below this squared norm a rotation vector is treated with its Taylor expansion.
_SMALL_ANGLE_SQ = 1e-12
# Twice a triangle's area below this share of its summed squared edge lengths counts as collinear
# (scale-free; about 10 float32 roundings of the cross product of unit-scale edges).
COLLINEAR_RELATIVE_AREA = 1e-6


# --------------------------------------------------------------------------------------------
# Quaternions (xyzw) and SE(3) poses
# --------------------------------------------------------------------------------------------
def quat_identity(dtype=jnp.float32) -> jax.Array:
    """The identity rotation ``(4,)`` in xyzw order."""
    return jnp.array([0.0, 0.0, 0.0, 1.0], dtype=dtype)


def quat_multiply(q1: jax.Array, q2: jax.Array) -> jax.Array:
    """Hamilton product ``q1 * q2`` of ``(..., 4)`` xyzw quaternions (apply q2 first)."""
    x1, y1, z1, w1 = jnp.moveaxis(q1, -1, 0)
    x2, y2, z2, w2 = jnp.moveaxis(q2, -1, 0)
    return jnp.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=-1,
    )


def quat_conjugate(q: jax.Array) -> jax.Array:
    """Inverse of a unit quaternion ``(..., 4)``."""
    return q * jnp.array([-1.0, -1.0, -1.0, 1.0], dtype=q.dtype)


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)`` (broadcasting)."""
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_from_axis_angle(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Quaternion ``(..., 4)`` for a rotation of ``angle`` [rad] about a unit ``axis (..., 3)``."""
    half = 0.5 * jnp.asarray(angle)[..., None]
    return jnp.concatenate([jnp.sin(half) * axis, jnp.cos(half)], axis=-1)


def quat_exp(rotvec: jax.Array) -> jax.Array:
    """Quaternion of a rotation vector ``(..., 3)`` [rad]; smooth (and differentiable) at zero."""
    theta_sq = jnp.sum(rotvec * rotvec, axis=-1, keepdims=True)
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = jnp.where(small, 1.0, theta_sq)
    theta = jnp.sqrt(safe_sq)
    # sin(theta/2)/theta, with its Taylor series near zero so the gradient stays finite.
    scale = jnp.where(small, 0.5 - theta_sq / 48.0, jnp.sin(0.5 * theta) / theta)
    w = jnp.where(small, 1.0 - theta_sq / 8.0, jnp.cos(0.5 * theta))
    return jnp.concatenate([scale * rotvec, w], axis=-1)


def quat_log(q: jax.Array) -> jax.Array:
    """Rotation vector ``(..., 3)`` [rad] of a unit quaternion ``(..., 4)`` (shortest rotation)."""
    q = jnp.where(q[..., 3:4] < 0.0, -q, q)
    v = q[..., :3]
    s_sq = jnp.sum(v * v, axis=-1, keepdims=True)
    small = s_sq < _SMALL_ANGLE_SQ
    s = jnp.sqrt(jnp.where(small, 1.0, s_sq))
    angle = 2.0 * jnp.arctan2(s, q[..., 3:4])
    scale = jnp.where(small, 2.0 / jnp.maximum(q[..., 3:4], 1e-12), angle / s)
    return scale * v


def quat_to_matrix(q: jax.Array) -> jax.Array:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)``."""
    eye = jnp.eye(3, dtype=q.dtype)
    cols = [quat_rotate(q, jnp.broadcast_to(eye[i], q.shape[:-1] + (3,))) for i in range(3)]
    return jnp.stack(cols, axis=-1)


def quat_angle(q1: jax.Array, q2: jax.Array) -> jax.Array:
    """Angle [rad] of the relative rotation between two unit quaternions, in ``[0, pi]``."""
    d = jnp.abs(jnp.sum(q1 * q2, axis=-1))
    return 2.0 * jnp.arccos(jnp.clip(d, 0.0, 1.0))


def pose_from(position: jax.Array, quat: jax.Array | None = None) -> jax.Array:
    """Assemble a pose ``(..., 7)`` from a position ``(..., 3)`` [m] and an xyzw quaternion."""
    position = jnp.asarray(position, dtype=jnp.float32)
    if quat is None:
        quat = jnp.broadcast_to(quat_identity(position.dtype), position.shape[:-1] + (4,))
    return jnp.concatenate([position, jnp.asarray(quat, position.dtype)], axis=-1)


def pose_identity(dtype=jnp.float32) -> jax.Array:
    """Identity pose ``(7,)``."""
    return jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], dtype=dtype)


def pose_compose(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a * b`` for poses ``(..., 7)``: apply ``b`` then ``a``."""
    p = quat_rotate(a[..., 3:], b[..., :3]) + a[..., :3]
    q = quat_multiply(a[..., 3:], b[..., 3:])
    return jnp.concatenate([p, q], axis=-1)


def pose_inverse(a: jax.Array) -> jax.Array:
    """Inverse of poses ``(..., 7)``."""
    q_inv = quat_conjugate(a[..., 3:])
    return jnp.concatenate([-quat_rotate(q_inv, a[..., :3]), q_inv], axis=-1)


def pose_relative(a: jax.Array, b: jax.Array) -> jax.Array:
    """Pose of ``b`` expressed in the frame of ``a``: ``a^-1 * b``."""
    return pose_compose(pose_inverse(a), b)


def transform_points(pose: jax.Array, points: jax.Array) -> jax.Array:
    """Map body-frame ``points (..., N, 3)`` [m] to the world with ``pose (..., 7)``."""
    return quat_rotate(pose[..., None, 3:], points) + pose[..., None, :3]


def pose_retract(pose: jax.Array, delta: jax.Array) -> jax.Array:
    """Apply a tangent step ``delta (..., 6) = [dp, dw]`` to ``pose (..., 7)`` (see module doc)."""
    q = quat_multiply(quat_exp(delta[..., 3:]), pose[..., 3:])
    return jnp.concatenate([pose[..., :3] + delta[..., :3], q], axis=-1)


def pose_interpolate(a: jax.Array, b: jax.Array, t: jax.Array) -> jax.Array:
    """Interpolate poses: linear in position, geodesic (slerp via log/exp) in rotation; ``t`` in [0, 1]."""
    t = jnp.asarray(t)[..., None]
    rel = quat_multiply(b[..., 3:], quat_conjugate(a[..., 3:]))
    q = quat_multiply(quat_exp(t * quat_log(rel)), a[..., 3:])
    p = (1.0 - t) * a[..., :3] + t * b[..., :3]
    return jnp.concatenate([p, q], axis=-1)


# --------------------------------------------------------------------------------------------
# Sampling and neighbours
# --------------------------------------------------------------------------------------------
def pairwise_sq_distances(a: jax.Array, b: jax.Array) -> jax.Array:
    """Squared distances ``(Na, Nb)`` [m^2] between ``a (Na, 3)`` and ``b (Nb, 3)``."""
    diff = a[:, None, :] - b[None, :, :]
    return jnp.sum(diff * diff, axis=-1)


def farthest_point_sampling(
    points: jax.Array,
    num_samples: int,
    start_index: int | jax.Array = 0,
    mask: jax.Array | None = None,
) -> jax.Array:
    """Farthest point sampling.

    Args:
      points: ``(N, 3)`` [m].
      num_samples: number of indices to return (static).
      start_index: index of the first sample (deterministic for a given value). With a mask it
        must point at a valid entry.
      mask: optional ``(N,)`` bool; ``False`` entries (padding) are never selected.

    Returns:
      ``(num_samples,)`` int32 indices in selection order. Each new sample maximises the distance
      to the samples chosen so far (ties break to the lowest index). If fewer valid points than
      ``num_samples`` exist, the remaining entries repeat already chosen indices.

    Raises:
      ValueError: ``points`` not ``(N, 3)`` with ``N >= 1``, ``num_samples < 1``, ``start_index``
        outside ``[0, N - 1]`` or on a masked entry, or non-finite valid points. Inputs traced by
        ``jit``/``vmap`` have no values to check: the start index and finiteness checks then run
        only where the caller passes concrete arrays (validate at the Python boundary).
    """
    points = jnp.asarray(points)
    _check_fps_inputs(points, num_samples, start_index, mask)
    n = points.shape[0]
    valid = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
    start = jnp.asarray(start_index, jnp.int32)
    inf = jnp.asarray(jnp.inf, points.dtype)

    def body(i, carry):
        indices, min_sq = carry
        last = points[indices[i - 1]]
        d = jnp.sum((points - last) ** 2, axis=-1)
        min_sq = jnp.minimum(min_sq, d)
        candidate = jnp.where(valid, min_sq, -inf)
        indices = indices.at[i].set(jnp.argmax(candidate).astype(jnp.int32))
        return indices, min_sq

    indices = jnp.zeros((num_samples,), jnp.int32).at[0].set(start)
    min_sq = jnp.full((n,), inf, points.dtype)
    indices, _ = jax.lax.fori_loop(1, num_samples, body, (indices, min_sq))
    return indices


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_fps_inputs(points: jax.Array, num_samples, start_index, mask) -> None:
    """The checks of :func:`farthest_point_sampling` (values only where the inputs are concrete)."""
    if points.ndim != 2 or points.shape[0] == 0 or points.shape[1] != 3:
        raise ValueError(f"farthest_point_sampling: points must be (N, 3) with N >= 1, got shape {points.shape}")
    n = points.shape[0]
    if isinstance(num_samples, bool) or not isinstance(num_samples, (int, np.integer)) or num_samples < 1:
        raise ValueError(f"farthest_point_sampling: num_samples must be an integer >= 1, got {num_samples!r}")
    if mask is not None and jnp.shape(mask) != (n,):
        raise ValueError(f"farthest_point_sampling: mask must have shape ({n},), got {jnp.shape(mask)}")
    valid = None if mask is None or not _is_concrete(mask) else np.asarray(mask, bool)
    if _is_concrete(start_index):
        start = np.asarray(start_index)
        if start.ndim != 0 or start.dtype.kind not in "iu":
            raise ValueError(f"farthest_point_sampling: start_index must be an integer, got {start_index!r}")
        if not 0 <= int(start) < n:
            raise ValueError(
                f"farthest_point_sampling: start_index must be in [0, {n - 1}] for {n} points, got {int(start)}"
            )
        if valid is not None and not valid[int(start)]:
            raise ValueError(f"farthest_point_sampling: start_index {int(start)} points at a masked (invalid) entry")
    if _is_concrete(points):
        bad = ~np.all(np.isfinite(np.asarray(points)), axis=1)
        if valid is not None:
            bad &= valid
        if bad.any():
            raise ValueError(
                f"farthest_point_sampling: {int(bad.sum())} of {n} points are not finite (NaN/inf), first at "
                f"row {int(np.argmax(bad))}; FPS would return duplicates"
            )


def knn(query: jax.Array, points: jax.Array, k: int, mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """k nearest neighbours by brute force.

    Args:
      query: ``(M, 3)`` [m]; points: ``(N, 3)`` [m]; k: static count; mask: optional ``(N,)``
        validity of ``points``.

    Returns:
      ``(distances (M, k) [m], indices (M, k) int32)``, nearest first.
    """
    d2 = pairwise_sq_distances(query, points)
    if mask is not None:
        d2 = jnp.where(jnp.asarray(mask, bool)[None, :], d2, jnp.inf)
    neg, idx = jax.lax.top_k(-d2, k)
    return jnp.sqrt(jnp.maximum(-neg, 0.0)), idx.astype(jnp.int32)


def mutual_nearest_neighbors(
    a: jax.Array, b: jax.Array, threshold: float | jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Mutual nearest neighbours between two point sets under a distance threshold.

    For each ``a[i]`` its nearest ``b[j]`` is found; the pair is kept when ``a[i]`` is also the
    nearest point of ``a`` to ``b[j]`` and ``|a[i] - b[j]| < threshold`` (the paper's C).

    Args:
      a: ``(Na, 3)`` [m]; b: ``(Nb, 3)`` [m]; threshold: tau [m].

    Returns:
      ``(keep (Na,) bool, nearest_b (Na,) int32, distance (Na,) [m])``: ``keep[i]`` says whether
      ``(i, nearest_b[i])`` is a mutual pair under the threshold; ``distance`` is to the nearest b.
    """
    d2 = pairwise_sq_distances(a, b)
    nearest_b = jnp.argmin(d2, axis=1).astype(jnp.int32)
    nearest_a = jnp.argmin(d2, axis=0).astype(jnp.int32)
    distance = jnp.sqrt(jnp.take_along_axis(d2, nearest_b[:, None], axis=1)[:, 0])
    mutual = nearest_a[nearest_b] == jnp.arange(a.shape[0], dtype=jnp.int32)
    return mutual & (distance < threshold), nearest_b, distance


# --------------------------------------------------------------------------------------------
# Planes
# --------------------------------------------------------------------------------------------
def safe_norm(x: jax.Array, eps: float = 1e-9, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """``sqrt(|x|^2 + eps^2) - eps``: equals the norm up to O(eps), zero with zero gradient at 0."""
    return jnp.sqrt(jnp.sum(x * x, axis=axis, keepdims=keepdims) + eps * eps) - eps


def plane_cross(p1: jax.Array, p2: jax.Array, p3: jax.Array) -> jax.Array:
    """Unnormalised plane normal ``(p2 - p1) x (p3 - p1)`` ``(..., 3)`` [m^2] (twice the triangle area)."""
    return jnp.cross(p2 - p1, p3 - p1)


def _plane_cross_checked(p1: jax.Array, p2: jax.Array, p3: jax.Array):
    """``(c, |c|^2, sum of squared edge lengths, collinear)`` of a triangle (see :func:`plane_normal`)."""
    c = plane_cross(p1, p2, p3)
    c_sq = jnp.sum(c * c, axis=-1)
    edges = jnp.sum((p2 - p1) ** 2, axis=-1) + jnp.sum((p3 - p2) ** 2, axis=-1) + jnp.sum((p1 - p3) ** 2, axis=-1)
    collinear = c_sq <= (COLLINEAR_RELATIVE_AREA * edges) ** 2
    return c, c_sq, edges, collinear


def plane_normal(p1: jax.Array, p2: jax.Array, p3: jax.Array) -> jax.Array:
    """Unit normal ``(..., 3)`` of the plane through three points (right-hand rule, p1->p2->p3).

    Scale-free: the same triangle gives the same normal at 1 mm and at 1 m. Collinear points have
    no plane; where ``|c| <= COLLINEAR_RELATIVE_AREA * (sum of squared edges)`` (triangle quality
    below ~3.5e-6) the result is the zero vector with a zero gradient instead of NaN. Use
    :func:`triangle_quality` to detect that case.
    """
    c, c_sq, _, collinear = _plane_cross_checked(p1, p2, p3)
    # Double `where`: the unused branch sees a safe input, so no NaN leaks into the gradient.
    inv_norm = jax.lax.rsqrt(jnp.where(collinear, 1.0, c_sq))
    return jnp.where(collinear[..., None], 0.0, c * inv_norm[..., None])


def plane_frame(p1: jax.Array, p2: jax.Array, p3: jax.Array) -> jax.Array:
    """Orthonormal frame ``(..., 3, 3)`` of a triangle, columns ``(e1, e2, e3)``: ``e1`` along p1->p2,
    ``e3`` the :func:`plane_normal`, ``e2 = e3 x e1``. The zero matrix for collinear points (as
    :func:`plane_normal`), so a vector expressed in it vanishes instead of turning NaN."""
    e3 = plane_normal(p1, p2, p3)
    d = p2 - p1
    d_sq = jnp.sum(d * d, axis=-1)
    flat = jnp.all(e3 == 0.0, axis=-1)
    # Double `where` for the same reason as in plane_normal: no NaN reaches the gradient.
    e1 = jnp.where(flat[..., None], 0.0, d * jax.lax.rsqrt(jnp.where(flat, 1.0, d_sq))[..., None])
    e2 = jnp.cross(e3, e1)
    return jnp.stack([e1, e2, e3], axis=-1)


def triangle_quality(p1: jax.Array, p2: jax.Array, p3: jax.Array) -> jax.Array:
    """Scale-free shape quality in ``[0, 1]``: 1 for equilateral, 0 for collinear points.

    ``4 sqrt(3) area / (sum of squared edge lengths)``. Exactly 0 (with a zero gradient, where
    ``|c|`` has none) for the collinear triangles of :func:`plane_normal`: a flat cloth grid makes
    such triples, and one NaN there poisons the whole update.
    """
    _, c_sq, edges, collinear = _plane_cross_checked(p1, p2, p3)
    twice_area = jnp.where(collinear, 0.0, jnp.sqrt(jnp.where(collinear, 1.0, c_sq)))
    return 2.0 * jnp.sqrt(3.0) * twice_area / jnp.where(collinear, 1.0, edges)


def fit_rigid_transform(body_points: jax.Array, world_points: jax.Array) -> jax.Array:
    """Least-squares pose ``(7,)`` mapping ``body_points (N, 3)`` onto ``world_points (N, 3)`` (Kabsch).

    Needs ``N >= 3`` non-collinear points; reflections are excluded.
    """
    p = jnp.asarray(body_points)
    q = jnp.asarray(world_points)
    pc, qc = p.mean(0), q.mean(0)
    h = (p - pc).T @ (q - qc)
    u, _, vt = jnp.linalg.svd(h)
    d = jnp.sign(jnp.linalg.det(vt.T @ u.T))
    rot = vt.T @ jnp.diag(jnp.array([1.0, 1.0, d])) @ u.T
    return jnp.concatenate([qc - rot @ pc, matrix_to_quat(rot)])


def matrix_to_quat(m: jax.Array) -> jax.Array:
    """xyzw unit quaternion of a rotation matrix ``(3, 3)`` (branch on the largest component)."""
    m = jnp.asarray(m)
    t = jnp.trace(m)
    cands = jnp.stack(
        [
            jnp.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1], 1.0 + t]),
            jnp.array([1.0 + m[0, 0] - m[1, 1] - m[2, 2], m[0, 1] + m[1, 0], m[0, 2] + m[2, 0], m[2, 1] - m[1, 2]]),
            jnp.array([m[0, 1] + m[1, 0], 1.0 + m[1, 1] - m[0, 0] - m[2, 2], m[1, 2] + m[2, 1], m[0, 2] - m[2, 0]]),
            jnp.array([m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1.0 + m[2, 2] - m[0, 0] - m[1, 1], m[1, 0] - m[0, 1]]),
        ]
    )
    diag = jnp.array([t, m[0, 0], m[1, 1], m[2, 2]])
    q = cands[jnp.argmax(diag)]
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[3] < 0, -q, q)
