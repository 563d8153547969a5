"""Heterogeneous batched Newton rollouts: world b of one batched rollout equals scenes[b] alone.

Three tiny scenes that differ in everything a batch may vary: mesh and particle count (a two-layer
pocket with seams, a flat sheet, a sheet with loose pieces), rigid body (capsule, boxes, capsule +
box), grasp set (1, 2, 0 particles), physics (stiffness, damping, friction, masses, contact
parameters, ground height, gravity) and initial state.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_scene
from smdjax.scenes.cloth import grid_faces

from smdjax.sim import (
    BatchedBackend,
    BatchedRollout,
    BatchLayout,
    ClothSpec,
    RigidSpec,
    SceneSpec,
    SimState,
    SimulationError,
)
from smdjax.sim.health import check_batched_health
from smdjax.sim.newton import NewtonBackend

FRAMES = 5
# On the CPU Warp runs a kernel's threads in order, so every particle's forces are summed in the same
# order in a batch as alone and the trajectories agree bit for bit; the tolerance only leaves room for
# float32 round-off [m] should a future Warp reorder the sums (CUDA atomics do).
TRAJECTORY_ATOL = 1e-6
# Gradients through ~80 substeps are O(1)-O(100); the same argument, relative to their scale.
GRADIENT_RTOL, GRADIENT_ATOL = 1e-5, 1e-5


def sheet_scene() -> SceneSpec:
    """A 5x5 flat sheet (25 particles) under two boxes, two grasped corners, stiffer and heavier."""
    xs = np.linspace(-0.1, 0.1, 5)
    grid = np.stack(np.meshgrid(xs, xs, indexing="ij"), -1).reshape(-1, 2)
    vertices = np.concatenate([grid, np.full((25, 1), 0.008)], axis=1)
    cloth = ClothSpec(
        vertices=vertices,
        faces=grid_faces(np.arange(25).reshape(5, 5)),
        particle_mass=0.004,
        particle_radius=0.008,
        stretch_stiffness=120.0,
        stretch_damping=0.1,
        bend_stiffness=3e-3,
        bend_damping=2e-4,
    )
    boxes = np.array(
        [[0.0, 0.0, 0.0, 0, 0, 0, 1, 0.03, 0.03, 0.02], [0.05, 0.0, 0.0, 0, 0, 0.3826834, 0.9238795, 0.02, 0.01, 0.01]]
    )
    rigid = RigidSpec(np.zeros((0, 7)), boxes, np.zeros((1, 3)), np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    return SceneSpec(
        cloth=cloth,
        rigid=rigid,
        grasp_indices=np.array([0, 4]),
        substeps=16,
        contact_stiffness=300.0,
        contact_damping=0.8,
        friction=0.6,
        friction_stiffness=0.3,
        grasp_stiffness=80.0,
        ground_height=0.002,
        gravity=7.0,
    )


def loose_scene() -> SceneSpec:
    """A 4x4 sheet with three loose pieces on it, a capsule and a box, nothing grasped."""
    xs = np.linspace(-0.06, 0.06, 4)
    grid = np.stack(np.meshgrid(xs, xs, indexing="ij"), -1).reshape(-1, 2)
    cloth = ClothSpec(
        vertices=np.concatenate([grid, np.full((16, 1), 0.006)], axis=1),
        faces=grid_faces(np.arange(16).reshape(4, 4)),
        particle_mass=0.003,
        stretch_stiffness=40.0,
    )
    rigid = RigidSpec(
        capsules=np.array([[-0.05, 0.0, 0.0, 0.05, 0.0, 0.0, 0.015]]),
        boxes=np.array([[0.0, 0.04, 0.0, 0, 0, 0, 1, 0.02, 0.01, 0.01]]),
        surface_points=np.zeros((1, 3)),
        mesh_vertices=np.zeros((0, 3)),
        mesh_faces=np.zeros((0, 3), np.int32),
    )
    loose = np.array([[0.0, 0.0, 0.03], [0.021, 0.0, 0.03], [0.0, 0.021, 0.05]])
    return SceneSpec(
        cloth=cloth,
        rigid=rigid,
        grasp_indices=np.zeros(0, np.int32),
        substeps=16,
        contact_stiffness=250.0,
        contact_damping=0.6,
        loose_particles=loose,
        loose_radius=0.01,
        loose_mass=0.004,
    )


def motion(scene: SceneSpec, kind: int) -> tuple[np.ndarray, np.ndarray]:
    """Tool poses ``(F+1, 7)`` pressing/sliding over the cloth and grasp targets ``(F+1, G, 4)`` lifting."""
    s = np.linspace(0.0, 1.0, FRAMES + 1)
    poses = np.zeros((FRAMES + 1, 7), np.float32)
    poses[:, 6] = 1.0
    if kind == 0:  # the pocket: capsule sliding in along x at the opening
        poses[:, 0] = 0.45 - 0.25 * s
        poses[:, 2] = 0.03
    else:  # press down onto the sheet and drag along y
        poses[:, 1] = 0.02 * s
        poses[:, 2] = 0.06 - 0.035 * s
    g = np.asarray(scene.grasp_indices)
    targets = np.zeros((FRAMES + 1, g.size, 4), np.float32)
    targets[..., :3] = scene.cloth.vertices[g][None]
    targets[..., 2] += 0.04 * s[:, None]
    targets[..., 3] = 1.0
    return poses, targets


@pytest.fixture(scope="module")
def scenes():
    pocket = tiny_scene()
    # a random initial deformation and initial velocities of its own
    rng = np.random.default_rng(0)
    q0 = pocket.initial_positions() + rng.normal(0, 0.002, (pocket.num_particles, 3)).astype(np.float32)
    pocket = dataclasses.replace(pocket, initial_particle_q=q0)
    return [pocket, sheet_scene(), loose_scene()]


@pytest.fixture(scope="module")
def batched(scenes):
    return NewtonBackend().make_batched_rollout(scenes, FRAMES)


def inputs(layout: BatchLayout, kinds):
    motions = [motion(s, k) for s, k in zip(layout.scenes, kinds)]
    poses = jnp.asarray(np.stack([m[0] for m in motions]))
    targets = jnp.asarray(layout.pad_grasp_targets([m[1] for m in motions]))
    return poses, targets


def loss_weights(layout: BatchLayout, seed: int = 0) -> jax.Array:
    w = np.random.default_rng(seed).normal(size=(layout.num_worlds, layout.max_particles, 3)).astype(np.float32)
    return jnp.asarray(w * layout.particle_mask[..., None])


def weighted_final(rollout, q, poses, targets, w):
    state = SimState(q, jnp.zeros_like(q))
    _, traj = rollout(state, poses, targets)
    return jnp.sum(traj[:, -1] * w)


def test_layout_pads_and_masks(batched, scenes):
    assert isinstance(batched, BatchedRollout) and isinstance(NewtonBackend(), BatchedBackend)
    layout = batched.layout
    assert layout.max_particles == max(s.num_particles for s in scenes) == 53
    assert layout.max_grasps == 2
    np.testing.assert_array_equal(layout.particle_mask.sum(1), [53, 25, 19])
    np.testing.assert_array_equal(layout.grasp_mask, [[True, False], [True, True], [False, False]])
    q = np.asarray(batched.initial_state().particle_q)
    np.testing.assert_array_equal(q[0], scenes[0].initial_positions())
    np.testing.assert_array_equal(q[2, :19], scenes[2].initial_positions())
    assert np.all(q[1, 25:] == 0.0)


def test_each_world_equals_its_scene_alone(batched, scenes):
    layout = batched.layout
    kinds = [0, 1, 1]
    poses, targets = inputs(layout, kinds)
    final, traj = batched(batched.initial_state(), poses, targets)
    traj = np.asarray(traj)
    check_batched_health(traj, layout)
    backend = NewtonBackend()
    for b, scene in enumerate(scenes):
        alone = backend.make_rollout(scene, 1, FRAMES)
        p, t = motion(scene, kinds[b])
        _, ref = alone(alone.initial_state(), jnp.asarray(p[None]), jnp.asarray(t[None]))
        n = scene.num_particles
        np.testing.assert_allclose(traj[b, :, :n], np.asarray(ref)[0], atol=TRAJECTORY_ATOL, err_msg=f"world {b}")
        # the scene moved (the comparison is not between two resting cloths)
        assert np.abs(traj[b, -1, :n] - traj[b, 0, :n]).max() > 2e-3
        # padding particles stay where they were put
        np.testing.assert_array_equal(traj[b, :, n:], np.broadcast_to(traj[b, :1, n:], traj[b, :, n:].shape))
    np.testing.assert_array_equal(np.asarray(final.particle_q), traj[:, -1])


def test_gradients_of_each_world_equal_its_scene_alone(batched, scenes):
    layout = batched.layout
    kinds = [0, 1, 1]
    poses, targets = inputs(layout, kinds)
    w = loss_weights(layout)
    q0 = batched.initial_state().particle_q
    grads = jax.grad(weighted_final, argnums=(1, 2, 3))(batched, q0, poses, targets, w)
    g_q, g_poses, g_targets = (np.asarray(g) for g in grads)
    assert np.abs(g_poses).max() > 1e-3  # the tools touch the cloth: the pose gradients are not all zero
    backend = NewtonBackend()
    for b, scene in enumerate(scenes):
        n, g = scene.num_particles, scene.grasp_indices.shape[0]
        alone = backend.make_rollout(scene, 1, FRAMES)
        p, t = motion(scene, kinds[b])
        ref = jax.grad(weighted_final, argnums=(1, 2, 3))(
            alone, alone.initial_state().particle_q, jnp.asarray(p[None]), jnp.asarray(t[None]), w[b : b + 1, :n]
        )
        ref_q, ref_poses, ref_targets = (np.asarray(r)[0] for r in ref)
        tol = {"rtol": GRADIENT_RTOL, "atol": GRADIENT_ATOL, "err_msg": f"world {b}"}
        np.testing.assert_allclose(g_q[b, :n], ref_q, **tol)
        np.testing.assert_allclose(g_poses[b], ref_poses, **tol)
        np.testing.assert_allclose(g_targets[b, :, :g], ref_targets, **tol)
        # padding particles: identity through the rollout, zero from the (masked) loss; padding grasp rows: 0
        np.testing.assert_array_equal(g_q[b, n:], 0.0)
        np.testing.assert_array_equal(g_targets[b, :, g:], 0.0)


def test_padding_grasp_rows_hold_nothing(batched):
    layout = batched.layout
    poses, targets = inputs(layout, [0, 1, 1])
    state = batched.initial_state()
    _, ref = batched(state, poses, targets)
    # weight 1 and a far target in every padding row must not change anything
    junk = np.asarray(targets).copy()
    for b, real in enumerate(layout.grasp_mask):
        junk[b][:, ~real] = [1.0, 1.0, 1.0, 1.0]
    assert not np.array_equal(junk, np.asarray(targets))
    _, traj = batched(state, poses, jnp.asarray(junk))
    np.testing.assert_array_equal(np.asarray(traj), np.asarray(ref))


def test_per_world_physics_changes_only_its_world(scenes):
    base = scenes[1]
    soft = dataclasses.replace(
        base,
        cloth=dataclasses.replace(base.cloth, stretch_stiffness=30.0, bend_stiffness=1e-4, particle_mass=0.002),
        friction=0.1,
        contact_stiffness=500.0,
        gravity=9.81,
        grasp_stiffness=30.0,
    )
    backend = NewtonBackend()
    pair = backend.make_batched_rollout([base, soft], FRAMES)
    p, t = motion(base, 1)
    poses, targets = jnp.asarray(np.stack([p, p])), jnp.asarray(np.stack([t, t]))
    _, traj = pair(pair.initial_state(), poses, targets)
    traj = np.asarray(traj)
    for b, scene in enumerate([base, soft]):
        alone = backend.make_rollout(scene, 1, FRAMES)
        _, ref = alone(alone.initial_state(), poses[:1], targets[:1])
        np.testing.assert_allclose(traj[b], np.asarray(ref)[0], atol=TRAJECTORY_ATOL)
    # same mesh, same commands: only the physics differs, and it shows
    assert np.abs(traj[0, -1] - traj[1, -1]).max() > 1e-3


def test_copies_equal_the_replicated_rollout(scenes):
    """``make_rollout(scene, B)`` (replicated model) and a batch of the same scene listed B times agree."""
    scene = scenes[2]
    backend = NewtonBackend()
    copies = backend.make_rollout(scene, 2, FRAMES)
    listed = backend.make_batched_rollout([scene, dataclasses.replace(scene)], FRAMES)
    assert not listed.layout.homogeneous  # two scene objects: built world by world
    p, t = motion(scene, 1)
    poses = jnp.asarray(np.stack([p, p + np.array([0, 0.01, 0, 0, 0, 0, 0], np.float32)]))
    targets = jnp.asarray(np.stack([t, t]))
    _, a = copies(copies.initial_state(), poses, targets)
    _, b = listed(listed.initial_state(), poses, targets)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=TRAJECTORY_ATOL)


def test_bad_batches_are_rejected(scenes):
    backend = NewtonBackend()
    with pytest.raises(ValueError, match="share substeps"):
        backend.make_batched_rollout([scenes[0], dataclasses.replace(scenes[1], substeps=8)], FRAMES)
    with pytest.raises(ValueError, match="at least one scene"):
        BatchLayout(())
    with pytest.raises(ValueError, match="grasp targets of world 1"):
        BatchLayout(tuple(scenes)).pad_grasp_targets([np.zeros((3, 1, 4)), np.zeros((3, 1, 4)), np.zeros((3, 0, 4))])


def test_health_check_names_the_world(batched):
    layout = batched.layout
    traj = np.zeros((3, 2, layout.max_particles, 3), np.float32)
    traj[2, 1, 5] = np.nan
    with pytest.raises(SimulationError, match="world 2"):
        check_batched_health(traj, layout)
    # padding of world 1 far away is not a blow-up
    traj[2, 1, 5] = 0.0
    traj[1, :, 30:] = 1e3
    check_batched_health(traj, layout)
