"""Waypoint optimiser: interpolation, and the loss goes down through a tiny Newton rollout."""

import jax.numpy as jnp
import numpy as np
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
