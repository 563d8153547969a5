"""The demonstration-relative directional target (``sparse.directional_target=demonstration``) against
an independent float64 formula: the demonstrated rigid normal carried along by the rotation that takes
the deformable triangle's demonstration frame to its current one.

The reference frame of a triangle is built here from scratch (Gram-Schmidt on p1->p2 and the plane
normal), not from smdjax.geometry.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from smdjax import costs

LEG_LENGTHS = (1e-3, 1e-2, 0.1, 1.0)  # [m]
OFFSET = np.array([0.3, -0.2, 0.15])  # [m]


def reference_frame(p1, p2, p3):
    """Columns e1 (p1->p2), e2, e3 (normal) of a triangle, float64."""
    e1 = (p2 - p1) / np.linalg.norm(p2 - p1)
    n = np.cross(p2 - p1, p3 - p1)
    e3 = n / np.linalg.norm(n)
    return np.stack([e1, np.cross(e3, e1), e3], axis=1)


def reference_normal(p1, p2, p3):
    n = np.cross(p2 - p1, p3 - p1)
    return n / np.linalg.norm(n)


def reference_target_angle(rigid_demo, deform_demo, rigid_now, deform_now):
    """Angle [rad] between the rigid normal now and the demonstrated one moved with the deformable triangle."""
    rotation = reference_frame(*deform_now) @ reference_frame(*deform_demo).T
    target = rotation @ reference_normal(*rigid_demo)
    return float(np.arccos(np.clip(reference_normal(*rigid_now) @ target, -1.0, 1.0)))


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def triangle(rng, leg):
    return OFFSET + leg * rng.uniform(-1.0, 1.0, size=(3, 3))


@pytest.mark.parametrize("leg", LEG_LENGTHS)
def test_target_matches_the_reference_over_sizes(leg):
    rng = np.random.default_rng(int(leg * 1e4))
    for _ in range(10):
        rigid_demo, deform_demo = triangle(rng, leg), triangle(rng, leg)
        u = costs.demonstration_plane_target(rigid_demo, deform_demo)
        rigid_now, deform_now = triangle(rng, leg), triangle(rng, leg)
        got = float(costs.orientation_angle(jnp.asarray(rigid_now), jnp.asarray(deform_now), jnp.asarray(u)))
        want = reference_target_angle(rigid_demo, deform_demo, rigid_now, deform_now)
        assert got == pytest.approx(want, abs=2e-4), (leg, got, want)


def test_the_demonstrated_relative_orientation_costs_nothing_wherever_it_is_moved():
    """Zero in the demonstration and after any rigid motion of both objects, where the paper's c_ori is not."""
    rng = np.random.default_rng(3)
    rigid_demo, deform_demo = triangle(rng, 0.1), triangle(rng, 0.1)
    u = jnp.asarray(costs.demonstration_plane_target(rigid_demo, deform_demo))
    paper = float(costs.orientation_angle(jnp.asarray(rigid_demo), jnp.asarray(deform_demo)))
    assert paper > 0.1
    for _ in range(5):
        rot, shift = random_rotation(rng), rng.normal(size=3)
        moved_r, moved_d = rigid_demo @ rot.T + shift, deform_demo @ rot.T + shift
        assert float(costs.orientation_angle(jnp.asarray(moved_r), jnp.asarray(moved_d), u)) < 1e-3
        # a tilt of the rigid plane about an axis in it shows up as that angle
        axis = moved_r[1] - moved_r[0]
        axis /= np.linalg.norm(axis)
        tilt = 0.3
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        turn = np.eye(3) + np.sin(tilt) * k + (1 - np.cos(tilt)) * k @ k
        tilted = (moved_r - moved_r[0]) @ turn.T + moved_r[0]
        got = float(costs.orientation_angle(jnp.asarray(tilted), jnp.asarray(moved_d), u))
        assert got == pytest.approx(tilt, abs=1e-4)


def test_parallel_planes_give_the_papers_cost():
    """When the demonstration's planes are parallel the target is the deformable normal: u = (0, 0, 1)."""
    rng = np.random.default_rng(5)
    deform_demo = triangle(rng, 0.05)
    rigid_demo = deform_demo + np.array([0.0, 0.0, 0.02])
    u = costs.demonstration_plane_target(rigid_demo, deform_demo)
    np.testing.assert_allclose(u, [0.0, 0.0, 1.0], atol=1e-6)
    rigid_now, deform_now = triangle(rng, 0.05), triangle(rng, 0.05)
    with_target = costs.orientation_angle(jnp.asarray(rigid_now), jnp.asarray(deform_now), jnp.asarray(u))
    paper = costs.orientation_angle(jnp.asarray(rigid_now), jnp.asarray(deform_now))
    assert float(with_target) == pytest.approx(float(paper), abs=1e-5)


def test_keypoint_cost_takes_the_target_and_its_gradient_is_finite():
    rng = np.random.default_rng(7)
    rigid, deform = triangle(rng, 0.1), triangle(rng, 0.1)
    u = jnp.asarray(costs.demonstration_plane_target(rigid, deform))
    order = jnp.array([0, 1, 2])
    cost, terms = costs.keypoint_cost(jnp.asarray(rigid), jnp.asarray(deform), order, 1.0, 0.1, u)
    assert float(terms["c_ori"]) < 1e-3
    import jax

    grad = jax.grad(lambda r: costs.keypoint_cost(r, jnp.asarray(deform), order, 1.0, 0.1, u)[0])
    g = np.asarray(grad(jnp.asarray(rigid + 0.01)))
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0
    # collinear deformable keypoints at run time: the direction fades out with a finite gradient
    line = np.stack([OFFSET, OFFSET + [0.1, 0, 0], OFFSET + [0.2, 0, 0]])
    g = np.asarray(jax.grad(lambda d: costs.keypoint_cost(jnp.asarray(rigid), d, order, 1.0, 0.1, u)[0])(line))
    assert np.all(np.isfinite(g))


def test_a_collinear_demonstration_has_no_target():
    line = np.stack([OFFSET, OFFSET + [0.1, 0, 0], OFFSET + [0.2, 0, 0]])
    with pytest.raises(ValueError, match="non-collinear"):
        costs.demonstration_plane_target(line, line + 0.01)


def test_pair_offsets_keep_the_demonstrated_relative_position_under_rigid_motion():
    """c_pos with the demonstration's offsets: zero for the demonstrated pairs moved rigidly together,
    the paper's mean distance without them, and the displacement of the tool when it moves alone."""
    rng = np.random.default_rng(11)
    deform_demo = triangle(rng, 0.1)
    deform_demo = np.concatenate([deform_demo, deform_demo[:1] + [0.05, 0.02, 0.0]])
    rigid_demo = deform_demo + rng.normal(scale=0.02, size=deform_demo.shape)
    order = np.array([0, 1, 2])
    offsets = costs.demonstration_pair_offsets(rigid_demo, deform_demo, order)
    np.testing.assert_allclose(offsets @ reference_frame(*deform_demo[order]).T, rigid_demo - deform_demo, atol=1e-6)
    paper = costs.keypoint_cost(jnp.asarray(rigid_demo), jnp.asarray(deform_demo), jnp.asarray(order))[1]["c_pos"]
    want = np.mean(np.linalg.norm(rigid_demo - deform_demo, axis=1))
    assert float(paper) == pytest.approx(want, rel=1e-5)
    for _ in range(3):
        rot, shift = random_rotation(rng), rng.normal(size=3)
        moved_r, moved_d = rigid_demo @ rot.T + shift, deform_demo @ rot.T + shift
        terms = costs.keypoint_cost(
            jnp.asarray(moved_r), jnp.asarray(moved_d), jnp.asarray(order), pair_offsets=jnp.asarray(offsets)
        )[1]
        assert float(terms["c_pos"]) < 1e-5
        step = np.array([0.0, 0.0, 0.013])
        terms = costs.keypoint_cost(
            jnp.asarray(moved_r + step), jnp.asarray(moved_d), jnp.asarray(order), pair_offsets=jnp.asarray(offsets)
        )[1]
        assert float(terms["c_pos"]) == pytest.approx(0.013, abs=1e-5)
    line = np.stack([OFFSET, OFFSET + [0.1, 0, 0], OFFSET + [0.2, 0, 0]])
    with pytest.raises(ValueError, match="non-collinear"):
        costs.demonstration_pair_offsets(line + 0.01, line, order)
