"""Point-cloud operators of PointNet++ in pure JAX: sampling, grouping, interpolation.

No custom ops: everything is ``jax.numpy`` / ``jax.lax`` and jits on CPU and GPU. Clouds are
padded to a fixed size with a validity mask ``(N,)`` bool; padding never influences a valid
output. Batched versions are obtained with ``jax.vmap`` (see :mod:`smdjax.dense.network`).

Farthest point sampling has the semantics of :func:`smdjax.geometry.farthest_point_sampling`
(same start, same tie-breaking, same masking; the tests check the indices are identical) but a
structure-of-arrays loop body that carries the last chosen point: about 10x faster on CPU, which
matters because FPS over the input cloud is the sequential part of the network. Distances use the
matmul form ``|a|^2 + |b|^2 - 2 a.b`` (no ``(M, N, 3)`` temporary).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Added to interpolation distances [normalised units] so a coincident point gets a finite weight.
INTERP_EPS = 1e-8


def sq_distances(a: jax.Array, b: jax.Array) -> jax.Array:
    """Squared distances ``(Na, Nb)`` between ``a (Na, 3)`` and ``b (Nb, 3)`` (matmul form, >= 0)."""
    d2 = jnp.sum(a * a, axis=-1)[:, None] + jnp.sum(b * b, axis=-1)[None, :] - 2.0 * (a @ b.T)
    return jnp.maximum(d2, 0.0)


def farthest_point_sampling(
    points: jax.Array,
    num_samples: int,
    start_index: int | jax.Array = 0,
    mask: jax.Array | None = None,
) -> jax.Array:
    """Farthest point sampling ``(num_samples,)`` int32, identical to the geometry module's.

    Args:
      points: ``(N, 3)``; num_samples: static count; start_index: first sample (must be valid);
      mask: optional ``(N,)`` bool, ``False`` entries are never selected.
    """
    n = points.shape[0]
    valid = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    start = jnp.asarray(start_index, jnp.int32)
    neg_inf = jnp.asarray(-jnp.inf, points.dtype)

    def body(carry, _):
        min_sq, last = carry
        d = (x - last[0]) ** 2 + (y - last[1]) ** 2 + (z - last[2]) ** 2
        min_sq = jnp.minimum(min_sq, d)
        j = jnp.argmax(jnp.where(valid, min_sq, neg_inf)).astype(jnp.int32)
        return (min_sq, points[j]), j

    init = (jnp.full((n,), jnp.inf, points.dtype), points[start])
    _, rest = jax.lax.scan(body, init, None, length=num_samples - 1)
    return jnp.concatenate([start[None], rest]).astype(jnp.int32)


@jax.custom_vjp
def take_rows(features: jax.Array, indices: jax.Array) -> jax.Array:
    """``features[indices]`` for ``features (N, C)`` and int ``indices (...)`` -> ``(..., C)``.

    Same values as plain indexing; the backward pass is a one-hot matrix product instead of a
    scatter-add, which XLA runs serially on CPU (it made the backward pass ~5x the forward).
    """
    return features[indices]


def _take_rows_fwd(features, indices):
    return features[indices], (indices, features.shape[0])


def _take_rows_bwd(res, g):
    indices, n = res
    flat = indices.reshape(-1)
    one_hot = (flat[:, None] == jnp.arange(n, dtype=flat.dtype)[None, :]).astype(g.dtype)
    grad = one_hot.T @ g.reshape(flat.shape[0], -1)
    return grad, None


take_rows.defvjp(_take_rows_fwd, _take_rows_bwd)


def sample_centers(points: jax.Array, num_samples: int, mask: jax.Array | None = None) -> jax.Array:
    """FPS indices ``(num_samples,)`` int32 into ``points (N, 3)``, starting at the first valid point.

    Padding (``mask`` False) is never selected; with fewer valid points than ``num_samples`` the
    tail repeats chosen indices.
    """
    valid = jnp.ones(points.shape[:1], bool) if mask is None else jnp.asarray(mask, bool)
    start = jnp.argmax(valid).astype(jnp.int32)
    return farthest_point_sampling(points, num_samples, start_index=start, mask=valid)


def ball_query(
    centers: jax.Array,
    points: jax.Array,
    radius: float,
    num_neighbors: int,
    mask: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """PointNet++ ball query: the first ``num_neighbors`` points (in index order) within ``radius``.

    Args:
      centers: ``(M, 3)``; points: ``(N, 3)`` (same units as ``radius``); radius: ball radius;
      num_neighbors: k (static, ``k <= N``); mask: optional ``(N,)`` validity of ``points``.

    Returns:
      ``(indices (M, k) int32, valid (M, k) bool)``. Slots beyond the number of points found are
      filled with the first found index and marked invalid (the reference CUDA op repeats the first
      index; the flag lets max-pooling ignore repeats and empty balls). An empty ball gives all
      slots invalid and index 0.
    """
    n = points.shape[0]
    within = sq_distances(centers, points) < radius * radius
    if mask is not None:
        within = within & jnp.asarray(mask, bool)[None, :]
    # count[m, i] = number of in-ball points among points[: i + 1]; the j-th found point (j >= 1)
    # is the first index where the count reaches j (binary search on a monotone row).
    count = jnp.cumsum(within, axis=1, dtype=jnp.int32)
    slots = jnp.arange(1, num_neighbors + 1, dtype=jnp.int32)
    indices = jax.vmap(lambda row: jnp.searchsorted(row, slots, side="left", method="scan"))(count)
    valid = indices < n
    indices = jnp.where(valid, indices, 0).astype(jnp.int32)
    first = indices[:, :1]
    indices = jnp.where(valid, indices, first)
    return indices, valid


def three_nn_interpolate(
    query: jax.Array,
    points: jax.Array,
    features: jax.Array,
    mask: jax.Array | None = None,
) -> jax.Array:
    """Inverse-distance interpolation of ``features`` from the 3 nearest ``points`` to ``query``.

    Args:
      query: ``(M, 3)``; points: ``(N, 3)`` with ``N >= 3``; features: ``(N, C)``;
      mask: optional ``(N,)`` validity of ``points`` (needs at least one valid point).

    Returns:
      ``(M, C)``: ``sum_j w_j f_j / sum_j w_j`` with ``w_j = 1 / (d_j + INTERP_EPS)`` over the three
      nearest valid points (Euclidean distance ``d_j``). Invalid neighbours get weight 0, so with
      one or two valid points the result is their weighted mean.
    """
    d2 = sq_distances(query, points)
    if mask is not None:
        d2 = jnp.where(jnp.asarray(mask, bool)[None, :], d2, jnp.inf)
    neg, idx = jax.lax.top_k(-d2, 3)
    dist = jnp.sqrt(jnp.maximum(-neg, 0.0))
    weight = jnp.where(jnp.isfinite(dist), 1.0 / (dist + INTERP_EPS), 0.0)
    weight = weight / jnp.maximum(jnp.sum(weight, axis=-1, keepdims=True), 1e-30)
    return jnp.einsum("mk,mkc->mc", weight, take_rows(features, idx))


def normalize_cloud(
    points: jax.Array, mask: jax.Array | None = None, planar: bool = False
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Centre a cloud on its (masked) centroid and scale it into the unit ball.

    Args:
      points: ``(N, 3)`` [m]; mask: optional ``(N,)``; planar: project onto the XY plane first
        (``z := 0``, the paper's ``Pi_xy``), for the planar teacher.

    Returns:
      ``(normalised (N, 3), centroid (3,) [m], scale () [m])`` with ``normalised = (p - c) / scale``
      and ``scale`` the largest distance of a valid point from the centroid. Padding maps to 0.
    """
    if planar:
        points = points * jnp.array([1.0, 1.0, 0.0], points.dtype)
    valid = jnp.ones(points.shape[:1], bool) if mask is None else jnp.asarray(mask, bool)
    w = valid.astype(points.dtype)[:, None]
    centroid = jnp.sum(points * w, axis=0) / jnp.maximum(jnp.sum(w), 1.0)
    centred = (points - centroid) * w
    scale = jnp.maximum(jnp.max(jnp.linalg.norm(centred, axis=-1)), 1e-6)
    return centred / scale, centroid, scale


def principal_frame(points: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Rotate a centred cloud ``(N, 3)`` into its principal axes (a rotation-invariant frame).

    Axes are the covariance eigenvectors, largest variance first; each of the first two is
    oriented so the third moment of the coordinates along it is positive, and the third is their
    cross product (a proper rotation). Returns the rotated ``(N, 3)`` cloud (padding stays 0).
    Symmetric shapes leave the orientation ambiguous; training augments with random rotations.
    """
    valid = jnp.ones(points.shape[:1], bool) if mask is None else jnp.asarray(mask, bool)
    w = valid.astype(points.dtype)[:, None]
    x = points * w
    cov = (x.T @ x) / jnp.maximum(jnp.sum(w), 1.0)
    _, vecs = jnp.linalg.eigh(cov)  # ascending eigenvalues
    e1, e2 = vecs[:, 2], vecs[:, 1]
    e1 = e1 * jnp.where(jnp.sum((x @ e1) ** 3) < 0, -1.0, 1.0)
    e2 = e2 * jnp.where(jnp.sum((x @ e2) ** 3) < 0, -1.0, 1.0)
    rot = jax.lax.stop_gradient(jnp.stack([e1, e2, jnp.cross(e1, e2)], axis=1))
    return (x @ rot) * w
