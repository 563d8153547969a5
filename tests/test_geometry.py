"""Geometry: FPS (properties, reference implementations), kNN, mutual NN, poses, planes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smdjax import geometry

POSE_TOL = 1e-5
SEED = 0


def numpy_fps(points, n, start=0):
    chosen = [start]
    d = np.full(len(points), np.inf)
    for _ in range(n - 1):
        d = np.minimum(d, ((points - points[chosen[-1]]) ** 2).sum(1))
        chosen.append(int(np.argmax(d)))
    return np.array(chosen)


@pytest.mark.parametrize("n,k,start", [(200, 16, 0), (500, 40, 7), (64, 64, 3)])
def test_fps_matches_numpy_reference(n, k, start):
    pts = np.random.default_rng(SEED + n).normal(size=(n, 3)).astype(np.float32)
    got = np.asarray(geometry.farthest_point_sampling(jnp.asarray(pts), k, start))
    np.testing.assert_array_equal(got, numpy_fps(pts, k, start))


def test_fps_matches_fpsample_package():
    fpsample = pytest.importorskip("fpsample")
    pts = np.random.default_rng(SEED).uniform(size=(300, 3)).astype(np.float32)
    ours = np.asarray(geometry.farthest_point_sampling(jnp.asarray(pts), 20, 0))
    theirs = np.asarray(fpsample.fps_sampling(pts, 20, start_idx=0))
    # same set (the package may order ties differently)
    assert set(ours.tolist()) == set(theirs.tolist())


def test_fps_properties_unique_deterministic_and_masked():
    pts = np.random.default_rng(SEED).normal(size=(100, 3)).astype(np.float32)
    a = np.asarray(geometry.farthest_point_sampling(jnp.asarray(pts), 30, 5))
    b = np.asarray(jax.jit(geometry.farthest_point_sampling, static_argnums=1)(jnp.asarray(pts), 30, 5))
    np.testing.assert_array_equal(a, b)
    assert len(set(a.tolist())) == 30 and a[0] == 5
    mask = np.zeros(100, bool)
    mask[:40] = True
    m = np.asarray(geometry.farthest_point_sampling(jnp.asarray(pts), 10, 0, jnp.asarray(mask)))
    assert np.all(m < 40)


def test_knn_against_brute_force():
    rng = np.random.default_rng(SEED)
    q, p = rng.normal(size=(7, 3)), rng.normal(size=(50, 3))
    dist, idx = geometry.knn(jnp.asarray(q), jnp.asarray(p), 4)
    ref = np.argsort(((q[:, None] - p[None]) ** 2).sum(-1), axis=1)[:, :4]
    np.testing.assert_array_equal(np.asarray(idx), ref)
    np.testing.assert_allclose(np.asarray(dist[:, 0]), np.linalg.norm(q - p[ref[:, 0]], axis=1), rtol=1e-5)


def test_mutual_nearest_neighbours_edge_cases():
    a = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    b = jnp.array([[0.1, 0, 0], [0.2, 0, 0], [5.5, 0, 0]])
    keep, nb, dist = geometry.mutual_nearest_neighbors(a, b, 0.3)
    # a0<->b0 mutual and close; a1's nearest is b1 but b1's nearest is a0 -> not mutual; a2<->b2 too far
    assert keep.tolist() == [True, False, False]
    assert nb.tolist()[0] == 0
    keep_far, _, _ = geometry.mutual_nearest_neighbors(a, b, 1.0)
    assert keep_far.tolist() == [True, False, True]


def test_pose_algebra():
    rng = np.random.default_rng(SEED)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = geometry.pose_from(jnp.asarray(rng.normal(size=3)), geometry.quat_from_axis_angle(jnp.asarray(axis), 0.7))
    pts = jnp.asarray(rng.normal(size=(5, 3)))
    back = geometry.transform_points(geometry.pose_inverse(a), geometry.transform_points(a, pts))
    np.testing.assert_allclose(np.asarray(back), np.asarray(pts), atol=POSE_TOL)
    np.testing.assert_allclose(np.asarray(geometry.pose_retract(a, jnp.zeros(6))), np.asarray(a), atol=POSE_TOL)
    b = geometry.pose_retract(a, jnp.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.3]))
    np.testing.assert_allclose(np.asarray(geometry.pose_interpolate(a, b, 0.0)), np.asarray(a), atol=POSE_TOL)
    np.testing.assert_allclose(np.asarray(geometry.pose_interpolate(a, b, 1.0)), np.asarray(b), atol=POSE_TOL)
    rotvec = jnp.array([0.2, -0.1, 0.4])
    np.testing.assert_allclose(np.asarray(geometry.quat_log(geometry.quat_exp(rotvec))), np.asarray(rotvec), atol=1e-5)
    g = jax.grad(lambda v: jnp.sum(geometry.quat_exp(v)))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))


def test_fit_rigid_transform_recovers_pose():
    rng = np.random.default_rng(SEED)
    pose = geometry.pose_from(
        jnp.array([0.3, -0.2, 0.1]), geometry.quat_from_axis_angle(jnp.array([0.0, 0.6, 0.8]), 1.1)
    )
    body = jnp.asarray(rng.normal(size=(6, 3)))
    fit = geometry.fit_rigid_transform(body, geometry.transform_points(pose, body))
    np.testing.assert_allclose(
        np.asarray(geometry.transform_points(fit, body)), np.asarray(geometry.transform_points(pose, body)), atol=1e-4
    )


def test_plane_normal_and_quality():
    n = geometry.plane_normal(jnp.zeros(3), jnp.array([1.0, 0, 0]), jnp.array([0.0, 1, 0]))
    np.testing.assert_allclose(np.asarray(n), [0, 0, 1], atol=1e-6)
    assert float(geometry.triangle_quality(jnp.zeros(3), jnp.array([1.0, 0, 0]), jnp.array([2.0, 0, 0]))) < 1e-6
    eq = geometry.triangle_quality(jnp.zeros(3), jnp.array([1.0, 0, 0]), jnp.array([0.5, np.sqrt(3) / 2, 0]))
    assert abs(float(eq) - 1.0) < 1e-5
    collinear = geometry.plane_normal(jnp.zeros(3), jnp.array([1.0, 0, 0]), jnp.array([2.0, 0, 0]))
    assert np.all(np.isfinite(np.asarray(collinear)))


def _random_poses(rng, n):
    q = rng.normal(size=(n, 4))
    return np.concatenate([rng.normal(size=(n, 3)) * 0.3, q / np.linalg.norm(q, axis=1, keepdims=True)], axis=1)


def test_numpy_twin_matches_the_jax_pose_math():
    """smdjax.geometry_np and smdjax.geometry agree (float64) on every function they share."""
    from smdjax import geometry_np

    rng = np.random.default_rng(SEED)
    with jax.enable_x64(True):
        for a, b in zip(_random_poses(rng, 8), _random_poses(rng, 8)):
            ja, jb = jnp.asarray(a), jnp.asarray(b)
            pts = rng.normal(size=(5, 3))
            np.testing.assert_allclose(geometry_np.quat_multiply(a[3:], b[3:]), geometry.quat_multiply(ja[3:], jb[3:]))
            np.testing.assert_allclose(geometry_np.quat_rotate(a[3:], pts), geometry.quat_rotate(ja[3:], pts))
            np.testing.assert_allclose(geometry_np.pose_compose(a, b), geometry.pose_compose(ja, jb), atol=1e-12)
            np.testing.assert_allclose(geometry_np.pose_inverse(a), geometry.pose_inverse(ja), atol=1e-12)
            np.testing.assert_allclose(geometry_np.transform_points(a, pts), geometry.transform_points(ja, pts))
            rot = geometry_np.quat_to_matrix(a[3:])
            np.testing.assert_allclose(rot, geometry.quat_to_matrix(ja[3:]), atol=1e-12)
            q = geometry_np.matrix_to_quat(rot)
            np.testing.assert_allclose(q * np.sign(q[3]), geometry.matrix_to_quat(jnp.asarray(rot)), atol=1e-12)
            axis = rng.normal(size=3)
            np.testing.assert_allclose(
                geometry_np.quat_from_axis_angle(axis, 0.7),
                geometry.quat_from_axis_angle(jnp.asarray(axis / np.linalg.norm(axis)), 0.7),
            )
            fit = geometry_np.fit_rigid_transform(pts, geometry_np.transform_points(a, pts))
            np.testing.assert_allclose(
                geometry_np.transform_points(fit, pts), geometry_np.transform_points(a, pts), atol=1e-9
            )


def test_voxel_downsample_keeps_one_centroid_per_occupied_voxel():
    from smdjax.geometry_np import voxel_downsample

    pts = np.array([[0.001, 0.001, 0.0], [0.003, 0.005, 0.0], [0.051, 0.0, 0.0], [0.002, 0.003, 0.0]])
    out = voxel_downsample(pts, 0.01)
    np.testing.assert_allclose(out, [[0.002, 0.003, 0.0], [0.051, 0.0, 0.0]])
    assert voxel_downsample(np.zeros((0, 3)), 0.01).shape == (0, 3)
    with pytest.raises(ValueError, match="size must be > 0"):
        voxel_downsample(pts, 0.0)
    from smdjax.geometry_np import voxel_representatives

    np.testing.assert_array_equal(voxel_representatives(pts, 0.01), [2, 3])  # point 3 is its voxel's centroid
    assert voxel_representatives(np.zeros((0, 3)), 0.01).size == 0
