"""smdjax.dense.ops and network layers: references in numpy, shapes and masks of every layer."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from smdjax.dense import ops
from smdjax.dense.network import (
    TINY_CONFIG,
    FeaturePropagation,
    NetworkConfig,
    SetAbstraction,
    SharedMLP,
    make_network,
)
from smdjax.geometry import farthest_point_sampling as geometry_fps

SEED = 0
ATOL = 1e-5  # float32 arithmetic on unit-scale inputs
PAD_ATOL = 1e-3  # padded vs unpadded outputs: reduction order and the float32 eigh of the frame
# A two-level tiny network: compiles in seconds on the CI CPU.
TWO_LEVEL = dataclasses.replace(
    TINY_CONFIG,
    sa_points=(16, 4),
    sa_radii=(0.4, 1.0),
    sa_neighbors=(8, 4),
    sa_mlps=((8,), (16,)),
    fp_mlps=((16,), (8,)),
    head_width=8,
    embed_dim=8,
)


def _cloud(n, seed=SEED):
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 3)).astype(np.float32)


def _ball_query_reference(centers, points, radius, k, mask):
    idx = np.zeros((len(centers), k), np.int64)
    valid = np.zeros((len(centers), k), bool)
    for m, c in enumerate(centers):
        d = np.linalg.norm(points - c, axis=1)
        found = [i for i in range(len(points)) if d[i] < radius and mask[i]][:k]
        for j in range(k):
            if j < len(found):
                idx[m, j], valid[m, j] = found[j], True
            else:
                idx[m, j] = found[0] if found else 0
    return idx, valid


def test_fps_matches_geometry_module():
    p = _cloud(200)
    mask = np.random.default_rng(1).random(200) > 0.3
    for m in (None, mask):
        start = 0 if m is None else int(np.argmax(m))
        ref = np.asarray(
            geometry_fps(jnp.asarray(p), 40, start_index=start, mask=None if m is None else jnp.asarray(m))
        )
        got = np.asarray(ops.sample_centers(jnp.asarray(p), 40, None if m is None else jnp.asarray(m)))
        np.testing.assert_array_equal(got, ref)
        if m is not None:
            assert mask[got].all()


def test_fps_numpy_reference():
    p = _cloud(64)
    got = np.asarray(ops.farthest_point_sampling(jnp.asarray(p), 10))
    chosen = [0]
    dmin = np.full(64, np.inf)
    for _ in range(9):
        dmin = np.minimum(dmin, np.sum((p - p[chosen[-1]]) ** 2, axis=1))
        chosen.append(int(np.argmax(dmin)))
    np.testing.assert_array_equal(got, chosen)


def test_ball_query_reference():
    p = _cloud(120)
    mask = np.random.default_rng(2).random(120) > 0.2
    centers = p[:15]
    radius = 0.5
    # No point within float tolerance of the sphere, so both implementations agree exactly.
    d = np.linalg.norm(centers[:, None] - p[None], axis=-1)
    assert np.min(np.abs(d - radius)) > 1e-4
    idx, valid = ops.ball_query(jnp.asarray(centers), jnp.asarray(p), radius, 6, jnp.asarray(mask))
    ref_idx, ref_valid = _ball_query_reference(centers, p, radius, 6, mask)
    np.testing.assert_array_equal(np.asarray(valid), ref_valid)
    np.testing.assert_array_equal(np.asarray(idx), ref_idx)


def test_ball_query_empty_ball():
    p = _cloud(10)
    idx, valid = ops.ball_query(jnp.asarray([[10.0, 10.0, 10.0]]), jnp.asarray(p), 0.1, 4)
    assert not np.asarray(valid).any()
    np.testing.assert_array_equal(np.asarray(idx), 0)


def test_three_nn_interpolation_reference():
    q, p = _cloud(20, 3), _cloud(30, 4)
    f = np.random.default_rng(5).normal(size=(30, 4)).astype(np.float32)
    mask = np.ones(30, bool)
    mask[::3] = False
    got = np.asarray(ops.three_nn_interpolate(jnp.asarray(q), jnp.asarray(p), jnp.asarray(f), jnp.asarray(mask)))
    ref = np.zeros((20, 4))
    for m in range(20):
        d = np.linalg.norm(p - q[m], axis=1)
        d[~mask] = np.inf
        nn = np.argsort(d)[:3]
        w = 1.0 / (d[nn] + ops.INTERP_EPS)
        ref[m] = (w[:, None] * f[nn]).sum(0) / w.sum()
    np.testing.assert_allclose(got, ref, atol=ATOL, rtol=1e-4)


def test_take_rows_gradient_matches_indexing():
    f = jnp.asarray(np.random.default_rng(6).normal(size=(7, 3)).astype(np.float32))
    idx = jnp.asarray([[0, 2, 2], [6, 0, 1]])
    w = jnp.arange(18.0).reshape(2, 3, 3)
    g1 = jax.grad(lambda x: jnp.sum(ops.take_rows(x, idx) * w))(f)
    g2 = jax.grad(lambda x: jnp.sum(x[idx] * w))(f)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g2), atol=ATOL)


def test_normalize_cloud_unit_ball_and_planar():
    p = _cloud(50) * 3 + 7
    mask = np.arange(50) < 40
    n, c, s = ops.normalize_cloud(jnp.asarray(p), jnp.asarray(mask))
    n = np.asarray(n)
    np.testing.assert_allclose(np.max(np.linalg.norm(n[mask], axis=1)), 1.0, atol=ATOL)
    np.testing.assert_allclose(n[mask].mean(0), 0.0, atol=ATOL)
    assert np.all(n[~mask] == 0)
    planar, _, _ = ops.normalize_cloud(jnp.asarray(p), planar=True)
    assert np.all(np.asarray(planar)[:, 2] == 0)


def test_layer_shapes_and_masks():
    rngs = nnx.Rngs(SEED)
    b, n = 2, 40
    xyz = jnp.asarray(np.stack([_cloud(n, 7), _cloud(n, 8)]))
    mask = jnp.asarray(np.arange(n)[None, :] < np.array([[40], [25]]))
    # Shapes by abstract evaluation (no compilation).
    mlp = SharedMLP(3, (5, 6), rngs=rngs)
    assert nnx.eval_shape(lambda: mlp(xyz)).shape == (b, n, 6)
    sa = SetAbstraction(12, 0.8, 5, 3, (8,), rngs=rngs)
    centers, feats, cmask = nnx.eval_shape(lambda: sa(xyz, xyz, mask))
    assert centers.shape == (b, 12, 3) and feats.shape == (b, 12, 8) and cmask.shape == (b, 12)
    sa2 = SetAbstraction(4, 1.5, 3, 8, (6,), rngs=rngs)
    c2, f2, m2 = nnx.eval_shape(lambda m, *a: m(*a), sa2, centers, feats, cmask)
    assert c2.shape == (b, 4, 3) and f2.shape == (b, 4, 6) and m2.shape == (b, 4)
    fp = FeaturePropagation(6 + 8, (7,), rngs=rngs)
    assert nnx.eval_shape(lambda m, *a: m(*a), fp, centers, feats, cmask, c2, f2, m2).shape == (b, 12, 7)
    # Values: FPS centres are valid points; the finest level zeroes padding rows.
    c_real, f_real, m_real = nnx.jit(lambda m, x, k: m(x, x, k))(sa, xyz, mask)
    assert np.asarray(m_real).all()
    fp0 = FeaturePropagation(8 + 3, (4,), rngs=rngs)
    out0 = np.asarray(nnx.jit(lambda m, *a: m(*a))(fp0, xyz, xyz, mask, c_real, f_real, m_real))
    assert out0.shape == (b, n, 4)
    assert np.all(out0[1, 25:] == 0) and np.any(out0[1, :25] != 0)


def test_network_unit_norm_padding_invariance():
    net = make_network(TWO_LEVEL, seed=SEED)
    p = _cloud(48, 9)
    fwd = nnx.jit(lambda m, x, k: m(x, k))
    e = np.asarray(fwd(net, jnp.asarray(p[None]), jnp.ones((1, 48), bool)))[0]
    assert e.shape == (48, TWO_LEVEL.embed_dim)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=ATOL)
    padded = np.concatenate([p, np.random.default_rng(3).normal(size=(16, 3)).astype(np.float32) * 50])
    mask = np.arange(64) < 48
    ep = np.asarray(fwd(net, jnp.asarray(padded[None]), jnp.asarray(mask[None])))[0]
    np.testing.assert_allclose(ep[:48], e, atol=PAD_ATOL)
    assert np.all(ep[48:] == 0)


def test_network_config_defaults_and_validation():
    cfg = NetworkConfig()
    assert cfg.sa_points == (1024, 256, 64, 16)
    assert cfg.sa_radii == (0.1, 0.2, 0.4, 0.8)
    assert cfg.embed_dim == 64
    assert NetworkConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError):
        NetworkConfig(sa_points=(16, 64, 4, 2))
    with pytest.raises(ValueError):
        NetworkConfig(sa_radii=(0.1,))
