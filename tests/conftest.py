"""Shared tiny scenes for the CPU test suite (seeded, small, fast)."""

import numpy as np
import pytest
from smdjax.scenes.cloth import make_pocket

from smdjax.sim.base import ClothSpec, RigidSpec, SceneSpec


def tiny_scene(grasp: bool = True, contact_stiffness: float = 200.0, lift: float = 0.0) -> SceneSpec:
    """A 0.3 m x 0.2 m two-layer pocket (53 particles) and one capsule as the rigid body."""
    mesh = make_pocket(0.3, 0.2, 6, 4)
    cloth = ClothSpec(vertices=mesh.vertices + np.array([0.0, 0.0, 0.0062 + lift]), faces=mesh.faces)
    rigid = RigidSpec(
        capsules=np.array([[-0.1, 0.0, 0.0, 0.1, 0.0, 0.0, 0.02]]),
        boxes=np.zeros((0, 10)),
        surface_points=np.array([[-0.1, 0, 0], [0.1, 0, 0], [0.0, 0.02, 0], [0.0, 0, 0.02]]),
        mesh_vertices=np.zeros((0, 3)),
        mesh_faces=np.zeros((0, 3), np.int32),
    )
    grasp_idx = mesh.regions["opening_top"][1:2] if grasp else np.zeros(0, np.int32)
    return SceneSpec(
        cloth=cloth,
        rigid=rigid,
        grasp_indices=grasp_idx,
        substeps=16,
        contact_stiffness=contact_stiffness,
        contact_damping=1.0,
    )


@pytest.fixture(scope="session")
def scene():
    return tiny_scene()


def capsule_path(num_worlds: int, num_frames: int, height: float = 0.03, x0: float = 0.45, x1: float = 0.2):
    poses = np.zeros((num_worlds, num_frames + 1, 7), np.float32)
    poses[..., 6] = 1.0
    poses[..., 0] = np.linspace(x0, x1, num_frames + 1)[None]
    poses[..., 2] = height
    return poses


def grasp_lift(scene: SceneSpec, num_worlds: int, num_frames: int, height: float = 0.06):
    g = scene.grasp_indices.shape[0]
    targets = np.zeros((num_worlds, num_frames + 1, g, 4), np.float32)
    targets[..., :3] = scene.cloth.vertices[scene.grasp_indices][None, None]
    targets[..., 2] += np.linspace(0.0, height, num_frames + 1)[None, :, None]
    targets[..., 3] = 1.0
    return targets
