"""Losses of the dense model (paper appendix "Training Details of 3D-UnigarmentManip").

All functions take unit-norm embeddings (scores are dot products in ``[-1, 1]``), are pure and
jit-able, and average over the valid entries only (0 when nothing is valid).

* :func:`distill_loss`: ``L_distill = || F3D - F2D ||^2`` per point, averaged over valid points.
* :func:`info_nce`: the InfoNCE of L_CD (cross-deformation) and L_CO (cross-object),
  ``-log( exp(f_p . f_p' / tau) / sum_i exp(f_p . f_i / tau) )``; the sum runs over the positive
  and the ``m`` negatives (the usual InfoNCE normalisation, so the loss is >= 0).
* :func:`c2f_loss`: the coarse-to-fine loss L_C2F with hard negatives (score above ``alpha`` and
  canonical distance above ``beta`` from the true match), each weighted by that distance
  ``d_i``: ``-log( exp(s+/tau) / (exp(s+/tau) + sum_i d_i exp(s_i/tau)) )``; the positive is kept in
  the denominator as in :func:`info_nce` so a query without hard negatives costs 0.
* :func:`layer_offset_loss` (added to the paper's recipe): the mean distance between the predicted
  and true offsets from each observed point to the other layer, in units of ``scale`` [m].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _masked_mean(values: jax.Array, valid: jax.Array) -> jax.Array:
    w = valid.astype(values.dtype)
    return jnp.sum(values * w) / jnp.maximum(jnp.sum(w), 1.0)


def distill_loss(student: jax.Array, teacher: jax.Array, mask: jax.Array) -> jax.Array:
    """``mean_{valid n} sum_d (student[n, d] - teacher[n, d])^2``.

    Args:
      student: ``(..., N, D)`` 3D-network embeddings; teacher: ``(..., N, D)`` planar-teacher
        embeddings (treated as constants: wrap in ``stop_gradient`` upstream or here);
      mask: ``(..., N)`` bool.
    """
    sq = jnp.sum((student - jax.lax.stop_gradient(teacher)) ** 2, axis=-1)
    return _masked_mean(sq, mask)


def info_nce(
    query: jax.Array,
    positive: jax.Array,
    negatives: jax.Array,
    valid: jax.Array,
    negative_valid: jax.Array,
    temperature: float,
) -> jax.Array:
    """InfoNCE over queries with one positive and ``m`` negatives each.

    Args:
      query: ``(Q, D)`` f_p; positive: ``(Q, D)`` f_p'; negatives: ``(Q, m, D)`` f_{p_i'};
      valid: ``(Q,)`` which queries count; negative_valid: ``(Q, m)`` which negatives count;
      temperature: tau.

    Returns:
      Scalar mean loss over valid queries.
    """
    pos = jnp.sum(query * positive, axis=-1) / temperature
    neg = jnp.einsum("qd,qmd->qm", query, negatives) / temperature
    neg = jnp.where(negative_valid, neg, -jnp.inf)
    logits = jnp.concatenate([pos[:, None], neg], axis=1)
    loss = jax.nn.logsumexp(logits, axis=1) - pos
    return _masked_mean(loss, valid)


def c2f_loss(
    query: jax.Array,
    positive: jax.Array,
    target: jax.Array,
    target_canonical: jax.Array,
    positive_canonical: jax.Array,
    target_mask: jax.Array,
    valid: jax.Array,
    alpha: float,
    beta: float,
    temperature: float,
    num_hard: int,
) -> jax.Array:
    """Distance-weighted hard-negative contrastive loss L_C2F.

    Args:
      query: ``(Q, D)`` f_p; positive: ``(Q, D)`` embedding of the true match p';
      target: ``(M, D)`` embeddings of the target cloud; target_canonical: ``(M, C)`` canonical
        (template) coordinates of the target points; positive_canonical: ``(Q, C)`` those of p';
      target_mask: ``(M,)``; valid: ``(Q,)``; alpha: score threshold; beta: canonical-distance
        threshold; temperature: tau; num_hard: r, the most hard negatives kept per query (those of
        highest score; static).

    Returns:
      Scalar mean loss over valid queries (a query without hard negatives contributes 0).
    """
    scores = query @ target.T  # (Q, M)
    dist = jnp.sqrt(jnp.maximum(jnp.sum((positive_canonical[:, None, :] - target_canonical[None, :, :]) ** 2, -1), 0.0))
    hard = (jax.lax.stop_gradient(scores) > alpha) & (dist > beta) & target_mask[None, :]
    key = jnp.where(hard, jax.lax.stop_gradient(scores), -jnp.inf)
    _, idx = jax.lax.top_k(key, num_hard)
    picked = jnp.take_along_axis(hard, idx, axis=1)
    s_hard = jnp.take_along_axis(scores, idx, axis=1) / temperature
    d_hard = jnp.take_along_axis(dist, idx, axis=1)
    pos = jnp.sum(query * positive, axis=-1) / temperature
    # log(exp(pos) + sum_i d_i exp(s_i)) with the weights inside the exponent for stability.
    weighted = jnp.where(picked, s_hard + jnp.log(jnp.maximum(d_hard, 1e-12)), -jnp.inf)
    denom = jax.nn.logsumexp(jnp.concatenate([pos[:, None], weighted], axis=1), axis=1)
    return _masked_mean(denom - pos, valid)


def layer_offset_loss(predicted: jax.Array, true: jax.Array, mask: jax.Array, scale: float) -> jax.Array:
    """``mean_{valid n} || predicted[n] - true[n] || / scale``.

    Args:
      predicted, true: ``(..., N, 3)`` [m] offsets from each point to the other layer's surface;
      mask: ``(..., N)`` bool; scale: [m], the error that costs 1 (about the largest layer gap).
    """
    err = jnp.sqrt(jnp.sum((predicted - true) ** 2, axis=-1) + 1e-12) / scale
    return _masked_mean(err, mask)
