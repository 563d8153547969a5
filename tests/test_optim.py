"""Waypoint optimiser: interpolation, and the loss goes down through a tiny Newton rollout."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import grasp_lift

from smdjax import geometry
from smdjax.optim import KeypointProblem, OptimConfig, interpolate_waypoints, optimize_stage, waypoint_frames
from smdjax.sim import SimState
from smdjax.sim.newton import NewtonBackend

LOSS_DROP = 0.5  # the optimiser must at least halve the loss on the tiny scene
SEED = 0


def test_waypoint_interpolation_hits_waypoints():
    start = geometry.pose_identity()
    wps = jnp.stack([geometry.pose_from(jnp.array([0.1 * (k + 1), 0.0, 0.0])) for k in range(3)])
    poses = interpolate_waypoints(start, wps, 12)
    assert poses.shape == (13, 7)
    np.testing.assert_allclose(np.asarray(poses[0]), np.asarray(start), atol=1e-6)
    for k, f in enumerate(waypoint_frames(12, 3)):
        np.testing.assert_allclose(np.asarray(poses[f]), np.asarray(wps[k]), atol=1e-6)


def test_loss_goes_down_through_rollout(scene):
    frames, worlds = 6, 2
    rollout = NewtonBackend().make_rollout(scene, worlds, frames)
    s0 = rollout.initial_state()
    # pairs: capsule points should meet three cloth particles of the top layer near the opening
    particles = np.array([40, 45, 50], np.int32)
    body = np.array([[-0.05, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.02, 0.0]], np.float32)
    problem = KeypointProblem(
        rigid_body_points=body,
        deformable_particles=particles,
        deformable_offsets=np.zeros_like(body),
        plane_order=np.array([0, 1, 2], np.int32),
        table_points=body,
    )
    start = np.array([0.5, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0], np.float32)
    reference = np.repeat(start[None], 2, 0)
    config = OptimConfig(steps=12, learning_rate=0.03, final_learning_rate=0.01, num_waypoints=2, restarts=worlds)
    result = optimize_stage(
        rollout,
        SimState(s0.particle_q, s0.particle_qd),
        start,
        reference,
        grasp_lift(scene, worlds, frames, 0.0),
        problem,
        config,
    )
    first, best = float(result.loss_history[0, 0]), float(result.terms["loss"])
    assert np.isfinite(best)
    assert best < LOSS_DROP * first, (first, best)
    assert result.poses.shape == (frames + 1, 7)
    assert result.skipped_steps == 0


class _NanGradientRollout:
    """A rollout whose forward pass is finite but whose gradient is NaN (0 * d sqrt(0))."""

    num_worlds, num_frames, num_particles = 1, 4, 3

    def __call__(self, state, rigid_poses, grasp_targets):
        z = rigid_poses[:, :, 2]
        broken = 0.0 * jnp.sqrt(z - jax.lax.stop_gradient(z))  # value 0, gradient NaN
        traj = jnp.broadcast_to(state.particle_q[:, None], (1, self.num_frames + 1, 3, 3)) + broken[..., None, None]
        return state, traj


def _nan_gradient_setup():
    q = jnp.asarray(np.eye(3, dtype=np.float32)[None] * 0.1)
    problem = KeypointProblem(
        rigid_body_points=np.eye(3, dtype=np.float32) * 0.05,
        deformable_particles=np.arange(3, dtype=np.int32),
        deformable_offsets=np.zeros((3, 3), np.float32),
        plane_order=np.arange(3, dtype=np.int32),
        table_points=np.zeros((1, 3), np.float32),
    )
    return _NanGradientRollout(), q, problem, np.array([0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0], np.float32)


def test_nan_gradients_are_counted_and_reported_not_silent():
    rollout, q, problem, start = _nan_gradient_setup()
    config = OptimConfig(steps=3, num_waypoints=2, restarts=1)
    targets = np.zeros((1, rollout.num_frames + 1, 0, 4), np.float32)
    with pytest.warns(RuntimeWarning, match="3 of 3 updates were skipped"):
        result = optimize_stage(
            rollout, SimState(q, jnp.zeros_like(q)), start, np.repeat(start[None], 2, 0), targets, problem, config
        )
    assert result.skipped_steps == 3


def test_repeated_nan_gradients_stop_the_stage_with_a_finite_iterate():
    """A skipped update leaves the iterate (and so the NaN gradient) unchanged: after max_nonfinite
    skips the stage stops instead of letting apply_if_finite apply the NaN update."""
    rollout, q, problem, start = _nan_gradient_setup()
    config = OptimConfig(steps=12, num_waypoints=2, restarts=1, max_nonfinite=3)
    targets = np.zeros((1, rollout.num_frames + 1, 0, 4), np.float32)
    with pytest.warns(RuntimeWarning, match="3 of 12 updates were skipped.*stopped after 3 iterations"):
        result = optimize_stage(
            rollout, SimState(q, jnp.zeros_like(q)), start, np.repeat(start[None], 2, 0), targets, problem, config
        )
    assert result.skipped_steps == 3 and len(result.terms_history) == 3
    assert np.all(np.isfinite(result.deltas)) and np.all(np.isfinite(result.poses))


def test_book_seed1_pose_path_stays_stable_with_finite_gradient():
    """Regression: book seed 1 of the transfer sweep (demo seed 0) skipped 30 of 40 updates. Its
    11th iterate pressed the book's end face into particles held by robot A; a grasped particle in
    contact sat outside the explicit integrator's stability region (grasp damping at critical plus
    the contact damper: growth x1.053 per substep), the cloth exploded (to 258 m over these five
    frames) and the gradient overflowed (6.7e9 here, NaN over the whole horizon). Saved: that
    iterate's world-0 state at frame 12 and its poses and grasp targets for frames 12..17."""
    from smdjax.sim.health import check_health
    from smdjax.tasks import get_task

    data = np.load(Path(__file__).parent / "data" / "book_seed1_blowup.npz")
    scene = get_task("book").build({}, 1).scene
    frames = data["rigid_poses"].shape[0] - 1
    rollout = NewtonBackend().make_rollout(scene, 1, frames)
    state = SimState(jnp.asarray(data["particle_q"])[None], jnp.asarray(data["particle_qd"])[None])
    targets = jnp.asarray(data["grasp_targets"])[None]

    def lifted(poses):
        _, traj = rollout(state, poses, targets)
        return jnp.sum(traj[0, -1, :, 2]), traj

    (_, traj), grad = jax.value_and_grad(lifted, has_aux=True)(jnp.asarray(data["rigid_poses"])[None])
    check_health(np.asarray(traj), scene)  # max speed 1.06 m/s (was 9.0e3 m/s)
    assert np.all(np.isfinite(np.asarray(grad))) and np.abs(np.asarray(grad)).max() < 1e3  # 10.8 (was 6.7e9)
