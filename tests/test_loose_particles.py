"""Loose pieces (peanuts) in several Newton worlds: worlds do not touch each other, pieces collide."""

import jax.numpy as jnp
import numpy as np

from smdjax.sim import get_backend
from smdjax.tasks import get_task

# Worlds are independent: batched and single-world trajectories agree to float32 round-off [m].
WORLD_TOLERANCE = 1e-5
FRAMES = 6


def test_batched_worlds_with_loose_pieces_are_finite_and_independent():
    inst = get_task("peanuts").build({"cell_size": 0.06}, 0)
    scene = inst.scene
    backend = get_backend("newton")
    poses, targets = get_task("peanuts").demo_trajectory(inst)
    poses, targets = poses[: FRAMES + 1], targets[: FRAMES + 1]
    one = backend.make_rollout(scene, 1, FRAMES)
    two = backend.make_rollout(scene, 2, FRAMES)
    _, t1 = one(one.initial_state(), jnp.asarray(poses[None]), jnp.asarray(targets[None]))
    _, t2 = two(two.initial_state(), jnp.asarray(np.stack([poses, poses])), jnp.asarray(np.stack([targets, targets])))
    t1, t2 = np.asarray(t1), np.asarray(t2)
    assert np.isfinite(t2).all()
    np.testing.assert_allclose(t2[0], t1[0], atol=WORLD_TOLERANCE)
    np.testing.assert_allclose(t2[1], t1[0], atol=WORLD_TOLERANCE)


def test_loose_pieces_do_not_interpenetrate():
    inst = get_task("peanuts").build({"cell_size": 0.06}, 0)
    scene = inst.scene
    rollout = get_backend("newton").make_rollout(scene, 1, FRAMES)
    poses = np.broadcast_to(inst.rigid_initial_pose, (1, FRAMES + 1, 7))
    targets = np.zeros((1, FRAMES + 1, scene.grasp_indices.shape[0], 4), np.float32)
    _, traj = rollout(rollout.initial_state(), jnp.asarray(poses), jnp.asarray(targets))
    loose = np.asarray(traj)[0, -1, scene.cloth.num_particles :]
    d = np.linalg.norm(loose[:, None] - loose[None], axis=-1) + np.eye(len(loose))
    # contact springs allow some overlap; a piece sitting inside another would be a missing contact
    assert d.min() > 1.0 * scene.loose_radius
