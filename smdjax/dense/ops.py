"""Point-cloud operators of PointNet++ in pure JAX: sampling, grouping, interpolation.

No custom ops: everything is ``jax.numpy`` / ``jax.lax`` and jits on CPU and GPU. Clouds are
padded to a fixed size with a validity mask ``(N,)`` bool; padding never influences a valid
output. Batched versions are obtained with ``jax.vmap`` (see :mod:`smdjax.dense.network`).

Centres are sampled either by the exact sequential farthest point sampling of
:func:`smdjax.geometry.farthest_point_sampling` (the only FPS implementation of the package) or by
:func:`blocked_farthest_point_sampling`, which runs that FPS inside compact blocks of the cloud in
parallel (the GPU path: FPS's loop, not arithmetic, bounds the network's latency there).
Distances use the matmul form ``|a|^2 + |b|^2 - 2 a.b`` (no ``(M, N, 3)`` temporary).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from smdjax import geometry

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
    """Exact sequential farthest point sampling: :func:`smdjax.geometry.farthest_point_sampling`."""
    return geometry.farthest_point_sampling(points, num_samples, start_index=start_index, mask=mask)


# Bits per axis of the Morton (Z-order) key that orders a cloud into compact blocks.
MORTON_BITS = 7


def morton_order(points: jax.Array, mask: jax.Array) -> jax.Array:
    """Indices ``(N,)`` sorting valid points of ``points (N, 3)`` along a Z-order curve, padding last.

    Coordinates are quantised to :data:`MORTON_BITS` bits per axis inside the valid points'
    bounding box; ties keep index order (stable sort).
    """
    big = jnp.asarray(1e9, points.dtype)
    lo = jnp.min(jnp.where(mask[:, None], points, big), axis=0)
    hi = jnp.max(jnp.where(mask[:, None], points, -big), axis=0)
    cells = (1 << MORTON_BITS) - 1
    q = jnp.clip((points - lo) / jnp.maximum(hi - lo, 1e-9) * cells, 0, cells).astype(jnp.int32)
    key = jnp.zeros(points.shape[:1], jnp.int32)
    for bit in range(MORTON_BITS):
        for axis in range(3):
            key = key | (((q[:, axis] >> bit) & 1) << (3 * bit + axis))
    key = jnp.where(mask, key, jnp.iinfo(jnp.int32).max)
    return jnp.argsort(key, stable=True).astype(jnp.int32)


def blocked_farthest_point_sampling(
    points: jax.Array, num_samples: int, mask: jax.Array | None = None, blocks: int = 8
) -> jax.Array:
    """Parallel farthest point sampling: FPS inside ``blocks`` compact blocks at once.

    The valid points are ordered along a Z-order curve (:func:`morton_order`) and cut into
    ``blocks`` runs of (nearly) equal count; each run gets ``num_samples / blocks`` samples by the
    exact FPS of :func:`smdjax.geometry.farthest_point_sampling`, all runs side by side
    (``vmap``). The loop is ``blocks`` times shorter than FPS over the whole cloud, which is what
    makes it fast on a GPU (the sequential loop, not arithmetic, bounds FPS there). Samples are
    spread as evenly as FPS's up to the block borders (a sample near a border may lie close to
    one of the next block's); padding is never selected.

    Args:
      points: ``(N, 3)``; num_samples: static, a multiple of ``blocks``; mask: optional ``(N,)``;
      blocks: static number of blocks (1: plain FPS from the first valid point).

    Returns:
      ``(num_samples,)`` int32 indices, block by block.
    """
    n = points.shape[0]
    valid = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
    if num_samples % blocks:
        raise ValueError(f"blocked FPS: num_samples {num_samples} is not a multiple of blocks {blocks}")
    if blocks == 1:
        return farthest_point_sampling(points, num_samples, jnp.argmax(valid).astype(jnp.int32), valid)
    order = morton_order(points, valid)
    count = jnp.maximum(jnp.sum(valid), 1)
    length = -(-n // blocks)
    b = jnp.arange(blocks)[:, None]
    start = b * count // blocks
    stop = (b + 1) * count // blocks
    pos = start + jnp.arange(length)[None, :]
    in_block = pos < jnp.maximum(stop, start + 1)
    idx = order[jnp.clip(pos, 0, n - 1)]  # (blocks, length) indices into points
    per_block = num_samples // blocks
    local = jax.vmap(lambda p, m: farthest_point_sampling(p, per_block, 0, m))(points[idx], in_block)
    return jnp.take_along_axis(idx, local, axis=1).reshape(-1).astype(jnp.int32)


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


def sample_centers(
    points: jax.Array, num_samples: int, mask: jax.Array | None = None, sampler: str = "fps", blocks: int = 8
) -> jax.Array:
    """Centre indices ``(num_samples,)`` int32 into ``points (N, 3)``.

    ``sampler``: ``"fps"`` (exact FPS from the first valid point) or ``"blocked"``
    (:func:`blocked_farthest_point_sampling` with ``min(blocks, num_samples // 8)`` blocks, at
    least 1). Padding (``mask`` False) is never selected; with fewer valid points than
    ``num_samples`` the tail repeats chosen indices.
    """
    valid = jnp.ones(points.shape[:1], bool) if mask is None else jnp.asarray(mask, bool)
    if sampler == "blocked":
        return blocked_farthest_point_sampling(points, num_samples, valid, max(1, min(blocks, num_samples // 8)))
    if sampler != "fps":
        raise ValueError(f"sampler must be 'fps' or 'blocked', got {sampler!r}")
    start = jnp.argmax(valid).astype(jnp.int32)
    return farthest_point_sampling(points, num_samples, start_index=start, mask=valid)


#: Power iterations of :func:`group_normals`.
NORMAL_ITERATIONS = 40


def group_normals(rel: jax.Array, valid: jax.Array, view_dir: jax.Array) -> jax.Array:
    """Unit surface normals ``(M, 3)`` of point groups, oriented towards the viewer.

    Args:
      rel: ``(M, k, 3)`` neighbour offsets from each group's centre; valid: ``(M, k)`` bool;
      view_dir: ``(M, 3)`` unit direction from each centre towards the camera(s).

    Returns:
      The direction of least variance of each group (the covariance's smallest eigenvector),
      signed so that ``n . view_dir >= 0`` (a depth camera sees only surfaces facing it). Found by
      power iteration on ``trace(C) I - C`` started from ``view_dir``: elementwise arithmetic only,
      so the result does not depend on the batch (a batched ``eigh`` did, by its LAPACK path).
    """
    w = valid.astype(rel.dtype)[..., None]
    cnt = jnp.maximum(jnp.sum(w, axis=1), 1.0)
    mean = jnp.sum(rel * w, axis=1) / cnt
    x = (rel - mean[:, None, :]) * w
    cov = jax.lax.stop_gradient(jnp.einsum("mki,mkj->mij", x, x) / cnt[..., None])
    a = jnp.trace(cov, axis1=1, axis2=2)[:, None, None] * jnp.eye(3, dtype=rel.dtype) - cov
    n = view_dir
    for _ in range(NORMAL_ITERATIONS):
        n = jnp.einsum("mij,mj->mi", a, n)
        n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    sign = jnp.where(jnp.sum(n * view_dir, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    return n * sign


def view_directions(points: jax.Array, viewpoints: jax.Array | None) -> jax.Array:
    """Unit directions ``(M, 3)`` from ``points (M, 3)`` towards the mean of the unit directions to
    ``viewpoints (C, 3)`` (same frame); ``None``: straight up (+z, cameras above a table)."""
    if viewpoints is None:
        return jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], points.dtype), points.shape)
    d = viewpoints[None, :, :] - points[:, None, :]
    d = d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
    d = jnp.sum(d, axis=1)
    return d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-9)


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
