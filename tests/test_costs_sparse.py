"""c_pos / c_ori on hand-computed cases, gradients vs central finite differences, C_sparse errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smdjax import costs, sparse

FD_STEP = 1e-4
GRAD_RTOL = 2e-2
SEED = 0


def central_fd(f, x, step=FD_STEP):
    x = np.asarray(x, np.float64)
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = step
        g[i] = (float(f(jnp.asarray(x + e, jnp.float32))) - float(f(jnp.asarray(x - e, jnp.float32)))) / (2 * step)
    return g


def test_position_cost_hand_computed():
    r = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 2, 0]])
    d = jnp.array([[0.0, 0, 1], [1.0, 0, 0], [0.0, 0, 0]])
    assert abs(float(costs.position_cost(r, d)) - 1.0) < 1e-6  # (1 + 0 + 2) / 3


def test_orientation_cost_hand_computed():
    tri = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]])
    tilted = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, np.cos(0.5), np.sin(0.5)]])
    assert abs(float(costs.orientation_angle(tri, tilted)) - 0.5) < 1e-5
    flipped = tri[jnp.array([0, 2, 1])]
    assert abs(float(costs.orientation_angle(tri, flipped)) - np.pi) < 1e-5


def test_gradients_match_finite_differences():
    rng = np.random.default_rng(SEED)
    r = rng.normal(size=(4, 3)) * 0.1
    d = rng.normal(size=(4, 3)) * 0.1
    g = np.asarray(jax.grad(costs.position_cost)(jnp.asarray(r, jnp.float32), jnp.asarray(d, jnp.float32)))
    fd = central_fd(lambda x: costs.position_cost(x, jnp.asarray(d, jnp.float32)), r)
    np.testing.assert_allclose(g, fd, rtol=GRAD_RTOL, atol=1e-3)
    g2 = np.asarray(jax.grad(costs.orientation_angle)(jnp.asarray(r[:3], jnp.float32), jnp.asarray(d[:3], jnp.float32)))
    fd2 = central_fd(lambda x: costs.orientation_angle(x, jnp.asarray(d[:3], jnp.float32)), r[:3])
    np.testing.assert_allclose(g2, fd2, rtol=GRAD_RTOL, atol=5e-2)


def test_gradients_finite_at_singular_points():
    tri = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]])
    for other in (tri, tri[jnp.array([0, 2, 1])]):  # parallel, anti-parallel normals
        g = jax.grad(costs.orientation_cost, argnums=(0, 1))(tri, other)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)
    g0 = jax.grad(costs.position_cost)(tri, tri)  # zero distance
    assert np.all(np.isfinite(np.asarray(g0)))


def test_near_collinear_triangle_fades_out():
    good = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]])
    collinear = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 1e-7, 0]])
    assert float(costs.orientation_confidence(good, good)) == pytest.approx(1.0)
    assert float(costs.orientation_cost(good, collinear)) < 1e-3
    g = jax.grad(costs.orientation_cost, argnums=1)(good, collinear)
    assert np.all(np.isfinite(np.asarray(g)))


def test_exactly_collinear_keypoints_have_finite_zero_gradient():
    """Three particles in a row of a flat cloth grid: the directional term is faded out to zero and its
    gradient must be zero, not NaN (a NaN here made the optimiser skip every update)."""
    good = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]])
    in_a_row = jnp.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0]])
    for argnum in (0, 1):
        planes = (in_a_row, good) if argnum == 0 else (good, in_a_row)
        g = np.asarray(jax.grad(costs.orientation_cost, argnums=argnum)(*planes))
        assert np.all(np.isfinite(g)) and np.allclose(g, 0.0)
    rigid = jnp.concatenate([good, in_a_row + 0.001])
    deformable = jnp.concatenate([good + 0.01, in_a_row])
    g = jax.grad(lambda r: costs.keypoint_cost(r, deformable, jnp.array([3, 4, 5]))[0])(rigid)
    assert np.all(np.isfinite(np.asarray(g))) and np.abs(np.asarray(g)).max() > 0.0  # c_pos still pulls


def test_sparse_correspondences_and_errors():
    rng = np.random.default_rng(SEED)
    kr = rng.uniform(size=(30, 3))
    kd = kr + rng.normal(scale=0.005, size=kr.shape)
    corr = sparse.sparse_correspondences(kr, kd, kr, tau=0.05, num_pairs=5)
    assert corr.num_pairs == 5
    assert np.all(corr.demo_distances < 0.05)
    np.testing.assert_array_equal(corr.rigid_indices, corr.deformable_indices)  # identity pairing
    with pytest.raises(sparse.DegenerateKeypointsError, match=r"tau=0\.0010 m.*closest"):
        sparse.sparse_correspondences(kr, kd + 1.0, kr, tau=0.001)
    with pytest.raises(ValueError, match="N_s"):
        sparse.sparse_correspondences(kr, kd, kr, tau=0.05, num_pairs=9)
    line = np.stack([np.linspace(0, 1, 30), np.zeros(30), np.zeros(30)], 1)
    with pytest.raises(sparse.DegenerateKeypointsError, match="collinear"):
        sparse.sparse_correspondences(line, line + 1e-4, line, tau=0.05, num_pairs=4)
    with pytest.raises(ValueError, match="N_r"):
        sparse.rigid_keypoints(kr, num_keypoints=5)
