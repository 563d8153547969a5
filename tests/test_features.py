"""The generic-feature substitute (FPFH): invariances, self-matching of a rotated copy, tracking."""

import numpy as np
import pytest

from smdjax.features import (
    BINS,
    GenericKeypointTracker,
    estimate_normals,
    generic_descriptors,
    match_generic,
)


def _surface(n: int = 900, seed: int = 0) -> np.ndarray:
    """A 0.4 m x 0.3 m sheet with random bumps of several sizes (no two places alike)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform([-0.2, -0.15], [0.2, 0.15], size=(n, 2))
    centres = rng.uniform([-0.25, -0.2], [0.25, 0.2], size=(12, 2))
    widths = rng.uniform(0.03, 0.1, size=12)
    heights = rng.uniform(-0.04, 0.04, size=12)
    d2 = ((xy[:, None, :] - centres[None]) ** 2).sum(-1)
    return np.column_stack([xy, (heights * np.exp(-d2 / widths**2)).sum(1)])


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_normals_of_a_plane_are_its_normal():
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-0.1, 0.1, (200, 2)), np.zeros(200)]) @ _rotation(2).T
    normals = estimate_normals(pts)
    expected = _rotation(2)[:, 2]
    np.testing.assert_allclose(np.abs(normals @ expected), 1.0, atol=1e-6)


def test_descriptors_are_unit_length_and_rotation_invariant():
    pts = _surface()
    d = generic_descriptors(pts)
    assert d.shape == (pts.shape[0], 2 * 3 * BINS)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    moved = pts @ _rotation(3).T + np.array([0.5, -0.2, 0.3])
    np.testing.assert_allclose(generic_descriptors(moved), d, atol=1e-9)


def test_a_rotated_shuffled_copy_matches_itself():
    pts = _surface()
    keypoints = pts[np.random.default_rng(4).choice(len(pts), 20, replace=False)]
    rot, shift = _rotation(5), np.array([0.3, 0.1, -0.2])
    perm = np.random.default_rng(6).permutation(len(pts))
    target = (pts @ rot.T + shift)[perm]
    positions, score = match_generic(pts, keypoints, target)
    err = np.linalg.norm(positions - (keypoints @ rot.T + shift), axis=1)
    assert np.mean(err < 1e-6) >= 0.95, err
    np.testing.assert_allclose(score[err < 1e-6], 1.0, atol=1e-5)


def test_flat_regions_are_ambiguous_without_a_position_prior():
    """What makes the substitute generic: on a flat sheet every interior point looks alike."""
    rng = np.random.default_rng(7)
    flat = np.column_stack([rng.uniform(-0.2, 0.2, (600, 2)), np.zeros(600)])
    interior = flat[np.all(np.abs(flat[:, :2]) < [0.12, 0.12], axis=1)][:10]
    _, score = match_generic(flat, interior, flat + np.array([0.0, 0.0, 0.1]))
    d = generic_descriptors(flat)
    inner = np.all(np.abs(flat[:, :2]) < 0.12, axis=1)
    assert np.min(d[inner] @ d[inner].T) > 0.99  # all interior descriptors nearly equal
    assert np.all(score > 0.99)


def test_tracker_follows_a_slowly_moving_cloud_and_keeps_hidden_offsets():
    pts = _surface(seed=8)
    idx = np.random.default_rng(9).choice(len(pts), 12, replace=False)
    keypoints = pts[idx] + np.array([0.0, 0.0, -0.01])  # 1 cm under the seen surface (a hidden layer)
    tracker = GenericKeypointTracker(pts, keypoints)
    step = np.array([0.01, -0.005, 0.004])
    for t in range(1, 6):
        match = tracker(pts + t * step)
        positions, similarity = match
    err = np.linalg.norm(positions - (keypoints + 5 * step), axis=1)
    assert np.median(err) < 1e-6 and np.mean(err < 1e-6) >= 0.9, err
    assert np.all(similarity[err < 1e-6] > 0.999) and not match.low_confidence[err < 1e-6].any()


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match=r"points must be an \(N, 3\) array"):
        generic_descriptors(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="radius must be > 0"):
        generic_descriptors(_surface(), radius=0.0)
