"""The optimiser registry: CEM and ReKep beside the gradient method, with their work counted.

CEM lowers the loss through a tiny Newton rollout; ReKep reaches the closed-form (Kabsch) pose of
a problem without physics and never calls the simulator; every method's rollout and substep
counters equal the executions counted inside the rollout itself.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import grasp_lift, tiny_scene

from smdjax import geometry
from smdjax.optim import KeypointProblem, OptimConfig, get_optimizer
from smdjax.sim import SimState
from smdjax.sim.newton import NewtonBackend

FRAMES = 6
START = np.array([0.5, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0], np.float32)


class CountingRollout:
    """A rollout that counts the world-rollouts it really executes (a host callback runs once per
    executed call, also inside ``jit`` and under ``value_and_grad``)."""

    def __init__(self, inner):
        self.inner, self.scene = inner, inner.scene
        self.num_worlds, self.num_frames = inner.num_worlds, inner.num_frames
        self.executed = 0

    def _count(self, _):
        self.executed += self.num_worlds

    def __call__(self, state, rigid_poses, grasp_targets):
        jax.debug.callback(self._count, rigid_poses[0, 0, 0])
        return self.inner(state, rigid_poses, grasp_targets)

    def initial_state(self):
        return self.inner.initial_state()


def _cloth_problem():
    body = np.array([[-0.05, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.02, 0.0]], np.float32)
    return KeypointProblem(
        rigid_body_points=body,
        deformable_particles=np.array([40, 45, 50], np.int32),
        deformable_offsets=np.zeros_like(body),
        plane_order=np.array([0, 1, 2], np.int32),
        table_points=body,
    )


def _run(method, scene, worlds, config):
    rollout = CountingRollout(NewtonBackend().make_rollout(scene, worlds, FRAMES))
    s0 = rollout.initial_state()
    optimizer = get_optimizer(method)
    result = optimizer(
        rollout,
        SimState(s0.particle_q, s0.particle_qd),
        START,
        np.repeat(START[None], config.num_waypoints, 0),
        grasp_lift(scene, worlds, FRAMES, 0.0),
        _cloth_problem(),
        config,
        step_fn=optimizer.make_step(rollout, config),
    )
    return result, rollout


def test_cem_lowers_the_loss_and_counts_forward_rollouts(scene):
    worlds = 16
    config = OptimConfig(method="cem", steps=6, num_waypoints=2, restarts=worlds, seed=1, cem_std_position=0.05)
    result, rollout = _run("cem", scene, worlds, config)
    first = float(result.loss_history[0, 0])  # world 0 of iteration 0: the initial guess
    best = float(result.terms["loss"])
    assert result.loss_history.shape == (6, worlds)
    assert best < 0.75 * first, (first, best)  # measured: 0.32 -> 0.21
    assert best == pytest.approx(float(np.min(result.loss_history)), rel=1e-6)
    assert result.poses.shape == (FRAMES + 1, 7)
    assert rollout.executed == 6 * worlds
    assert (result.rollouts, result.forward_rollouts, result.gradient_rollouts) == (6 * worlds, 6 * worlds, 0)
    assert result.substeps == 6 * worlds * scene.substeps * FRAMES


def test_gradient_counts_one_gradient_rollout_per_world_and_step(scene):
    worlds = 2
    config = OptimConfig(steps=3, num_waypoints=2, restarts=worlds)
    result, rollout = _run("gradient", scene, worlds, config)
    assert rollout.executed == 3 * worlds  # value_and_grad runs the forward pass once per step
    assert (result.rollouts, result.forward_rollouts, result.gradient_rollouts) == (6, 0, 6)
    assert result.substeps == 6 * scene.substeps * FRAMES


class _NoPhysics:
    """Only what ReKep may read from a rollout; calling it fails the test."""

    def __init__(self, scene, num_frames):
        self.scene, self.num_worlds, self.num_frames = scene, 1, num_frames

    def __call__(self, *args):
        raise AssertionError("ReKep must not run the simulator")


def test_rekep_reaches_the_kabsch_pose_without_physics():
    body = np.array([[0.1, 0.0, 0.0], [-0.08, 0.03, 0.0], [0.0, -0.06, 0.02], [0.02, 0.04, 0.05]], np.float32)
    true_pose = geometry.pose_from(
        jnp.array([0.32, -0.05, 0.09]), geometry.quat_exp(jnp.array([0.2, -0.35, 0.6]))
    )  # 41 deg from START
    targets = np.asarray(geometry.transform_points(true_pose, jnp.asarray(body)))
    q = np.zeros((1, 10, 3), np.float32)
    particles = np.array([7, 2, 9, 4], np.int32)
    offsets = np.full((4, 3), 0.01, np.float32)  # observed minus model: added to the held particles
    q[0, particles] = targets - offsets
    problem = KeypointProblem(
        rigid_body_points=body,
        deformable_particles=particles,
        deformable_offsets=offsets,
        plane_order=np.array([0, 1, 2], np.int32),
        table_points=np.zeros((0, 3), np.float32),  # no table term
    )
    config = OptimConfig(method="rekep", num_waypoints=3, w_smooth=0.0, seed=0)
    rollout = _NoPhysics(tiny_scene(), FRAMES)
    state = SimState(jnp.asarray(q), jnp.zeros_like(jnp.asarray(q)))
    result = get_optimizer("rekep")(
        rollout, state, START, np.repeat(START[None], 3, 0), np.zeros((1, FRAMES + 1, 0, 4)), problem, config
    )
    kabsch = geometry.fit_rigid_transform(jnp.asarray(body), jnp.asarray(targets))
    subgoal = jnp.asarray(result.waypoints[-1])
    assert np.linalg.norm(np.asarray(subgoal[:3] - kabsch[:3])) < 2e-3
    assert float(geometry.quat_angle(subgoal[3:], kabsch[3:])) < np.radians(1.0)
    assert result.terms["c_pos"] < 2e-3
    # the motion: from the current pose along the geodesic, the last waypoint at the last frame
    np.testing.assert_allclose(result.poses[0], START, atol=1e-6)
    np.testing.assert_allclose(result.poses[-1], result.waypoints[-1], atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(geometry.pose_retract(jnp.asarray(np.repeat(START[None], 3, 0)), jnp.asarray(result.deltas))),
        result.waypoints,
        atol=1e-5,
    )
    assert (result.rollouts, result.substeps) == (0, 0)
    assert 0 < result.objective_evaluations <= config.rekep_maxfun + 2 * config.rekep_maxiter * 7
    assert result.objective_evaluations == result.loss_history.shape[0]


def test_unknown_method_and_small_cem_population_are_clear_errors():
    with pytest.raises(ValueError, match=r"optim.method must be one of \['cem', 'gradient', 'rekep'\]"):
        get_optimizer("mppi")
    with pytest.raises(ValueError, match="population of at least 4"):
        _run("cem", tiny_scene(), 2, OptimConfig(method="cem", steps=1, num_waypoints=2, restarts=2))


def test_work_summary_sums_counters_and_keeps_unknown_as_none():
    from types import SimpleNamespace

    from smdjax.optim import WORK_COUNTERS, work_summary

    zero = dict.fromkeys(WORK_COUNTERS, 0)
    plan = SimpleNamespace(**{**zero, "rollouts": 80, "gradient_rollouts": 80, "substeps": 38400})
    replan = SimpleNamespace(**{**zero, "rollouts": 20, "gradient_rollouts": 20, "substeps": 4800})
    total = work_summary([plan, replan])
    assert total["optimizer_rollouts"] == 100 and total["optimizer_gradient_rollouts"] == 100
    assert total["optimizer_substeps"] == 43200 and total["optimizer_forward_rollouts"] == 0
    uncounted = SimpleNamespace(**dict.fromkeys(WORK_COUNTERS, None))
    assert work_summary([plan, uncounted])["optimizer_rollouts"] is None
