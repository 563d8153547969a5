"""Newton and MJX simulate the same small scene and agree within named tolerances.

The scene (:func:`smdjax.sim.mjx.patch_scene` with ``pusher=True``): a 3x3 cloth patch that falls
onto the ground and is pressed by a kinematic capsule; a loose sphere (the "rigid body") dropped
beside it and pushed along +x by a second capsule on the same kinematic tool. World 0 presses and pushes,
world 1 keeps the tool 4 cm higher (nothing is touched). The two engines model contact differently
(Newton: penalty springs with regularised friction; MJX: MuJoCo soft constraints with a pyramidal
cone), and Newton spreads cloth mass by area while MJX gives every particle the same mass, so the
tolerances below are physical (millimetres), not numerical. Gradients with respect to the tool
height are checked against central finite differences: Newton's here, MJX's in tests/test_mjx.py.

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
#: Frame from which the dropped sphere rests in both engines (measured: Newton's penalty ground contact,
#: damping ratio c / (2 sqrt(k m)) = 0.23, bounces once, ~4 mm, and has settled by frame 8; MJX does not bounce).
SPHERE_SETTLED_FRAME = 9
SPHERE_PUSH_TOL = 0.004  # x of the pushed sphere at the end (friction models differ)
GRASP_TOL = 0.005  # grasped corner vs its target
#: A Newton world run alone vs together with the others [m] (float32 rounding of the batched launch).
WORLD_INDEPENDENCE_TOL = 1e-5
#: Newton gradient check in float32: central-difference step [m] and relative tolerance.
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


@pytest.fixture(scope="module")
def scene():
    return small_scene()


@pytest.fixture(scope="module")
def mjx_traj(scene):
    with jax.enable_x64(True):
        rollout = get_backend("mjx").make_rollout(scene, NUM_WORLDS, NUM_FRAMES)
        poses, targets = tool_poses([0.0, 0.04], jnp.float64), grasp_targets(scene, jnp.float64)
        return np.asarray(rollout(rollout.initial_state(), poses, targets)[1])


def cloth_only_scene():
    """The same patch and tool without the loose sphere (the sphere and pusher never touch the cloth,
    so the cloth moves exactly as in :func:`small_scene`)."""
    return smd_mjx.patch_scene(resolution=3, size=0.06, height=0.012, substeps=8, frame_dt=1.0 / 60.0)


@pytest.fixture(scope="module")
def newton_cloth():
    scene = cloth_only_scene()
    rollout = get_backend("newton").make_rollout(scene, NUM_WORLDS, NUM_FRAMES)
    poses, targets = tool_poses([0.0, 0.04], jnp.float32), grasp_targets(scene, jnp.float32)
    return rollout, np.asarray(rollout(rollout.initial_state(), poses, targets)[1])


@needs_newton
def test_cloth_pressed_by_kinematic_body_agrees(scene, mjx_traj, newton_cloth):
    newton_traj = newton_cloth[1]
    assert newton_traj.shape == (NUM_WORLDS, NUM_FRAMES + 1, 9, 3)
    assert np.all(np.isfinite(newton_traj))
    mjx_cloth = mjx_traj[:, :, :9]
    # untouched world: the cloth has settled on the ground the same way
    np.testing.assert_allclose(mjx_cloth[1, PRESS_FRAME:], newton_traj[1, PRESS_FRAME:], atol=CLOTH_RESTING_TOL)
    # pressed world: cloth under the capsule at the end of the press
    np.testing.assert_allclose(mjx_cloth[0, PRESS_FRAME], newton_traj[0, PRESS_FRAME], atol=CLOTH_PRESSED_TOL)
    grasped = int(scene.grasp_indices[0])
    for traj in (mjx_cloth, newton_traj):
        assert np.abs(traj[:, :, grasped] - scene.cloth.vertices[grasped]).max() < GRASP_TOL


def _newton_loose_traj(scene, num_worlds: int) -> np.ndarray:
    rollout = get_backend("newton").make_rollout(scene, num_worlds, NUM_FRAMES)
    poses = tool_poses([0.0, 0.04][:num_worlds], jnp.float32)
    targets = grasp_targets(scene, jnp.float32)[:num_worlds]
    return np.asarray(rollout(rollout.initial_state(), poses, targets)[1])


@needs_newton
def test_dropped_and_pushed_sphere_agrees(scene, mjx_traj):
    newton_traj = _newton_loose_traj(scene, NUM_WORLDS)
    assert np.all(np.isfinite(newton_traj))
    # both engines: the sphere fell and rests on the ground in both worlds
    for traj in (mjx_traj, newton_traj):
        np.testing.assert_allclose(traj[:, SPHERE_SETTLED_FRAME:, 9, 2], scene.loose_radius, atol=SPHERE_REST_TOL)
    # world 0 pushed it along +x by about the same distance, world 1 did not
    np.testing.assert_allclose(mjx_traj[:, -1, 9, 0], newton_traj[:, -1, 9, 0], atol=SPHERE_PUSH_TOL)
    # the cloth beside it as in the cloth-only scene (during the slide the engines' frictional drag on
    # the pressed cloth differs by up to ~3.5 mm, so the pressed world is compared at the press)
    np.testing.assert_allclose(mjx_traj[0, PRESS_FRAME, :9], newton_traj[0, PRESS_FRAME, :9], atol=CLOTH_PRESSED_TOL)
    np.testing.assert_allclose(mjx_traj[1, PRESS_FRAME:, :9], newton_traj[1, PRESS_FRAME:, :9], atol=CLOTH_RESTING_TOL)


@needs_newton
def test_newton_worlds_with_loose_particles_are_independent(scene):
    """Each Newton world alone gives the same trajectory as the worlds together (loose-particle contact
    must not pair copies of a particle across worlds, which once gave NaN for B > 1)."""
    together = _newton_loose_traj(scene, NUM_WORLDS)
    alone = np.concatenate([_newton_loose_traj_world(scene, w) for w in range(NUM_WORLDS)], axis=0)
    assert np.all(np.isfinite(together))
    np.testing.assert_allclose(together, alone, atol=WORLD_INDEPENDENCE_TOL)


def _newton_loose_traj_world(scene, world: int) -> np.ndarray:
    """World ``world`` of the two-world motion, run alone (one Newton world)."""
    rollout = get_backend("newton").make_rollout(scene, 1, NUM_FRAMES)
    poses = tool_poses([0.0, 0.04], jnp.float32)[world : world + 1]
    targets = grasp_targets(scene, jnp.float32)[world : world + 1]
    return np.asarray(rollout(rollout.initial_state(), poses, targets)[1])


@needs_newton
def test_newton_gradient_matches_finite_differences(newton_cloth):
    """The MJX gradient of the same kind of loss is checked in tests/test_mjx.py (same scene, float64)."""
    rollout = newton_cloth[0]
    state = rollout.initial_state()
    targets = grasp_targets(rollout.scene, jnp.float32)

    def losses(offsets):
        traj = rollout(state, tool_poses(offsets, jnp.float32), targets)[1]
        return jnp.mean(traj[:, PRESS_FRAME, :, 2], axis=-1)

    grad = float(jax.grad(lambda dz: losses(jnp.stack([dz, dz]))[0])(jnp.float32(0.0)))
    pm = losses(jnp.asarray([NEWTON_FD_STEP, -NEWTON_FD_STEP], jnp.float32))
    fd = float((pm[0] - pm[1]) / (2 * NEWTON_FD_STEP))
    assert abs(fd) > 1e-3
    np.testing.assert_allclose(grad, fd, rtol=NEWTON_GRAD_RTOL)
