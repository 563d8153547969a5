"""MJX backend: scene building, batched rollouts, limits and reverse-mode gradients vs finite differences.

One small scene (3x3 cloth patch, a capsule tool with a pusher capsule, one grasped corner, one loose
sphere) in float64, two worlds, so
the forward rollout and its gradient compile once for the whole module (the jitted rollout is
shared by every rollout of equal structure; tests/test_cross_backend.py reuses it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco.mjx")

from smdjax.sim import get_backend  # noqa: E402
from smdjax.sim import mjx as smd_mjx  # noqa: E402
from smdjax.sim.base import Rollout  # noqa: E402

NUM_WORLDS = 2
NUM_FRAMES = 12
#: Frame at which the tool has finished pressing (then it slides +x and the pusher pushes the sphere).
PRESS_FRAME = 6
#: Lowest tool height [m]: 2 mm overlap with a particle resting on the ground (radii 6 + 15 mm).
TOOL_LOWEST_Z = 0.025
#: Slide of the tool along +x after pressing [m].
PUSH_DISTANCE = 0.02
#: Finite-difference step of the tool height [m] and the allowed relative AD/FD mismatch (float64).
#: Over 12 frames of pressing and sliding contact they differ by 3.7 % (measured): MJX's line search
#: brackets its step discretely and contacts switch between sticking and sliding, so the rollout is
#: only piecewise smooth at this scale; single-contact steps agree to ~1e-8 (DESIGN.md).
FD_STEP = 1e-5
GRAD_RTOL = 0.05
#: How far (m) the grasped corner may sit from its target when held (spring sag under gravity).
GRASP_TOL = 0.01
#: A resting particle may sink this far below its radius into the ground [m] (soft contact).
GROUND_PENETRATION_TOL = 0.004


def small_scene():
    """3x3 cloth patch + capsule tool with a pusher capsule + one loose sphere (same in test_cross_backend)."""
    return smd_mjx.patch_scene(resolution=3, size=0.06, height=0.012, substeps=8, frame_dt=1.0 / 60.0, pusher=True)


def tool_poses(z_offsets, dtype=jnp.float64) -> jnp.ndarray:
    """Tool poses ``(B, F+1, 7)``: descend onto the patch, then slide +x; one z offset [m] per world."""
    f = np.arange(NUM_FRAMES + 1)
    z = 0.045 + (TOOL_LOWEST_Z - 0.045) * np.minimum(f / PRESS_FRAME, 1.0)
    x = PUSH_DISTANCE * np.clip((f - PRESS_FRAME) / (NUM_FRAMES - PRESS_FRAME), 0.0, 1.0)
    poses = jnp.zeros((len(z_offsets), NUM_FRAMES + 1, 7), dtype).at[..., 6].set(1.0)
    poses = poses.at[..., 0].set(jnp.asarray(x, dtype)[None])
    return poses.at[..., 2].set(jnp.asarray(z, dtype)[None] + jnp.asarray(z_offsets, dtype)[:, None])


def grasp_targets(scene, weight: float = 1.0, dtype=jnp.float64) -> jnp.ndarray:
    grasp = np.asarray(scene.grasp_indices)
    t = np.concatenate([scene.cloth.vertices[grasp], np.full((len(grasp), 1), weight)], axis=-1)
    return jnp.asarray(np.broadcast_to(t, (NUM_WORLDS, NUM_FRAMES + 1, len(grasp), 4)), dtype)


@pytest.fixture(scope="module")
def x64():
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module")
def rollout(x64):
    return get_backend("mjx").make_rollout(small_scene(), NUM_WORLDS, NUM_FRAMES)


def test_mjcf_maps_scene_to_bodies_tendons_and_contact_pairs():
    import mujoco

    scene = smd_mjx.patch_scene(resolution=3, num_loose=2)
    model = mujoco.MjModel.from_xml_string(smd_mjx.build_mjcf(scene))
    pairs, rest, stiffness, _ = smd_mjx.cloth_springs(scene)
    assert model.nv == 3 * scene.num_particles
    assert model.ntendon == len(pairs) and np.all(rest > 0) and np.all(stiffness > 0)
    assert model.nmocap == 1
    # 12 grid edges + 4 diagonals stretch springs; 4 + 4 + 4 + 4 -> 8 interior edges give bending springs
    assert len(pairs) == 16 + 8
    assert smd_mjx.contact_pair_count(scene) == 9 * 2 + 2 * (2 + 9) + 1


def test_size_limit_has_clear_error():
    with pytest.raises(smd_mjx.MjxSceneTooLarge, match="particles, the limit is"):
        smd_mjx.build_mjcf(smd_mjx.patch_scene(resolution=17))
    with pytest.raises(ValueError, match="unknown MJX backend options"):
        get_backend("mjx", iterations=3)


def test_rollout_protocol_shapes_and_physics(rollout):
    scene = rollout.scene
    num_p = scene.num_particles
    assert isinstance(rollout, Rollout) and num_p == 10
    state = rollout.initial_state()
    assert state.particle_q.shape == (NUM_WORLDS, num_p, 3)
    poses = tool_poses([0.0, 0.04])  # world 1 stays well above the cloth and the sphere
    final, traj = rollout(state, poses, grasp_targets(scene))
    assert traj.shape == (NUM_WORLDS, NUM_FRAMES + 1, num_p, 3)
    assert final.particle_q.shape == final.particle_qd.shape == (NUM_WORLDS, num_p, 3)
    traj = np.asarray(traj)
    smd_mjx.check_trajectory(scene, traj, final.particle_qd)
    np.testing.assert_allclose(traj[:, 0], np.asarray(state.particle_q))
    np.testing.assert_allclose(traj[:, -1], np.asarray(final.particle_q))
    cloth = traj[:, :, :9]
    assert cloth[..., 2].min() > scene.cloth.particle_radius - GROUND_PENETRATION_TOL
    # the pressed world's centre particle sits lower than the untouched world's
    centre = 4
    assert traj[0, PRESS_FRAME, centre, 2] < traj[1, PRESS_FRAME, centre, 2] - 1e-4
    grasped = int(scene.grasp_indices[0])
    assert np.linalg.norm(traj[:, -1, grasped] - scene.cloth.vertices[grasped], axis=-1).max() < GRASP_TOL
    # the loose sphere fell onto the ground; in world 0 the pusher pushed it along +x, in world 1 not
    sphere = traj[:, -1, 9]
    np.testing.assert_allclose(sphere[:, 2], scene.loose_radius, atol=GROUND_PENETRATION_TOL)
    assert sphere[0, 0] - scene.loose_particles[0, 0] > 0.5 * (PUSH_DISTANCE - smd_mjx.PUSHER_GAP)
    assert abs(sphere[1, 0] - scene.loose_particles[0, 0]) < 1e-3
    with pytest.raises(ValueError, match="rigid_poses has shape"):
        rollout(state, poses[:, :-1], grasp_targets(scene))


@pytest.mark.slow  # ~40-75 s of MJX compiles; the float32 finiteness test stays in the default suite
def test_gradient_matches_central_differences(rollout):
    """d(loss)/d(tool height offset), loss = mean cloth z at the press frame + sphere x at the end.

    World 0 runs at offset +h, world 1 at -h; one ``value_and_grad`` gives both losses (the central
    difference) and both reverse-mode gradients (their mean is the derivative at 0 to O(h^2)), so
    the gradient compiles once.
    """
    scene = rollout.scene
    state = rollout.initial_state()
    targets = grasp_targets(scene)

    def total(offsets):
        traj = rollout(state, tool_poses(offsets), targets)[1]
        per_world = jnp.mean(traj[:, PRESS_FRAME, :9, 2], axis=-1) + traj[:, -1, 9, 0]
        return jnp.sum(per_world), per_world

    (_, per_world), grads = jax.value_and_grad(total, has_aux=True)(jnp.array([FD_STEP, -FD_STEP]))
    fd = float((per_world[0] - per_world[1]) / (2 * FD_STEP))
    ad = float(jnp.mean(grads))
    assert np.all(np.isfinite(np.asarray(grads)))
    assert abs(fd) > 1e-3, "the tool must touch the cloth for this check to mean anything"
    np.testing.assert_allclose(ad, fd, rtol=GRAD_RTOL)


def test_task_scenes_build_or_refuse_clearly():
    """peanuts (default) and a coarse racket build as MJX models; the default racket is refused."""
    import mujoco

    from smdjax.tasks import get_task

    peanuts = get_task("peanuts").build({}, 0).scene
    model = mujoco.MjModel.from_xml_string(smd_mjx.build_mjcf(peanuts))
    assert model.nv == 3 * peanuts.num_particles and model.nmocap == 1
    racket_task = get_task("racket")
    small_racket = racket_task.build({"cell_size": 0.1}, 0).scene
    assert mujoco.MjModel.from_xml_string(smd_mjx.build_mjcf(small_racket)).nv == 3 * small_racket.num_particles
    with pytest.raises(smd_mjx.MjxSceneTooLarge, match="sim.backend=newton"):
        smd_mjx.build_mjcf(racket_task.build({}, 0).scene)


_WITHOUT_WARP = """
import sys
sys.modules["warp"] = None  # any `import warp` now raises ImportError
import jax.numpy as jnp
import numpy as np
import smdjax.pipeline  # noqa: F401  (the episode's module graph)
from smdjax.sim import get_backend
from smdjax.sim import mjx as smd_mjx
from smdjax.sim.health import check_health
scene = smd_mjx.patch_scene(resolution=2, size=0.04)
rollout = get_backend("mjx").make_rollout(scene, 1, 1)
poses = jnp.zeros((1, 2, 7)).at[..., 6].set(1.0).at[..., 2].set(0.1)
grasp = np.asarray(scene.grasp_indices)
held = np.concatenate([scene.cloth.vertices[grasp], np.ones((grasp.size, 1))], axis=-1)
_, traj = rollout(rollout.initial_state(), poses, jnp.asarray(np.broadcast_to(held, (1, 2, grasp.size, 4))))
check_health(np.asarray(traj), scene)
loaded = sorted(m for m in sys.modules if m.startswith(("newton", "smdjax.sim.newton", "smdjax.kernels")))
assert not loaded, loaded
print("ok", np.asarray(traj).shape)
"""


def test_mjx_rollout_and_health_check_run_without_warp():
    """An MJX episode's modules, a rollout and the health check never need Warp or Newton.

    mujoco.mjx itself tries ``import warp`` (for its optional Warp implementation) and carries on
    without it, so the subprocess makes Warp unimportable instead of checking ``sys.modules``.
    """
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", _WITHOUT_WARP], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "ok (1, 2, 4, 3)" in done.stdout
