"""The Panda-like arm: MJCF from DH parameters, MJX kinematics, batched IK, reachability cost."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco.mjx")

from smdjax import arm, geometry  # noqa: E402

#: MJX and the DH chain agree to float32 rounding [m], [-] (quaternion |dot| - 1).
FK_POSITION_ATOL = 1e-5
FK_QUAT_ATOL = 1e-5
#: Published TCP position of the ready pose (flange 0.107 + hand 0.1034 below the wrist) [m].
READY_TCP = np.array([0.30689, 0.0, 0.48688])
READY_TCP_ATOL = 1e-4
#: Relative agreement of the cost gradient with central differences, and the FD step [m].
COST_GRAD_RTOL = 0.05
COST_FD_STEP = 1e-3

BASE = np.array([0.1, -0.2, 0.0, 0.0, 0.0, np.sin(0.3), np.cos(0.3)], np.float32)  # yaw 0.6 rad


def _configurations(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = arm.PANDA_JOINT_LOWER, arm.PANDA_JOINT_UPPER
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return (mid + 0.5 * half * rng.uniform(-1, 1, size=(n, 7))).astype(np.float32)


def test_mjcf_joints_follow_published_limits():
    import mujoco

    model = mujoco.MjModel.from_xml_string(arm.panda_mjcf())
    assert model.njnt == 7 and model.nq == 7
    np.testing.assert_allclose(model.jnt_range[:, 0], arm.PANDA_JOINT_LOWER, atol=1e-6)
    np.testing.assert_allclose(model.jnt_range[:, 1], arm.PANDA_JOINT_UPPER, atol=1e-6)
    allowed = {int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_BOX)}
    assert {int(t) for t in model.geom_type[1:]} <= allowed  # geom 0: the base cylinder


@pytest.mark.slow
def test_mjx_kinematics_match_dh_chain():
    q = _configurations(6)
    mjx_pose = np.asarray(jax.jit(lambda x: arm.forward_kinematics(x, "mjx"))(q))
    dh_pose = np.asarray(jax.jit(lambda x: arm.forward_kinematics(x, "dh"))(q))
    np.testing.assert_allclose(mjx_pose[:, :3], dh_pose[:, :3], atol=FK_POSITION_ATOL)
    np.testing.assert_allclose(np.abs(np.sum(mjx_pose[:, 3:] * dh_pose[:, 3:], -1)), 1.0, atol=FK_QUAT_ATOL)
    ready = np.asarray(arm.forward_kinematics(jnp.asarray(arm.PANDA_READY), "dh"))
    np.testing.assert_allclose(ready[:3], READY_TCP, atol=READY_TCP_ATOL)


@pytest.fixture(scope="module")
def targets():
    """World-frame TCP poses: 4 reachable (FK of sampled joints), 2 out of reach (2 m away)."""
    q = _configurations(4, seed=1)
    reach = np.asarray(geometry.pose_compose(jnp.asarray(BASE), arm.forward_kinematics(q, "dh")))
    far = reach[:2].copy()
    far[:, 0] += 2.0
    return np.concatenate([reach, far]).reshape(2, 3, 7)  # a (2, 3) batch


def test_batched_ik_reaches_reachable_and_flags_unreachable(targets):
    q_init = np.broadcast_to(arm.PANDA_READY, targets.shape[:-1] + (7,))
    q, residual, reachable = jax.jit(arm.solve_ik)(targets, BASE, q_init)
    assert q.shape == (2, 3, 7) and residual.shape == (2, 3, 2) and reachable.shape == (2, 3)
    assert np.all(np.asarray(q) >= arm.PANDA_JOINT_LOWER - 1e-6)
    assert np.all(np.asarray(q) <= arm.PANDA_JOINT_UPPER + 1e-6)
    reachable = np.asarray(reachable).reshape(-1)
    assert reachable[:4].sum() >= 3, f"IK from the ready pose should reach most sampled poses: {reachable}"
    assert not reachable[4:].any()


def test_reachability_cost_is_low_when_reachable_and_differentiable(targets):
    def total(x):
        per_pose = arm.reachability_cost(x, BASE)
        return jnp.sum(per_pose), per_pose

    value_and_grad = jax.jit(jax.value_and_grad(total, has_aux=True))  # one compile for all calls
    (cost, per_pose), grad = value_and_grad(targets)
    per_pose = np.asarray(per_pose).reshape(-1)
    assert per_pose.shape == (6,) and np.isfinite(float(cost))
    assert np.sort(per_pose[:4])[2] < 1e-2  # reached poses cost ~0
    assert per_pose[4:].min() > 1e3  # 2 m out of reach: (2 m / 1 cm)^2 scale
    grad = np.asarray(grad).reshape(-1, 7)
    assert np.all(np.isfinite(grad))
    # envelope gradient of an unreachable pose vs central differences along x
    i = 4
    e = np.zeros((6, 7), np.float32)
    e[i, 0] = COST_FD_STEP
    e = e.reshape(targets.shape)
    plus = np.asarray(value_and_grad(targets + e)[0][1]).reshape(-1)[i]
    minus = np.asarray(value_and_grad(targets - e)[0][1]).reshape(-1)[i]
    np.testing.assert_allclose(grad[i, 0], (plus - minus) / (2 * COST_FD_STEP), rtol=COST_GRAD_RTOL)
    # pulling the far pose back towards the base lowers the cost
    assert grad[i, 0] > 0
