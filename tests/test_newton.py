"""Newton bridge: gradients vs finite differences, vs a direct wp.Tape gradient, batching, blow-ups."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import capsule_path, grasp_lift, tiny_scene

from smdjax.sim import SimState, SimulationError
from smdjax.sim.health import check_health
from smdjax.sim.newton import NewtonBackend

# Central differences in float32 through ~100 substeps: relative agreement we require.
FD_STEP = 1e-4  # agrees to ~2% at every point; 3e-4 straddles a contact switch at height 0.03, frame 3
FD_RTOL = 0.15
FD_ATOL = 0.01
TAPE_RTOL = 1e-5
SEED = 0


def weighted_final(rollout, state, poses, targets, w):
    _, traj = rollout(state, poses, targets)
    return jnp.sum(traj[:, -1] * w)


@pytest.fixture(scope="module")
def setup(scene):
    frames = 6
    rollout = NewtonBackend().make_rollout(scene, 1, frames)
    w = jnp.asarray(np.random.default_rng(SEED).normal(size=(1, scene.num_particles, 3)).astype(np.float32))
    return rollout, jnp.asarray(capsule_path(1, frames)), jnp.asarray(grasp_lift(scene, 1, frames)), w


def test_forward_shapes_and_health(setup, scene):
    rollout, poses, targets, _ = setup
    final, traj = rollout(rollout.initial_state(), poses, targets)
    assert traj.shape == (1, 7, scene.num_particles, 3)
    assert final.particle_q.shape == (1, scene.num_particles, 3)
    check_health(np.asarray(traj), scene)
    # robot A's grasp lifted the held particle
    assert float(traj[0, -1, scene.grasp_indices[0], 2]) > float(traj[0, 0, scene.grasp_indices[0], 2]) + 0.008


def test_gradient_wrt_poses_matches_finite_differences(setup):
    rollout, _, targets, w = setup
    state = rollout.initial_state()
    f = lambda p: weighted_final(rollout, state, p, targets, w)
    for height in (0.045, 0.03):  # light contact with the lifted layer; pressing into both layers
        poses = jnp.asarray(capsule_path(1, rollout.num_frames, height=height))
        grad = np.asarray(jax.jit(jax.grad(f))(poses))
        for frame, comp in [(5, 2), (6, 2), (4, 1), (3, 0)]:
            e = jnp.zeros_like(poses).at[0, frame, comp].set(FD_STEP)
            fd = (float(f(poses + e)) - float(f(poses - e))) / (2 * FD_STEP)
            assert abs(grad[0, frame, comp] - fd) <= FD_ATOL + FD_RTOL * abs(fd), (
                height,
                frame,
                comp,
                grad[0, frame, comp],
                fd,
            )


def test_gradient_wrt_initial_state_matches_finite_differences(scene):
    rollout = NewtonBackend().make_rollout(scene, 1, 4)
    poses = jnp.asarray(capsule_path(1, 4, height=5.0))
    targets = jnp.asarray(grasp_lift(scene, 1, 4))
    w = jnp.asarray(np.random.default_rng(SEED + 1).normal(size=(1, scene.num_particles, 3)).astype(np.float32))
    s0 = rollout.initial_state()
    f = lambda q: weighted_final(rollout, SimState(q, s0.particle_qd), poses, targets, w)
    grad = np.asarray(jax.grad(f)(s0.particle_q))
    for p, c in [(5, 0), (20, 1), (30, 2)]:
        e = jnp.zeros_like(s0.particle_q).at[0, p, c].set(1e-4)
        fd = (float(f(s0.particle_q + e)) - float(f(s0.particle_q - e))) / 2e-4
        assert abs(grad[0, p, c] - fd) <= FD_ATOL + FD_RTOL * abs(fd), (p, c, grad[0, p, c], fd)


def test_bridge_gradient_equals_direct_tape_gradient(setup, scene):
    import warp as wp

    rollout, poses, targets, w = setup
    state = rollout.initial_state()
    bridge = np.asarray(jax.grad(lambda p: weighted_final(rollout, state, p, targets, w))(poses))
    native = NewtonBackend(graph_capture=False).native(scene, 1, rollout.num_frames)
    f1, p = rollout.num_frames + 1, scene.num_particles
    native.run_forward(
        wp.array(np.asarray(state.particle_q).reshape(-1, 3), dtype=wp.vec3),
        wp.array(np.asarray(state.particle_qd).reshape(-1, 3), dtype=wp.vec3),
        wp.array(np.asarray(poses).reshape(-1, 7), dtype=wp.transform),
        wp.array(np.asarray(targets).reshape(-1, 4), dtype=wp.vec4),
    )
    seed = np.zeros((1, f1, p, 3), np.float32)
    seed[0, -1] = np.asarray(w)[0]
    native.run_backward(wp.array(seed.reshape(-1, 3), dtype=wp.vec3), wp.zeros(p, dtype=wp.vec3))
    direct = native.poses.grad.numpy().reshape(1, f1, 7)
    np.testing.assert_allclose(bridge, direct, rtol=TAPE_RTOL, atol=1e-4)


def test_worlds_are_independent_and_match_single_world(scene, setup):
    rollout1, poses, targets, _ = setup
    rollout3 = NewtonBackend().make_rollout(scene, 3, rollout1.num_frames)
    poses3 = jnp.concatenate([poses, poses + jnp.array([0, 0.3, 0, 0, 0, 0, 0]), poses])
    _, traj3 = rollout3(rollout3.initial_state(), poses3, jnp.repeat(targets, 3, 0))
    _, traj1 = rollout1(rollout1.initial_state(), poses, targets)
    np.testing.assert_allclose(np.asarray(traj3[0]), np.asarray(traj1[0]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(traj3[2]), np.asarray(traj1[0]), atol=1e-5)
    assert not np.allclose(np.asarray(traj3[1]), np.asarray(traj1[0]), atol=1e-4)


def test_two_rollouts_in_one_gradient_recompute_forward(setup):
    rollout, poses, targets, w = setup
    state = rollout.initial_state()
    shifted = poses + jnp.array([0.0, 0.0, 0.01, 0, 0, 0, 0])
    f = lambda p: (
        weighted_final(rollout, state, p, targets, w)
        + weighted_final(rollout, state, p + (shifted - poses), targets, w)
    )
    both = np.asarray(jax.grad(f)(poses))
    g1 = np.asarray(jax.grad(lambda p: weighted_final(rollout, state, p, targets, w))(poses))
    g2 = np.asarray(jax.grad(lambda p: weighted_final(rollout, state, p, targets, w))(shifted))
    np.testing.assert_allclose(both, g1 + g2, rtol=1e-4, atol=1e-3)


def test_blow_up_is_detected():
    unstable = dataclasses.replace(tiny_scene(grasp=False, lift=0.05), substeps=1, contact_stiffness=5e4)
    with pytest.raises(ValueError, match="unstable integration"):  # refused before simulating
        NewtonBackend().make_rollout(unstable, 1, 20)
    rollout = NewtonBackend(check_stability=False).make_rollout(unstable, 1, 20)
    _, traj = rollout(rollout.initial_state(), jnp.asarray(capsule_path(1, 20, height=5.0)), jnp.zeros((1, 21, 0, 4)))
    with pytest.raises(SimulationError, match="unstable|NaN|left the scene"):
        check_health(np.asarray(traj), unstable)


def test_shape_errors_are_clear(setup):
    rollout, poses, targets, _ = setup
    with pytest.raises(ValueError, match="rigid_poses has shape"):
        rollout(rollout.initial_state(), poses[:, :3], targets)
