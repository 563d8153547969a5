"""smdjax.dense.losses against values computed by hand on tiny inputs."""

import math

import jax.numpy as jnp
import numpy as np

from smdjax.dense import losses

RTOL = 1e-5


def test_distill_loss_hand_value():
    student = jnp.array([[1.0, 0.0], [0.0, 1.0]])
    teacher = jnp.array([[0.0, 1.0], [0.0, 1.0]])
    # squared distances per point: 2 and 0
    assert math.isclose(float(losses.distill_loss(student, teacher, jnp.array([True, True]))), 1.0, rel_tol=RTOL)
    assert math.isclose(float(losses.distill_loss(student, teacher, jnp.array([True, False]))), 2.0, rel_tol=RTOL)
    assert float(losses.distill_loss(student, teacher, jnp.array([False, False]))) == 0.0


def test_info_nce_hand_value():
    q = jnp.array([[1.0, 0.0]])
    pos = jnp.array([[0.6, 0.8]])  # score 0.6
    neg = jnp.array([[[0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]]])  # scores 0, -1, (1: masked out)
    tau = 0.5
    expected = math.log(math.exp(0.6 / tau) + math.exp(0.0) + math.exp(-1.0 / tau)) - 0.6 / tau
    got = losses.info_nce(q, pos, neg, jnp.array([True]), jnp.array([[True, True, False]]), tau)
    assert math.isclose(float(got), expected, rel_tol=RTOL)
    # An invalid query does not count.
    q2 = jnp.concatenate([q, q])
    got2 = losses.info_nce(
        q2, jnp.concatenate([pos, -pos]), jnp.concatenate([neg, neg]), jnp.array([True, False]),
        jnp.array([[True, True, False]] * 2), tau,
    )  # fmt: skip
    assert math.isclose(float(got2), expected, rel_tol=RTOL)


def test_c2f_loss_hand_value():
    q = jnp.array([[1.0, 0.0]])
    pos = jnp.array([[0.8, 0.6]])  # score 0.8
    target = jnp.array([[1.0, 0.0], [0.6, 0.8], [0.0, 1.0]])  # scores 1.0, 0.6, 0.0
    canon = jnp.array([[1.0, 0.0, 0.0], [0.05, 0.0, 0.0], [2.0, 0.0, 0.0]])
    pos_canon = jnp.zeros((1, 3))
    # alpha 0.5, beta 0.1: only target 0 is a hard negative (score 1.0 > 0.5, distance 1.0 > 0.1);
    # target 1 is close in canonical space, target 2 scores too low.
    tau = 1.0
    expected = math.log(math.exp(0.8) + 1.0 * math.exp(1.0)) - 0.8
    got = losses.c2f_loss(q, pos, target, canon, pos_canon, jnp.ones(3, bool), jnp.array([True]), 0.5, 0.1, tau, 2)
    assert math.isclose(float(got), expected, rel_tol=RTOL)
    # The weight is the canonical distance: move the hard negative to distance 3.
    canon3 = canon.at[0, 0].set(3.0)
    expected3 = math.log(math.exp(0.8) + 3.0 * math.exp(1.0)) - 0.8
    got3 = losses.c2f_loss(q, pos, target, canon3, pos_canon, jnp.ones(3, bool), jnp.array([True]), 0.5, 0.1, tau, 2)
    assert math.isclose(float(got3), expected3, rel_tol=RTOL)
    # No hard negative at all: the loss is log(1) = 0.
    got0 = losses.c2f_loss(q, pos, target, canon, pos_canon, jnp.ones(3, bool), jnp.array([True]), 1.5, 0.1, tau, 2)
    assert abs(float(got0)) < 1e-6
    assert np.isfinite(float(got0))
