"""The fixed-iteration MJX solver adapter (smdjax.sim.mjx_solver): version guard, equality, reverse mode."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
mjx = pytest.importorskip("mujoco.mjx")

from smdjax.sim import mjx_solver  # noqa: E402

#: Forward results of the adapter and of ``mjx.step`` agree to float32 rounding.
STEP_ATOL = 1e-6
NUM_STEPS = 5

# A sphere (three slide joints) pressed into the ground by gravity and a side push: contacts with friction.
_MJCF = """
<mujoco>
  <option timestep="0.002" iterations="8" ls_iterations="8" solver="Newton"/>
  <worldbody>
    <geom type="plane" size="0 0 1" friction="0.5"/>
    <body pos="0 0 0.0095">
      <joint type="slide" axis="1 0 0"/><joint type="slide" axis="0 1 0"/><joint type="slide" axis="0 0 1"/>
      <geom type="sphere" size="0.01" mass="0.003"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def model_and_data():
    mj_model = mujoco.MjModel.from_xml_string(_MJCF)
    model = mjx.put_model(mj_model, impl="jax")
    data = mjx.make_data(model, impl="jax").replace(qvel=jnp.array([0.2, 0.0, -0.1]))
    return model, data


def test_version_guard(monkeypatch):
    mjx_solver.check_supported.__wrapped__()  # the installed versions are supported
    monkeypatch.setattr(mjx_solver, "_versions", lambda: ("9.9.0", "9.9.0"))
    with pytest.raises(RuntimeError, match="written against mujoco-mjx"):
        mjx_solver.check_supported.__wrapped__()


def _roll(step, model, data, num_steps=NUM_STEPS):
    def body(d, _):
        d = step(model, d)
        return d, d.qpos

    return jax.lax.scan(body, data, None, length=num_steps)[1]


@pytest.mark.slow
def test_adapter_equals_mjx_step_and_differentiates(model_and_data):
    model, data = model_and_data
    stock = jax.jit(lambda d: _roll(mjx.step, model, d))(data)
    ours = jax.jit(lambda d: _roll(lambda m, x: mjx_solver.step(m, x, early_exit=True), model, d))(data)
    assert np.asarray(ours)[-1, 2] < 0.0095  # it did push into the ground: the solver ran
    np.testing.assert_allclose(np.asarray(ours), np.asarray(stock), atol=STEP_ATOL)

    def final_x(step, vx):
        return _roll(step, model, data.replace(qvel=data.qvel.at[0].set(vx)))[-1, 0]

    with pytest.raises(ValueError, match="[Rr]everse-mode differentiation does not work"):
        jax.grad(lambda v: final_x(mjx.step, v))(0.2)  # why the adapter exists
    grad = jax.grad(lambda v: final_x(mjx_solver.step, v))(0.2)
    assert np.isfinite(float(grad)) and float(grad) > 0.0


@pytest.mark.slow  # about a minute of MJX compilation for one regression
def test_float32_gradients_stay_finite_once_the_solver_has_converged():
    """Regression: a held cloth corner (grasp spring) plus free fall converges within the warm start
    after a few substeps; MJX's line search from a converged iterate has a ~0 search direction and
    its float32 backward pass returned NaN for every input (so the optimiser skipped every update).
    The adapter skips such iterations (see ``mjx_solver.solve``)."""
    from smdjax.sim import get_backend
    from smdjax.sim.mjx import patch_scene

    scene = patch_scene(resolution=3)  # float32, 8 substeps a frame, corner 0 held
    rollout = get_backend("mjx").make_rollout(scene, 1, 1)
    state = rollout.initial_state()
    grasp = np.asarray(scene.grasp_indices)
    held = np.concatenate([scene.cloth.vertices[grasp], np.ones((len(grasp), 1))], -1)
    targets = jnp.asarray(np.broadcast_to(held, (1, 2, len(grasp), 4)), jnp.float32)
    poses = jnp.asarray([[[0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0]] * 2], jnp.float32)  # tool far above

    def centre_height(p, t):
        return jnp.sum(rollout(state, p, t)[1][:, 1, 4, 2])

    d_poses, d_targets = jax.grad(centre_height, argnums=(0, 1))(poses, targets)
    assert state.particle_q.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(d_poses))) and np.all(np.isfinite(np.asarray(d_targets)))
    assert np.abs(np.asarray(d_targets)).max() > 0.0  # the held corner does pull on the centre


def _peanuts_scene():
    from smdjax.tasks import get_task

    instance = get_task("peanuts").build({}, 0)
    return instance.scene, np.asarray(instance.rigid_initial_pose, np.float32)


def test_the_default_solver_of_a_large_scene_is_newton():
    """The peanuts bag (98 particles, 294 dofs) is solved by Newton unless CG is asked for by name."""
    from smdjax.sim.mjx import MjxOptions, solver_for

    scene, _ = _peanuts_scene()
    assert 3 * scene.num_particles > 200
    assert solver_for(scene) == "newton" and solver_for(scene, MjxOptions(solver="cg")) == "cg"


#: Largest |d(sum of final heights) / d(robot A's targets)| over one frame of the resting peanuts
#: scene: Newton gives 0.89 (measured), CG's unconverged iterations 5e9..6e10 (float32 overflows
#: within three frames of the episode's horizons).
BOUNDED_GRADIENT = 10.0
EXPLODED_GRADIENT = 1e6


@pytest.mark.slow
def test_gradient_through_one_frame_of_the_peanuts_scene_stays_bounded():
    """Regression: the MJX peanuts episode's NaN gradients. One frame (16 substeps) of the scene at
    rest, float32: through CG's iterations the gradient grows ~1e10; through Newton's it is O(1).
    (Slow: each solver compiles the 294-dof rollout's gradient for ~2-3 min on 2 CPU cores.)"""
    from smdjax.sim import get_backend

    scene, tool_pose = _peanuts_scene()
    grasp = np.asarray(scene.grasp_indices)
    held = np.concatenate([scene.initial_positions()[grasp], np.ones((len(grasp), 1))], -1)
    targets = jnp.asarray(np.broadcast_to(held, (1, 2, len(grasp), 4)), jnp.float32)
    poses = jnp.asarray(np.broadcast_to(tool_pose, (1, 2, 7)))

    def largest_gradient(solver):
        rollout = get_backend("mjx", solver=solver).make_rollout(scene, 1, 1)
        state = rollout.initial_state()
        grad = jax.grad(lambda t: jnp.sum(rollout(state, poses, t)[1][:, -1, :, 2]))(targets)
        return float(np.max(np.abs(np.asarray(grad)[..., :3])))

    assert largest_gradient("auto") < BOUNDED_GRADIENT
    assert largest_gradient("cg") > EXPLODED_GRADIENT  # why "auto" is not CG
