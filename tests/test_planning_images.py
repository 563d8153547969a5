"""The planner's images come from the cameras (what the agent observes), and the VLM planner
sends them: ``planner=vlm`` is no longer refused for lack of images."""

from __future__ import annotations

import numpy as np
import pytest
from test_planning_client import MODEL, Canned, CannedServer, completion, plan_reply

from smdjax import observe
from smdjax.planning import VLMPlanner, build_annotated_keypoints, resolve_vlm_config
from smdjax.planning.client import ChatClient
from smdjax.planning.images import episode_planner_images, frame_indices, observed_clouds, observed_frames
from smdjax.tasks import get_task

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _png_size(png: bytes) -> tuple[int, int]:
    assert png.startswith(PNG_MAGIC)
    return int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")


@pytest.fixture(scope="module")
def racket_scene():
    instance = get_task("racket").build({"cell_size": 0.1, "initial_deformation": {"kind": "none"}}, 0)
    frames = 7
    q = np.broadcast_to(instance.scene.cloth.vertices, (frames,) + instance.scene.cloth.vertices.shape).copy()
    poses = np.broadcast_to(instance.rigid_initial_pose, (frames, 7)).copy()
    poses[:, 0] -= np.linspace(0.0, 0.8, frames)  # the racket moves into the cameras' views, over the bag
    return instance, q, poses


def test_frame_indices_are_even_and_keep_both_ends():
    np.testing.assert_array_equal(frame_indices(31, 4), [0, 10, 20, 30])
    np.testing.assert_array_equal(frame_indices(2, 4), [0, 1])
    with pytest.raises(ValueError):
        frame_indices(0, 4)


def test_clouds_are_what_the_cameras_see(racket_scene):
    instance, q, poses = racket_scene
    cameras = observe.cameras_from_config({})
    rigid, deformable, loose = observed_clouds(cameras, instance.scene, q[-1], poses[-1], np.random.default_rng(0))
    assert len(rigid) > 20 and len(deformable) > 100 and len(loose) == 0
    # partial views: fewer points than a privileged cloud, all near the true surfaces
    bag = instance.scene.cloth.vertices
    assert np.min(np.linalg.norm(deformable[:, None] - bag[None], axis=-1), axis=1).max() < 0.12
    frames = observed_frames(cameras, instance.scene, q, poses, np.random.default_rng(0), count=3)
    assert len(frames) == 3
    assert len(frames[0][0]) < len(frames[2][0])  # the racket starts off to the side, then comes into view


def test_episode_images_go_to_the_vlm(racket_scene):
    instance, q, poses = racket_scene
    cameras = observe.cameras_from_config({})
    rng = np.random.default_rng(0)
    surface = instance.scene.rigid.surface_points[::60]
    keypoints = build_annotated_keypoints(surface, instance.scene.cloth.vertices[instance.deformable_skeleton[:6]])
    images = episode_planner_images(
        keypoints,
        observed_clouds(cameras, instance.scene, q[0], poses[0], rng),
        observed_frames(cameras, instance.scene, q, poses, rng),
    )
    assert [_png_size(png) for png in images] == [(800, 600), (640, 480)]  # 4 frames tiled 2 x 2
    bare = episode_planner_images(keypoints, [], [])
    assert len(bare) == 1 and bare[0] != images[0]  # the observed clouds are drawn
    server = CannedServer()
    try:
        num_rigid = len(surface)
        server.responses.append(Canned(200, completion(plan_reply(num_rigid + 1))))
        config = resolve_vlm_config({"base_url": server.base_url, "model": MODEL, "timeout_s": 5.0}, environ={})
        result = VLMPlanner(ChatClient(config)).plan("put the racket into the bag", keypoints, images)
        (request,) = server.requests
        parts = request["json"]["messages"][1]["content"]
        assert [p["type"] for p in parts] == ["text", "image_url", "image_url"]
        assert result.planner_name == f"vlm:{MODEL}" and len(result.stages) == 3
    finally:
        server.close()
