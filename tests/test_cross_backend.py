"""Newton and MJX simulate the same small scene and agree within named tolerances.

The scene (:func:`smdjax.sim.mjx.patch_scene` with ``pusher=True``): a 3x3 cloth patch that falls
onto the ground and is pressed by a kinematic capsule; a loose sphere (the "rigid body") dropped
beside it and pushed along +x by a box on the same kinematic tool. World 0 presses and pushes,
world 1 keeps the tool 4 cm higher (nothing is touched). The two engines model contact differently
(Newton: penalty springs with regularised friction; MJX: MuJoCo soft constraints with a pyramidal
cone), and Newton spreads cloth mass by area while MJX gives every particle the same mass, so the
tolerances below are physical (millimetres), not numerical. Gradients of one scalar loss with
respect to the tool height are checked against central finite differences for each backend.

Kept identical to the scene and motion of tests/test_mjx.py so the MJX rollout compiles once.
"""

from __future__ import annotations

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco.mjx")

from smdjax.sim import get_backend  # noqa: E402
from smdjax.sim import mjx as smd_mjx  # noqa: E402

NUM_WORLDS = 2
NUM_FRAMES = 12
PRESS_FRAME = 6
TOOL_LOWEST_Z = 0.025  # [m]
PUSH_DISTANCE = 0.02  # [m]

#: Cross-backend tolerances [m].
CLOTH_RESTING_TOL = 0.002  # untouched cloth particles (world 1), every frame from PRESS_FRAME on
CLOTH_PRESSED_TOL = 0.003  # pressed cloth particles at PRESS_FRAME (contact models differ)
SPHERE_REST_TOL = 0.002  # height of the dropped sphere once it has landed
SPHERE_PUSH_TOL = 0.004  # x of the pushed sphere at the end (friction models differ)
GRASP_TOL = 0.005  # grasped corner vs its target
#: Gradient checks: MJX in float64 (exact AD vs FD), Newton in float32 (FD step 1e-4).
MJX_FD_STEP, MJX_GRAD_RTOL = 1e-5, 1e-3
NEWTON_FD_STEP, NEWTON_GRAD_RTOL = 1e-4, 0.05

HAVE_NEWTON = importlib.util.find_spec("newton") is not None and importlib.util.find_spec("warp") is not None
needs_newton = pytest.mark.skipif(not HAVE_NEWTON, reason="newton/warp-lang not installed: Newton side skipped")


def small_scene():
    return smd_mjx.patch_scene(resolution=3, size=0.06, height=0.012, substeps=8, frame_dt=1.0 / 60.0, pusher=True)


def tool_poses(z_offsets, dtype) -> jnp.ndarray:
    f = np.arange(NUM_FRAMES + 1)
    z = 0.045 + (TOOL_LOWEST_Z - 0.045) * np.minimum(f / PRESS_FRAME, 1.0)
    x = PUSH_DISTANCE * np.clip((f - PRESS_FRAME) / (NUM_FRAMES - PRESS_FRAME), 0.0, 1.0)
    poses = jnp.zeros((len(z_offsets), NUM_FRAMES + 1, 7), dtype).at[..., 6].set(1.0)
    poses = poses.at[..., 0].set(jnp.asarray(x, dtype)[None])
    return poses.at[..., 2].set(jnp.asarray(z, dtype)[None] + jnp.asarray(z_offsets, dtype)[:, None])


def grasp_targets(scene, dtype) -> jnp.ndarray:
    grasp = np.asarray(scene.grasp_indices)
    t = np.concatenate([scene.cloth.vertices[grasp], np.ones((len(grasp), 1))], axis=-1)
    return jnp.asarray(np.broadcast_to(t, (NUM_WORLDS, NUM_FRAMES + 1, len(grasp), 4)), dtype)


def loss_per_world(traj):
    """Mean cloth height at the press frame plus the sphere's final x [m], per world."""
    return jnp.mean(traj[:, PRESS_FRAME, :9, 2], axis=-1) + traj[:, -1, 9, 0]


def grad_and_fd(rollout, dtype, step):
    """(reverse-mode d loss / d tool height, central difference) for world 0, both at offset 0."""
    scene = rollout.scene
    state = rollout.initial_state()
    targets = grasp_targets(scene, dtype)
    losses = lambda offsets: loss_per_world(rollout(state, tool_poses(offsets, dtype), targets)[1])
    grad = jax.grad(lambda dz: losses(jnp.stack([dz, dz]))[0])(jnp.asarray(0.0, dtype))
    pm = losses(jnp.asarray([step, -step], dtype))
    return float(grad), float((pm[0] - pm[1]) / (2 * step))


@pytest.fixture(scope="module")
def scene():
    return small_scene()


@pytest.fixture(scope="module")
def mjx_run(scene):
    with jax.enable_x64(True):
        rollout = get_backend("mjx").make_rollout(scene, NUM_WORLDS, NUM_FRAMES)
        _, traj = rollout(
            rollout.initial_state(), tool_poses([0.0, 0.04], jnp.float64), grasp_targets(scene, jnp.float64)
        )
        return rollout, np.asarray(traj)


@pytest.fixture(scope="module")
def newton_run(scene):
    rollout = get_backend("newton").make_rollout(scene, NUM_WORLDS, NUM_FRAMES)
    _, traj = rollout(rollout.initial_state(), tool_poses([0.0, 0.04], jnp.float32), grasp_targets(scene, jnp.float32))
    return rollout, np.asarray(traj)


@needs_newton
def test_newton_and_mjx_trajectories_agree(scene, mjx_run, newton_run):
    mjx_traj, newton_traj = mjx_run[1], newton_run[1]
    assert mjx_traj.shape == newton_traj.shape == (NUM_WORLDS, NUM_FRAMES + 1, 10, 3)
    # untouched world: the cloth has settled on the ground the same way
    np.testing.assert_allclose(mjx_traj[1, PRESS_FRAME:, :9], newton_traj[1, PRESS_FRAME:, :9], atol=CLOTH_RESTING_TOL)
    # pressed world: cloth under the capsule at the end of the press
    np.testing.assert_allclose(mjx_traj[0, PRESS_FRAME, :9], newton_traj[0, PRESS_FRAME, :9], atol=CLOTH_PRESSED_TOL)
    # the sphere fell and rests on the ground in both worlds and both engines
    for traj in (mjx_traj, newton_traj):
        np.testing.assert_allclose(traj[:, PRESS_FRAME, 9, 2], scene.loose_radius, atol=SPHERE_REST_TOL)
    # the pushed sphere ends at the same x; the untouched one stays
    np.testing.assert_allclose(mjx_traj[:, -1, 9, 0], newton_traj[:, -1, 9, 0], atol=SPHERE_PUSH_TOL)
    grasped = int(scene.grasp_indices[0])
    for traj in (mjx_traj, newton_traj):
        assert np.abs(traj[:, :, grasped] - scene.cloth.vertices[grasped]).max() < GRASP_TOL


def test_mjx_gradient_matches_finite_differences(mjx_run):
    with jax.enable_x64(True):
        grad, fd = grad_and_fd(mjx_run[0], jnp.float64, MJX_FD_STEP)
    assert abs(fd) > 1e-3
    np.testing.assert_allclose(grad, fd, rtol=MJX_GRAD_RTOL)


@needs_newton
def test_newton_gradient_matches_finite_differences(newton_run):
    grad, fd = grad_and_fd(newton_run[0], jnp.float32, NEWTON_FD_STEP)
    assert abs(fd) > 1e-3
    np.testing.assert_allclose(grad, fd, rtol=NEWTON_GRAD_RTOL)
