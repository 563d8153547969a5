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


def _kernel_distances(points: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``rounded_box_distance`` of the contact kernels at ``points (N, 3)`` for one box row ``(11,)``."""
    import warp as wp
    from smdjax.kernels import contacts

    @wp.kernel
    def distances(x: wp.array[wp.vec3], r: wp.array[float], out_d: wp.array[float], out_n: wp.array[wp.vec3]):
        i = wp.tid()
        d, n = contacts.rounded_box_distance(
            x[i], wp.vec3(r[0], r[1], r[2]), wp.quat(r[3], r[4], r[5], r[6]), wp.vec3(r[7], r[8], r[9]), r[10]
        )
        out_d[i] = d
        out_n[i] = n

    x = wp.array(points.astype(np.float32), dtype=wp.vec3, device="cpu")
    out_d = wp.zeros(len(points), dtype=float, device="cpu")
    out_n = wp.zeros(len(points), dtype=wp.vec3, device="cpu")
    wp.launch(distances, dim=len(points), inputs=[x, wp.array(row.astype(np.float32), device="cpu"), out_d, out_n])
    return out_d.numpy().astype(np.float64), out_n.numpy().astype(np.float64)


def _box_row(rng, half, rounding):
    q = rng.normal(size=4)
    return np.concatenate([rng.normal(scale=0.1, size=3), q / np.linalg.norm(q), half, [rounding]])


def test_a_box_rounded_to_its_cross_section_is_a_cylinder():
    """A box of half extents (L, r, r) rounded by r against the signed distance of the cylinder of
    radius r and length 2 L, written independently (radial and axial distances)."""
    from smdjax.geometry_np import quat_to_matrix

    rng = np.random.default_rng(1)
    length, radius = 0.12, 0.015
    row = _box_row(rng, [length, radius, radius], radius)
    local = rng.uniform(-1.5, 1.5, size=(4000, 3)) * [length, 3 * radius, 3 * radius]
    points = local @ quat_to_matrix(row[3:7]).T + row[:3]
    radial, axial = np.linalg.norm(local[:, 1:], axis=1) - radius, np.abs(local[:, 0]) - length
    want = np.where(
        (radial > 0) & (axial > 0), np.hypot(np.maximum(radial, 0), np.maximum(axial, 0)), np.maximum(radial, axial)
    )
    got, normals = _kernel_distances(points, row)
    np.testing.assert_allclose(got, want, atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)


def test_rounded_box_normals_are_the_distance_gradient_and_zero_rounding_is_the_sharp_box():
    import warp as wp
    from smdjax.kernels import contacts

    rng = np.random.default_rng(2)
    row = _box_row(rng, [0.1, 0.03, 0.012], 0.009)
    points = row[:3] + rng.normal(scale=0.06, size=(500, 3))
    d, n = _kernel_distances(points, row)
    step = 1e-4
    grad = np.stack(
        [(_kernel_distances(points + step * e, row)[0] - _kernel_distances(points - step * e, row)[0]) / (2 * step)
         for e in np.eye(3)], axis=1,
    )  # fmt: skip
    from smdjax.geometry_np import quat_to_matrix
    from smdjax.meshes import rounded_box_distance

    local = (points - row[:3]) @ quat_to_matrix(row[3:7])
    np.testing.assert_allclose(rounded_box_distance(local, row[7:10], row[10]), d, atol=2e-6)  # the numpy twin
    smooth = np.linalg.norm(grad, axis=1) > 0.99  # away from the medial planes, where the gradient jumps
    assert smooth.mean() > 0.9
    np.testing.assert_allclose(n[smooth], grad[smooth], atol=2e-2)
    sharp = row.copy()
    sharp[10] = 0.0
    d0, n0 = _kernel_distances(points, sharp)

    @wp.kernel
    def box_only(x: wp.array[wp.vec3], r: wp.array[float], out_d: wp.array[float], out_n: wp.array[wp.vec3]):
        i = wp.tid()
        dd, nn = contacts.box_distance(
            x[i], wp.vec3(r[0], r[1], r[2]), wp.quat(r[3], r[4], r[5], r[6]), wp.vec3(r[7], r[8], r[9])
        )
        out_d[i] = dd
        out_n[i] = nn

    x = wp.array(points.astype(np.float32), dtype=wp.vec3, device="cpu")
    out_d, out_n = wp.zeros(len(points), dtype=float, device="cpu"), wp.zeros(len(points), dtype=wp.vec3, device="cpu")
    wp.launch(box_only, dim=len(points), inputs=[x, wp.array(sharp.astype(np.float32), device="cpu"), out_d, out_n])
    np.testing.assert_array_equal(d0, out_d.numpy())
    np.testing.assert_array_equal(n0, out_n.numpy())


def test_box_radii_are_checked():
    from smdjax.sim.base import RigidSpec

    rigid = RigidSpec(
        capsules=np.zeros((0, 7)),
        boxes=np.array([[0.0, 0.0, 0.0, 0, 0, 0, 1, 0.02, 0.01, 0.005]]),
        surface_points=np.zeros((1, 3)),
        mesh_vertices=np.zeros((0, 3)),
        mesh_faces=np.zeros((0, 3), np.int32),
        box_radii=np.array([0.006]),
    )
    with pytest.raises(ValueError, match="box_radii must be 1 radii in \\[0, each box's smaller y / z half extent\\]"):
        rigid.box_rows()
    assert dataclasses.replace(rigid, box_radii=None).box_rows()[0, 10] == 0.0
