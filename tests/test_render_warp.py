"""The Warp depth camera renders what the numpy ray cast renders, for a batch of worlds."""

import numpy as np
import pytest

from smdjax import observe
from smdjax.sim.newton_camera import WarpDepthCamera
from smdjax.tasks import get_task

# Warp intersects in float32: depth of the same triangle agrees to float32 round-off at ~1 m [m].
DEPTH_ATOL = 1e-5
# A pixel may hit another face (or miss) only if its ray passes within this barycentric distance of
# an edge (float32 vs float64 decide differently there), or if both faces coincide at the hit (the
# bags' layers share their stitched vertices, so some faces are duplicates: a tie either may win).
EDGE_BARYCENTRIC = 2e-3
# ... and such pixels are rare.
MAX_EDGE_FRACTION = 0.01


def world_meshes(task: str, seed: int):
    inst = get_task(task).build({}, seed)
    return observe.scene_meshes(inst.scene, inst.scene.initial_positions(), inst.rigid_initial_pose)


@pytest.fixture(scope="module")
def worlds():
    # different tasks and seeds: different meshes, triangle counts and object sets per world
    return [world_meshes("racket", 0), world_meshes("racket", 3), world_meshes("peanuts", 0), []]


def near_edge(bary: np.ndarray) -> np.ndarray:
    return bary.min(axis=-1) < EDGE_BARYCENTRIC


def assert_same_render(warp: observe.DepthRender, ref: observe.DepthRender):
    hit_w, hit_r = warp.mesh_index >= 0, ref.mesh_index >= 0
    same = hit_w & hit_r & (warp.mesh_index == ref.mesh_index) & (warp.triangle_id == ref.triangle_id)
    np.testing.assert_allclose(warp.depth[same], ref.depth[same], atol=DEPTH_ATOL)
    np.testing.assert_allclose(warp.barycentric[same], ref.barycentric[same], atol=1e-4)
    np.testing.assert_array_equal(warp.object_id[same], ref.object_id[same])
    differ = (hit_w | hit_r) & ~same
    assert differ.mean() <= MAX_EDGE_FRACTION, differ.mean()
    at_edge = np.where(hit_r, near_edge(ref.barycentric), False) | np.where(hit_w, near_edge(warp.barycentric), False)
    tie = hit_w & hit_r & (warp.mesh_index == ref.mesh_index) & (np.abs(warp.depth - ref.depth) < DEPTH_ATOL)
    assert np.all((at_edge | tie)[differ]), np.argwhere(differ & ~at_edge & ~tie)[:5]


def test_warp_renders_equal_numpy_renders(worlds):
    cameras = observe.default_cameras()
    camera = WarpDepthCamera(cameras, device="cpu")
    renders = camera.render(worlds, noise=False)
    assert len(renders) == len(worlds) and all(len(r) == len(cameras) for r in renders)
    hits = 0
    for b, meshes in enumerate(worlds):
        for k, cam in enumerate(cameras):
            ref = observe.render(cam, meshes, noise=False)
            assert_same_render(renders[b][k], ref)
            hits += int((ref.mesh_index >= 0).sum())
    assert hits > 1000  # the cameras see the objects (not a comparison of empty images)
    assert np.all(renders[3][0].object_id == observe.BACKGROUND_ID)


def test_moved_meshes_refit_and_noise_matches(worlds):
    """A second call with moved vertices (BVH refit) and depth noise drawn like observe.render."""
    cameras = observe.default_cameras()
    camera = WarpDepthCamera(cameras, device="cpu")
    camera.render(worlds[:2], noise=False)
    shift = np.array([0.01, -0.02, 0.005])
    moved = [[observe.SceneMesh(m.vertices + shift, m.faces, m.object_id, m.name) for m in w] for w in worlds[:2]]
    renders = camera.render(moved, rngs=[np.random.default_rng(1), np.random.default_rng(2)])
    for b, seed in enumerate((1, 2)):
        rng = np.random.default_rng(seed)
        for k, cam in enumerate(cameras):
            ref = observe.render(cam, moved[b], rng)
            same = (renders[b][k].triangle_id == ref.triangle_id) & (ref.mesh_index >= 0)
            np.testing.assert_allclose(renders[b][k].depth[same], ref.depth[same], atol=DEPTH_ATOL)
            assert same.sum() > 100


def test_bad_inputs_are_rejected(worlds):
    with pytest.raises(ValueError, match="at least one camera"):
        WarpDepthCamera([])
    camera = WarpDepthCamera(observe.default_cameras(), device="cpu")
    with pytest.raises(ValueError, match="one generator per world"):
        camera.render(worlds[:2], rngs=[np.random.default_rng(0)])
