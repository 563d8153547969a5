"""Racket task at tiny resolution: build, demonstration, success check, and an episode smoke test."""

import numpy as np
import pytest

from smdjax import geometry
from smdjax.optim import OptimConfig
from smdjax.pipeline import EpisodeConfig, run_episode
from smdjax.sim import get_backend
from smdjax.tasks import get_task, registered_tasks

TINY = {"cell_size": 0.1, "lift_frames": 6, "insert_frames": 18}


@pytest.fixture(scope="module")
def demo():
    task = get_task("racket")
    instance = task.build(TINY, 0)
    return task, instance, task.demonstrate(instance, get_backend("newton"))


def test_unknown_task_and_backend_errors():
    with pytest.raises(ValueError, match="unknown task 'nope'.*racket"):
        get_task("nope")
    with pytest.raises(ValueError, match="unknown simulation backend"):
        get_backend("bullet")
    assert "racket" in registered_tasks()


def test_randomisation_is_seeded():
    task = get_task("racket")
    a, b, c = task.build(TINY, 1), task.build(TINY, 1), task.build(TINY, 2)
    np.testing.assert_array_equal(a.scene.cloth.vertices, b.scene.cloth.vertices)
    assert not np.allclose(a.rigid_initial_pose, c.rigid_initial_pose)


@pytest.mark.parametrize("subtype", ["tennis", "badminton", "table_tennis"])
def test_racket_family_builds(subtype):
    inst = get_task("racket").build(dict(TINY, subtype=subtype), 0)
    assert inst.extras["racket_params"].subtype == subtype
    assert inst.scene.rigid.capsules.shape[1] == 7


def test_demonstration_succeeds_and_bad_trajectories_fail(demo):
    task, instance, d = demo
    assert d.success.success, d.success.reason
    final_q = d.particle_trajectory[-1]
    # racket left next to the bag: not inside
    beside = d.rigid_poses[-1].copy()
    beside[1] += instance.params["bag_width"]
    assert not task.success(instance, final_q, beside).success
    # racket only half inserted
    half = d.rigid_poses[-1].copy()
    axis = np.asarray(geometry.quat_to_matrix(half[3:]))[:, 0]
    half[:3] -= axis * 0.5 * instance.extras["racket_params"].total_length
    report = task.success(instance, final_q, half)
    assert not report.success and "inside" in report.reason


def test_episode_smoke_runs_all_stages():
    config = EpisodeConfig(
        task_config=TINY, horizon_frames=8, chunk_frames=8, lift_frames=4, optim=OptimConfig(steps=2, restarts=2)
    )
    record = run_episode(config)
    s = record.summary
    assert s["executed_stages"] == s["stages"] and len(s["stages"]) >= 2
    assert s["planner"] == "offline" and s["observation"] == "privileged"
    for key in ("success", "final_c_pos_m", "final_c_ori_deg", "iterations", "wall_time_s"):
        assert key in s
    assert np.isfinite(s["final_c_pos_m"]) and s["iterations"] == 2
