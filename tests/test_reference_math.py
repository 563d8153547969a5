"""The keypoint costs, C_sparse and FPS against independent numpy float64 implementations of the
paper's equations (section 4.B/C), over triangle sizes from 1 mm to 1 m, and on bad inputs.

The references are written from the paper, not from smdjax: c_pos = 1/N_s sum |k_r - k_d|,
n = (k2 - k1) x (k3 - k1) / |(k2 - k1) x (k3 - k1)|, c_ori = arccos(n_r . n_d).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smdjax import costs, geometry, sparse

#: Leg lengths of the keypoint triangles [m]: 1 mm to 1 m.
LEG_LENGTHS = (1e-3, 2e-3, 5e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0)
#: Tilt between the two triangles' planes [rad].
TILTS = (0.0, 0.2, 1.0, 2.5, np.pi - 1e-3)
#: Where the triangles sit [m]: a realistic distance from the world origin.
OFFSET = np.array([0.3, -0.2, 0.15])
#: Allowed angle error [rad]. float64: rounding only. float32: the keypoint coordinates near
#: OFFSET carry 0.5 ulp(0.3 m) = 1.5e-8 m of rounding, a relative error of 1.5e-5 on 1 mm legs.
ANGLE_TOL = {np.float64: 1e-7, np.float32: 2e-4}


def reference_normal(k1, k2, k3):
    c = np.cross(np.subtract(k2, k1), np.subtract(k3, k1))
    return c / np.linalg.norm(c)


def reference_orientation_cost(rigid_plane, deformable_plane):
    """arccos(n_r . n_d) [rad] in float64 (the paper's directional cost)."""
    n_r = reference_normal(*np.asarray(rigid_plane, np.float64))
    n_d = reference_normal(*np.asarray(deformable_plane, np.float64))
    return float(np.arccos(np.clip(np.dot(n_r, n_d), -1.0, 1.0)))


def reference_position_cost(rigid, deformable):
    return float(np.mean(np.linalg.norm(np.asarray(rigid, np.float64) - np.asarray(deformable, np.float64), axis=1)))


def triangle_pair(leg, tilt, rng):
    """Two right triangles with legs ``leg`` [m] whose planes differ by ``tilt`` [rad], randomly
    rotated and moved near OFFSET."""
    base = np.array([[0.0, 0.0, 0.0], [leg, 0.0, 0.0], [0.0, leg, 0.0]])
    tilted = np.array([[0.0, 0.0, 0.0], [leg, 0.0, 0.0], [0.0, leg * np.cos(tilt), leg * np.sin(tilt)]])
    q = rng.normal(size=4)
    rot = np.asarray(geometry.quat_to_matrix(jnp.asarray(q / np.linalg.norm(q))), np.float64)
    shift = rng.normal(size=3) * leg
    return base @ rot.T + OFFSET, tilted @ rot.T + OFFSET + shift


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_directional_cost_matches_paper_equation_from_1mm_to_1m(dtype):
    rng = np.random.default_rng(0)
    worst = 0.0
    with jax.enable_x64(dtype == np.float64):
        for leg in LEG_LENGTHS:
            for tilt in TILTS:
                rp, dp = triangle_pair(leg, tilt, rng)
                rp, dp = rp.astype(dtype), dp.astype(dtype)
                expected = reference_orientation_cost(rp, dp)  # of the rounded inputs
                for fn in (costs.orientation_angle, costs.orientation_cost):
                    got = float(fn(jnp.asarray(rp), jnp.asarray(dp)))
                    worst = max(worst, abs(got - expected))
                    assert got == pytest.approx(expected, abs=ANGLE_TOL[dtype]), (fn.__name__, leg, tilt)
    assert worst < ANGLE_TOL[dtype]


def test_directional_cost_is_scale_invariant():
    """Scaling both triangles by s (1 mm .. 1 m legs) leaves the angle unchanged (float32)."""
    rng = np.random.default_rng(1)
    rp, dp = triangle_pair(1.0, 0.2, rng)
    angles = [
        float(costs.orientation_angle(jnp.asarray(s * rp, jnp.float32), jnp.asarray(s * dp, jnp.float32)))
        for s in LEG_LENGTHS
    ]
    np.testing.assert_allclose(angles, reference_orientation_cost(rp, dp), atol=1e-5)


def test_directional_gradient_matches_analytic_derivative_for_small_triangles():
    """d c_ori / d tilt = 1 for a rotation of the deformable triangle about a shared leg, at 1 mm and 1 m."""
    with jax.enable_x64(True):
        for leg in (1e-3, 1.0):
            base = jnp.array([[0.0, 0.0, 0.0], [leg, 0.0, 0.0], [0.0, leg, 0.0]])

            def cost(t, leg=leg, base=base):
                tilted = jnp.stack(
                    [jnp.zeros(3), jnp.array([leg, 0.0, 0.0]), leg * jnp.array([0.0, jnp.cos(t), jnp.sin(t)])]
                )
                return costs.orientation_cost(base, tilted)

            assert float(jax.grad(cost)(0.3)) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_position_cost_matches_reference(dtype):
    rng = np.random.default_rng(2)
    with jax.enable_x64(dtype == np.float64):
        for scale in LEG_LENGTHS:
            r = (OFFSET + rng.normal(size=(5, 3)) * scale).astype(dtype)
            d = (r + rng.normal(size=(5, 3)) * scale).astype(dtype)
            rel = 1e-12 if dtype == np.float64 else 1e-4
            # safe_norm shifts each distance down by at most DISTANCE_EPS (1 nm), whatever the scale.
            assert float(costs.position_cost(jnp.asarray(r), jnp.asarray(d))) == pytest.approx(
                reference_position_cost(r, d), rel=rel, abs=costs.DISTANCE_EPS
            )


def test_triangle_quality_matches_reference():
    rng = np.random.default_rng(3)
    for leg in LEG_LENGTHS:
        p = OFFSET + rng.normal(size=(3, 3)) * leg
        area = 0.5 * np.linalg.norm(np.cross(p[1] - p[0], p[2] - p[0]))
        edges = sum(np.sum((p[i] - p[j]) ** 2) for i, j in ((1, 0), (2, 1), (0, 2)))
        with jax.enable_x64(True):
            got = float(geometry.triangle_quality(*jnp.asarray(p)))
        assert got == pytest.approx(4.0 * np.sqrt(3.0) * area / edges, rel=1e-9)


@pytest.mark.parametrize("leg", [1e-3, 1.0])
def test_collinear_keypoints_give_zero_cost_and_finite_gradient_at_every_scale(leg):
    good = jnp.asarray(OFFSET + np.array([[0.0, 0, 0], [leg, 0, 0], [0, leg, 0]]), jnp.float32)
    in_a_row = jnp.asarray(OFFSET + np.array([[0.0, 0, 0], [leg, 0, 0], [2 * leg, 0, 0]]), jnp.float32)
    coincident = jnp.asarray(np.broadcast_to(OFFSET, (3, 3)), jnp.float32)
    for bad in (in_a_row, coincident):
        for planes in ((good, bad), (bad, good), (bad, bad)):
            assert float(costs.orientation_cost(*planes)) == 0.0
            for g in jax.grad(costs.orientation_cost, argnums=(0, 1))(*planes):
                assert np.all(np.isfinite(np.asarray(g))) and np.allclose(np.asarray(g), 0.0)


# ------------------------------------------------------------------------------------------- bad inputs
def _demo_keypoints(seed=0):
    rng = np.random.default_rng(seed)
    kr = rng.uniform(size=(30, 3))
    return kr, kr + rng.normal(scale=0.005, size=kr.shape)


@pytest.mark.parametrize("which", [0, 1, 2])
@pytest.mark.parametrize("bad_value", [np.nan, np.inf])
def test_sparse_correspondences_name_the_non_finite_keypoint_set(which, bad_value):
    args = list(_demo_keypoints())
    args.append(args[0].copy())  # rigid_points_body
    args[which] = args[which].copy()
    args[which][7, 1] = bad_value
    name = ("rigid_points_world", "deformable_points_world", "rigid_points_body")[which]
    with pytest.raises(ValueError, match=rf"{name} .*non-finite.*row 7") as err:
        sparse.sparse_correspondences(*args, tau=0.05)
    assert "tau" not in str(err.value)


@pytest.mark.parametrize("tau", [0.0, -0.01, np.nan, np.inf, "0.05"])
def test_sparse_correspondences_reject_bad_tau(tau):
    kr, kd = _demo_keypoints()
    with pytest.raises(ValueError, match=r"sparse\.tau must be a finite distance > 0"):
        sparse.sparse_correspondences(kr, kd, kr, tau=tau)


@pytest.mark.parametrize("num_pairs", [0, 2, 7, 9, -1, 4.0])
def test_sparse_correspondences_reject_num_pairs_outside_3_to_6(num_pairs):
    kr, kd = _demo_keypoints()
    with pytest.raises(ValueError, match=r"sparse\.num_pairs \(N_s\) must be an integer in \[3, 6\]"):
        sparse.sparse_correspondences(kr, kd, kr, tau=0.05, num_pairs=num_pairs)


def test_sparse_correspondences_accept_the_whole_num_pairs_range():
    kr, kd = _demo_keypoints()
    for n in range(3, 7):
        assert sparse.sparse_correspondences(kr, kd, kr, tau=0.05, num_pairs=n).num_pairs == n


@pytest.mark.parametrize("start", [5, 9, -1, -5])
def test_fps_rejects_out_of_range_start_index(start):
    pts = jnp.asarray(np.random.default_rng(4).normal(size=(5, 3)), jnp.float32)
    with pytest.raises(ValueError, match=r"start_index must be in \[0, 4\] for 5 points"):
        geometry.farthest_point_sampling(pts, 4, start)
    with pytest.raises(ValueError, match="start_index"):
        geometry.farthest_point_sampling(pts, 4, jnp.asarray(start))


def test_fps_rejects_non_finite_points_and_masked_start():
    pts = np.random.default_rng(5).normal(size=(6, 3)).astype(np.float32)
    pts[3] = np.nan
    with pytest.raises(ValueError, match=r"1 of 6 points are not finite.*row 3"):
        geometry.farthest_point_sampling(jnp.asarray(pts), 4, 0)
    mask = np.array([True, True, True, False, True, True])
    got = np.asarray(geometry.farthest_point_sampling(jnp.asarray(pts), 4, 0, jnp.asarray(mask)))  # NaN is padding
    assert 3 not in got and len(set(got.tolist())) == 4
    with pytest.raises(ValueError, match="masked"):
        geometry.farthest_point_sampling(jnp.asarray(pts), 4, 3, jnp.asarray(mask))
    with pytest.raises(ValueError, match="num_samples"):
        geometry.farthest_point_sampling(jnp.asarray(pts), 0, 0, jnp.asarray(mask))


def test_fps_under_jit_is_unchanged():
    """Traced inputs cannot be checked; the traced path still samples like the eager one."""
    pts = jnp.asarray(np.random.default_rng(6).normal(size=(40, 3)), jnp.float32)
    jitted = jax.jit(geometry.farthest_point_sampling, static_argnums=1)
    np.testing.assert_array_equal(jitted(pts, 10, 3), geometry.farthest_point_sampling(pts, 10, 3))


def test_position_cost_of_zero_pairs_or_mismatched_sets_is_an_error():
    with pytest.raises(ValueError, match=r"N_s >= 1 pairs"):
        costs.position_cost(jnp.zeros((0, 3)), jnp.zeros((0, 3)))
    with pytest.raises(ValueError, match="one shape"):
        costs.position_cost(jnp.zeros((3, 3)), jnp.zeros((4, 3)))


# ------------------------------------------------------------------------ integration stability
def reference_growth(stiffness, damping, mass, dt, steps=3000):
    """Growth per step of semi-implicit Euler measured by iterating it (renormalised; no eigenvalues)."""
    x, v, log_growth = 1.0, 0.0, 0.0
    for i in range(steps):
        v = v + dt * (-stiffness * x - damping * v) / mass
        x = x + dt * v
        norm = np.hypot(x, v * dt)
        x, v = x / norm, v / norm
        if i >= steps // 2:
            log_growth += np.log(norm)
    return float(np.exp(log_growth / (steps - steps // 2)))


@pytest.mark.parametrize(
    "k,c",
    [(200.0, 1.0), (260.0, 1.0 + 0.5 * 2 * np.sqrt(60 * 0.002)), (260.0, 1.0 + 2 * np.sqrt(60 * 0.002)), (400.0, 0.5)],
)
def test_spring_damper_growth_matches_iterated_integrator(k, c):
    from smdjax.sim.health import spring_damper_growth

    dt = 1.0 / 30.0 / 16
    assert spring_damper_growth(k, c, 0.002, dt) == pytest.approx(reference_growth(k, c, 0.002, dt), rel=1e-3)


def test_stability_check_refuses_critical_grasp_damping_on_the_task_parameters():
    from smdjax.sim import health
    from smdjax.sim.base import GRASP_DAMPING_RATIO
    from smdjax.tasks import get_task

    scene = get_task("book").build({}, 1).scene
    health.check_integration_stability(scene, GRASP_DAMPING_RATIO)  # the backends' ratio (0.5): x0.65
    with pytest.raises(ValueError, match=r"grasped particle in contact grows by x1\.053.*sim\.substeps"):
        health.check_integration_stability(scene, 1.0)
    import dataclasses

    with pytest.raises(ValueError, match=r"cloth particle in contact"):
        health.check_integration_stability(dataclasses.replace(scene, substeps=4), GRASP_DAMPING_RATIO)
