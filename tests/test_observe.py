"""Simulated depth cameras: geometry against references, partiality, noise, segmentation."""

import dataclasses
import time

import numpy as np
import pytest

from smdjax.observe import (
    BACKGROUND_ID,
    DEFORMABLE_ID,
    RIGID_ID,
    Camera,
    SceneMesh,
    backproject,
    cameras_from_config,
    default_cameras,
    interpolate_vertex_attribute,
    observe,
    render,
)

# Tolerances
DEPTH_ATOL = 1e-9  # [m] exact ray cast of a plane
NOISE_RTOL = 0.15  # relative error of the measured noise std


def _box(center, half, object_id, name=""):
    c, h = np.asarray(center, float), np.asarray(half, float)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    )  # fmt: skip
    return SceneMesh(c + corners * h, faces, object_id, name)


def _grid(nx, ny, size, z, object_id):
    xs = np.linspace(-size / 2, size / 2, nx)
    ys = np.linspace(-size / 2, size / 2, ny)
    xx, yy = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], -1)
    idx = np.arange(nx * ny).reshape(nx, ny)
    f = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            f += [(a, b, c), (a, c, d)]
    return SceneMesh(v, np.array(f), object_id, "grid")


def _scene():
    cloth = _grid(23, 23, 0.5, 0.002, DEFORMABLE_ID)  # 968 triangles
    rigid = _box((0.05, 0.0, 0.044), (0.12, 0.06, 0.04), RIGID_ID)  # resting on the cloth
    return [rigid, cloth]


def _brute_force_depth(camera, meshes):
    """Reference: per-ray loop over every triangle (slow, obvious)."""
    dirs = camera.ray_directions().reshape(-1, 3)
    o = np.asarray(camera.position)
    out = np.zeros(len(dirs))
    fwd = camera.rotation[:, 2]
    tris = np.concatenate([np.asarray(m.vertices)[np.asarray(m.faces)] for m in meshes])
    for k, d in enumerate(dirs):
        best = np.inf
        for a, b, c in tris:
            e1, e2 = b - a, c - a
            n = np.cross(e1, e2)
            den = d @ n
            if abs(den) < 1e-14:
                continue
            t = ((a - o) @ n) / den
            if t <= 0:
                continue
            p = o + t * d
            m = np.array([e1, e2]).T
            uv = np.linalg.lstsq(m, p - a, rcond=None)[0]
            if uv.min() >= -1e-9 and uv.sum() <= 1 + 1e-9:
                best = min(best, t)
        out[k] = best * (d @ fwd) if np.isfinite(best) else 0.0
    return out.reshape(camera.height, camera.width)


def test_plane_depth_at_known_distance():
    plane = SceneMesh(np.array([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0.0]]), np.array([[0, 1, 2], [0, 2, 3]]), 2)
    cam = Camera.from_fov("top", (0.1, 0.2, 1.3), (0.1, 0.2, 0.0), up=(0, 1, 0))
    r = render(cam, [plane])
    np.testing.assert_allclose(r.depth, 1.3, atol=DEPTH_ATOL)
    # A tilted view: z-depth varies, but every back-projected point lies on the plane.
    cam = Camera.from_fov("tilt", (0.1, -1.0, 1.3), (0.1, 0.2, 0.0))
    r = render(cam, [plane])
    pts, _ = backproject(r)
    assert pts.shape[0] == cam.width * cam.height
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-9)


def test_matches_brute_force_reference():
    cam = Camera.from_fov("small", (0.3, -0.6, 0.5), (0.0, 0.0, 0.05), width=16, height=12)
    meshes = [_box((0.05, 0.0, 0.06), (0.12, 0.06, 0.04), RIGID_ID), _grid(5, 5, 0.5, 0.0, DEFORMABLE_ID)]
    r = render(cam, meshes)
    np.testing.assert_allclose(r.depth, _brute_force_depth(cam, meshes), atol=1e-9)


def test_segmentation_ids_and_barycentric_ground_truth():
    meshes = _scene()
    cam = dataclasses.replace(default_cameras()[0], depth_noise_std=0.0)
    r = render(cam, meshes)
    hit = r.depth > 0
    assert set(np.unique(r.object_id)) == {BACKGROUND_ID, RIGID_ID, DEFORMABLE_ID}
    assert np.all(r.object_id[~hit] == BACKGROUND_ID) and np.all(r.triangle_id[~hit] == -1)
    # Every labelled pixel's barycentric point is exactly the back-projected point of its ray.
    obs = observe([cam], meshes, mode="camera")
    np.testing.assert_allclose(obs.true_points(meshes), obs.points, atol=1e-9)
    for oid, k in ((RIGID_ID, 0), (DEFORMABLE_ID, 1)):
        assert np.all(obs.mesh_index[obs.object_id == oid] == k)
    # Rigid points lie on the box surface, cloth points on its plane.
    cloth_pts = obs.object_cloud(DEFORMABLE_ID).points
    np.testing.assert_allclose(cloth_pts[:, 2], 0.002, atol=1e-9)
    rigid_pts = obs.object_cloud(RIGID_ID).points
    assert np.all(np.abs(rigid_pts - [0.05, 0.0, 0.044]) <= np.array([0.12, 0.06, 0.04]) + 1e-9)
    # Interpolating the vertex index recovers the vertex for one-hot weights.
    f = np.array([[0, 1, 2]])
    v = np.arange(9.0).reshape(3, 3)
    np.testing.assert_allclose(interpolate_vertex_attribute(f, [0], np.array([[0, 1.0, 0]]), v), v[1:2])


def test_clouds_are_partial_and_noisy_as_configured():
    meshes = _scene()
    std = 0.003
    cams = cameras_from_config({"depth_noise_std": std})
    assert [c.name for c in cams] == ["front", "side"]
    obs = observe(cams, meshes, np.random.default_rng(0))
    # Partial: the box's bottom face (on the cloth) and its far faces are unseen; the cloth
    # under the box is occluded.
    rigid = meshes[0]
    seen = np.unique(obs.object_cloud(RIGID_ID).triangle_id)
    assert 0 < seen.size < rigid.faces.shape[0]
    bottom = np.flatnonzero(np.all(rigid.vertices[rigid.faces][:, :, 2] < 0.005, axis=1))
    assert not np.isin(bottom, seen).any()
    cloth = obs.object_cloud(DEFORMABLE_ID)
    under_box = np.all(np.abs(cloth.true_points(meshes)[:, :2] - [0.05, 0.0]) < [0.11, 0.05], axis=1)
    assert not under_box.any()
    # Noise: the z-depth residual of each point has the configured std.
    true = obs.true_points(meshes)
    resid = []
    for ci, cam in enumerate(cams):
        sel = obs.camera_index == ci
        fwd = cam.rotation[:, 2]
        resid.append((obs.points[sel] - cam.position) @ fwd - (true[sel] - cam.position) @ fwd)
    resid = np.concatenate(resid)
    assert abs(np.std(resid) / std - 1.0) < NOISE_RTOL
    assert abs(np.mean(resid)) < 4 * std / np.sqrt(resid.size)
    # Noise-free cameras are exact; dropout removes about the configured share.
    exact = observe(cameras_from_config({"depth_noise_std": 0.0}), meshes)
    np.testing.assert_allclose(exact.points, exact.true_points(meshes), atol=1e-9)
    dropped = observe(cams, meshes, np.random.default_rng(1), dropout=0.5)
    assert abs(dropped.num_points / obs.num_points - 0.5) < 0.05
    # Reproducible for a fixed rng seed.
    again = observe(cams, meshes, np.random.default_rng(0))
    np.testing.assert_array_equal(again.points, obs.points)


def test_privileged_mode_is_every_vertex_exact():
    meshes = _scene()
    obs = observe(default_cameras(), meshes, mode="privileged")
    assert obs.mode == "privileged"
    assert obs.num_points == sum(m.vertices.shape[0] for m in meshes)
    np.testing.assert_allclose(obs.true_points(meshes), obs.points)
    np.testing.assert_allclose(obs.object_cloud(RIGID_ID).points, meshes[0].vertices)


def test_speed_and_errors():
    meshes = _scene()
    cams = default_cameras()
    observe(cams, meshes, np.random.default_rng(0))
    t0 = time.perf_counter()
    observe(cams, meshes, np.random.default_rng(0))
    assert time.perf_counter() - t0 < 0.5  # two 96x72 views of ~1000 triangles
    with pytest.raises(ValueError, match="pass rng"):
        observe(cams, meshes)
    with pytest.raises(ValueError, match="reserved for background"):
        observe(cams, [SceneMesh(meshes[0].vertices, meshes[0].faces, 0)], mode="privileged")
    with pytest.raises(ValueError, match="parallel"):
        Camera.from_fov("bad", (0, 0, 1), (0, 0, 0))


def _two_sheets(gap):
    """Two 20 cm squares, ``gap`` [m] apart in z (a flat bag's layers), as one mesh."""
    sq = np.array([[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]])
    vertices = np.concatenate([sq, sq + [0.0, 0.0, gap]])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    return vertices, faces


def test_covered_by_other_layer_finds_a_bottom_keypoint_seen_only_past_the_top_layers_edge():
    from smdjax.observe import covered_by_other_layer

    grid = np.stack(np.meshgrid(np.linspace(-0.1, 0.1, 11), np.linspace(-0.1, 0.1, 11)), -1).reshape(-1, 2)
    top = np.c_[grid, np.full(len(grid), 0.004)]  # the seen top layer, 20 cm square
    beyond = np.c_[grid[:, 0] + 0.25, grid[:, 1], np.zeros(len(grid))]  # bottom layer seen where no top covers it
    cloud = np.concatenate([top, beyond])
    layers = np.r_[np.ones(len(top)), np.zeros(len(beyond))]
    keypoints = np.array([[0.1, 0.0, 0.0], [0.25, 0.0, 0.0], [0.1, 0.0, 0.004]])
    np.testing.assert_array_equal(
        covered_by_other_layer(layers, cloud, [0.0, 0.0, 1.0], keypoints), [True, False, False]
    )
    # continuous layer coordinates (a user mesh's normalised height): within 0.5 is the same layer
    np.testing.assert_array_equal(
        covered_by_other_layer(layers * 0.9 + 0.05, cloud, [0.3, 0.3, 0.7], keypoints), [True, False, False]
    )
    assert covered_by_other_layer(np.zeros(0), np.zeros((0, 3)), [0.0], keypoints[:1]).shape == (1,)


def test_hidden_by_surface_finds_the_bottom_layer_4_mm_under_the_top():
    from smdjax.observe import hidden_by_surface

    vertices, faces = _two_sheets(0.004)
    points = np.array([[0.02, 0.03, 0.004], [0.02, 0.03, 0.0], [0.3, 0.0, 0.0], vertices[4]])
    above = np.array([[0.5, 0.0, 1.0], [-0.5, 0.2, 0.8]])
    np.testing.assert_array_equal(hidden_by_surface(vertices, faces, points, above), [False, True, False, False])
    # hidden means hidden from every viewpoint: a camera below sees the bottom layer
    below = np.concatenate([above, [[0.0, 0.0, -1.0]]])
    np.testing.assert_array_equal(hidden_by_surface(vertices, faces, points, below), [False, False, False, False])
    # a layer nearer than the tolerance does not hide
    assert not hidden_by_surface(*_two_sheets(0.001), points[1:2], above).any()
