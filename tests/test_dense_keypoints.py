"""Keypoint transfer pieces with known answers: the blocked (parallel) FPS, oriented normals, the
displacement placement, the scaled-ICP rigid transfer, the calibration and the batched embedding."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import smdjax.dense as dense
from smdjax.dense import calibration, ops
from smdjax.dense.matching import displacement_positions, drop_hidden_to_lowest_surface
from smdjax.dense.network import TINY_CONFIG, make_network
from smdjax.dense.rigid import transfer_rigid_keypoints
from smdjax.geometry import farthest_point_sampling


def _cloud(n, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 3)).astype(np.float32)


def _sheet(n, seed):
    xy = np.random.default_rng(seed).uniform(-0.3, 0.3, size=(n, 2))
    return np.concatenate([xy, 0.05 * np.sin(8 * xy[:, :1]) * np.cos(5 * xy[:, 1:])], axis=1).astype(np.float32)


def _covering_radius(points, idx):
    d = np.linalg.norm(points[:, None, :] - points[np.asarray(idx)][None, :, :], axis=-1)
    return float(d.min(axis=1).max())


def test_blocked_fps_one_block_is_exact_fps():
    p = _cloud(300)
    mask = np.random.default_rng(1).random(300) > 0.3
    got = ops.blocked_farthest_point_sampling(jnp.asarray(p), 32, jnp.asarray(mask), blocks=1)
    ref = farthest_point_sampling(jnp.asarray(p), 32, int(np.argmax(mask)), jnp.asarray(mask))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))


def test_blocked_fps_covers_the_cloud_like_fps_and_never_picks_padding():
    p = _cloud(2048)
    mask = np.ones(2048, bool)
    mask[1500:] = False
    idx = np.asarray(ops.blocked_farthest_point_sampling(jnp.asarray(p), 256, jnp.asarray(mask), blocks=8))
    assert idx.shape == (256,) and mask[idx].all() and np.unique(idx).size == 256
    exact = np.asarray(farthest_point_sampling(jnp.asarray(p), 256, 0, jnp.asarray(mask)))
    valid = p[mask]
    remap = {int(j): i for i, j in enumerate(np.flatnonzero(mask))}
    r_blocked = _covering_radius(valid, [remap[int(j)] for j in idx])
    r_exact = _covering_radius(valid, [remap[int(j)] for j in exact])
    # measured 1.3x on this cloud; random sampling of 256 gives > 2x
    assert r_blocked < 1.6 * r_exact, (r_blocked, r_exact)


def test_blocked_fps_rejects_bad_block_counts():
    with pytest.raises(ValueError, match="multiple of blocks"):
        ops.blocked_farthest_point_sampling(jnp.asarray(_cloud(64)), 30, None, blocks=8)


def test_group_normals_of_a_plane_face_the_camera():
    rng = np.random.default_rng(0)
    rel = np.concatenate([rng.uniform(-1, 1, (4, 16, 2)), np.zeros((4, 16, 1))], axis=-1)
    valid = np.ones((4, 16), bool)
    up = ops.group_normals(jnp.asarray(rel), jnp.asarray(valid), jnp.tile(jnp.array([[0.3, 0.0, 1.0]]), (4, 1)))
    down = ops.group_normals(jnp.asarray(rel), jnp.asarray(valid), jnp.tile(jnp.array([[0.0, 0.2, -1.0]]), (4, 1)))
    np.testing.assert_allclose(np.asarray(up), [[0, 0, 1]] * 4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(down), [[0, 0, -1]] * 4, atol=1e-4)


def test_displacement_placement_follows_a_translation_and_ignores_one_wrong_match():
    src = _cloud(400)
    shift = np.array([0.05, -0.02, 0.01], np.float32)
    tgt = src + shift
    kps = np.array([[0.0, 0.0, 0.0], [0.5, 0.5, -0.5]], np.float32)
    idx = np.arange(400)
    nearest = np.argmin(np.linalg.norm(src - kps[0], axis=1))
    idx[nearest] = np.argmax(np.linalg.norm(src - src[nearest], axis=1))  # one match far away
    pos, spread = displacement_positions(src, kps, idx, np.ones(400), tgt, 0.3)
    np.testing.assert_allclose(pos, kps + shift, atol=1e-5)
    np.testing.assert_allclose(spread, 0.0, atol=1e-5)


def test_hidden_keypoints_drop_to_a_lower_surface_seen_through_a_gap():
    """A bag's top layer lifted 6 cm over its bottom layer at x < 0 (bottom seen there) and lying on it
    at x > 0: the hidden keypoint under the lifted part takes the bottom's height, the one under the
    resting part and the seen one keep theirs."""
    g = np.stack(np.meshgrid(np.linspace(-0.2, 0.2, 41), np.linspace(-0.1, 0.1, 21)), -1).reshape(-1, 2)
    top = np.column_stack([g, np.where(g[:, 0] < 0, 0.07, 0.012)])
    bottom = np.column_stack([g[g[:, 0] < -0.05], np.full((g[:, 0] < -0.05).sum(), 0.01)])
    target = np.concatenate([top, bottom]).astype(np.float32)
    displaced = np.array([[-0.1, 0.0, 0.07], [0.1, 0.0, 0.012], [-0.1, 0.05, 0.07]], np.float32)
    hidden = np.array([True, True, False])
    out = drop_hidden_to_lowest_surface(displaced, hidden, target)
    np.testing.assert_allclose(out[0], [-0.1, 0.0, 0.01], atol=1e-6)
    np.testing.assert_allclose(out[1:], displaced[1:], atol=1e-7)


def test_transfer_rejects_an_unknown_hidden_rule():
    model = make_network(TINY_CONFIG)
    with pytest.raises(ValueError, match="hidden must be one of"):
        dense.transfer_keypoints(model, _cloud(64), _cloud(2), _cloud(64), hidden="below")


def _box_cloud(half, n, seed):
    """Points on the surface of an axis-aligned box of half extents ``half`` (3,) [m]."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, (n, 3))
    axis = rng.integers(3, size=n)
    p[np.arange(n), axis] = np.sign(p[np.arange(n), axis])
    return (p * half).astype(np.float32)


def test_scaled_icp_recovers_a_stretched_tool():
    half_s, half_t = np.array([0.30, 0.05, 0.02]), np.array([0.36, 0.045, 0.025])
    src, tgt = _box_cloud(half_s, 1500, 0), _box_cloud(half_t, 1200, 1) + np.array([0.01, 0.0, 0.0])
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    for refine in (False, True):
        res = transfer_rigid_keypoints(src, corners * half_s, tgt, refine=refine)
        err = np.linalg.norm(res.positions - (corners * half_t + [0.01, 0, 0]), axis=1)
        assert err.max() < 0.02, (refine, err)  # 3% of the 0.73 m diagonal
        assert res.fitness > 0.8 and res.residual_m < 0.01
        np.testing.assert_allclose(res.scale[0], 1.2, atol=0.05)
    res = transfer_rigid_keypoints(src, corners * half_s, tgt[tgt[:, 2] > -0.02])  # bottom unseen
    assert res.confidence[corners[:, 2] > 0].mean() > res.confidence[corners[:, 2] < 0].mean() - 1e-6


def _scoop(handle, bowl, n, seed):
    """A handle box ``(handle, 0.01, 0.01)`` [m] long in x, then a wider bowl box ``(bowl, 0.05, 0.03)``:
    points on both surfaces, the bowl starting at x = 0; and the keypoints at fixed fractions of each part."""
    h = _box_cloud(np.array([handle / 2, 0.01, 0.01]), n // 2, seed) + np.float32([-handle / 2, 0, 0])
    b = _box_cloud(np.array([bowl / 2, 0.05, 0.03]), n - n // 2, seed + 1) + np.float32([bowl / 2, 0, 0])
    frac = np.array([0.1, 0.5, 0.9])
    kps = np.concatenate([np.stack([-handle * (1 - frac), 0 * frac, 0 * frac], 1),
                          np.stack([bowl * frac, 0 * frac, 0 * frac], 1)])  # fmt: skip
    return np.concatenate([h, b]), kps


def test_axis_warp_lets_two_parts_scale_differently():
    from smdjax.dense.rigid import fit_axis_warp

    src, src_kp = _scoop(0.20, 0.10, 3000, 0)
    # a shorter handle and a longer bowl: no per-axis scaling maps one tool onto the other
    tgt, tgt_kp = _scoop(0.16, 0.12, 3000, 2)
    diag = float(np.linalg.norm(np.ptp(tgt, axis=0)))
    box = transfer_rigid_keypoints(src, src_kp, tgt)
    warped = transfer_rigid_keypoints(src, src_kp, tgt, axis_warp=True)
    box_err = np.linalg.norm(box.positions - tgt_kp, axis=1)
    warp_err = np.linalg.norm(warped.positions - tgt_kp, axis=1)
    assert box_err.max() > 0.05 * diag  # the handle/bowl junction moved by 2.4 cm of a 0.29 m tool
    assert warp_err.max() < 0.025 * diag, warp_err
    assert warped.fitness >= box.fitness
    np.testing.assert_allclose(warped.scale, box.scale)  # the map before the warp is reported
    # the same shape: the identity warp, the box map unchanged
    same = transfer_rigid_keypoints(src, src_kp, _scoop(0.20, 0.10, 3000, 5)[0], axis_warp=True)
    assert np.linalg.norm(same.positions - src_kp, axis=1).max() < 0.02 * diag
    axis, lo, length, knot_u, knot_v = fit_axis_warp(tgt, tgt)
    assert axis == 0 and knot_u == knot_v


def test_calibration_fit_and_reliability():
    rng = np.random.default_rng(0)
    score = rng.uniform(-1, 1, 4000)
    correct = rng.random(4000) < 1 / (1 + np.exp(-6 * score))
    x = calibration.features(score, np.zeros(4000), np.zeros(4000), np.zeros(4000), 1.0)
    cal = calibration.fit_calibration(x, correct)
    assert cal.weights[0] == pytest.approx(6.0, rel=0.2)
    p = 1 / (1 + np.exp(-(cal.bias + x @ np.asarray(cal.weights))))
    assert correct[p >= cal.threshold].mean() >= calibration.TARGET_PRECISION - 1e-9
    rows = calibration.reliability_table(p, correct)
    assert sum(r["count"] for r in rows) == 4000
    assert rows[-1]["precision"] > 0.9 > rows[0]["precision"]
    assert calibration.Calibration.from_dict(cal.to_dict()) == cal


def test_embed_batch_equals_single_embeddings():
    cfg = dataclasses.replace(TINY_CONFIG, canonical_frame=False, normal_features=True, sampler="blocked")
    model = make_network(cfg)
    clouds = [_sheet(60, 1), _sheet(200, 2)]  # surfaces: well-defined normals
    centres = np.array([[0.0, -0.9, 0.8], [0.9, 0.0, 0.8]], np.float32)
    batch = dense.embed_batch(model, clouds, camera_centres=centres)
    # float32 through the normals and the network: a batch and a single cloud take different CPU
    # kernels (measured up to 1.6e-4 apart on one VM, < 1e-4 on another); padding that leaked into
    # the real points would move them by far more (one duplicated point: 0.17, measured)
    for c, b in zip(clouds, batch):
        np.testing.assert_allclose(dense.embed(model, c, camera_centres=centres), b, atol=5e-4)
    np.testing.assert_allclose(np.linalg.norm(batch[1], axis=1), 1.0, atol=1e-4)
    assert not np.allclose(dense.embed(model, clouds[1]), batch[1], atol=1e-3)  # the cameras matter
