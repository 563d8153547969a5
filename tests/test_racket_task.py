"""Racket task at tiny resolution: build, demonstration, success check, and an episode smoke test."""

import numpy as np
import pytest
from episode_costs import believed_costs

from smdjax import geometry
from smdjax.errors import EpisodeError
from smdjax.optim import OptimConfig
from smdjax.pipeline import ERROR_MODULES, EpisodeConfig, run_episode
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


def test_inside_tests_name_which_samples_fail(demo):
    task, instance, d = demo
    final_q, pose = d.particle_trajectory[-1], d.rigid_poses[-1]
    tests = task.inside_tests(instance, final_q, pose)
    assert set(tests) == {"in_outline", "covered", "above_floor"}
    inside = np.logical_and.reduce(list(tests.values()))
    assert inside.mean() == pytest.approx(task.success(instance, final_q, pose).metrics["inside_fraction"])
    # a point 10 cm above the racket's origin is above the top layer; one 10 cm below, under the bag
    probe = task.inside_tests(instance, final_q, pose, np.array([[0.0, 0.0, 0.1], [0.0, 0.0, -0.1]]))
    assert not probe["covered"][0] and probe["above_floor"][0]
    assert not probe["above_floor"][1] and probe["covered"][1]


# After each correction the belief explains the 2 mm-noise clouds within this RMS distance [m].
SURFACE_TOLERANCE = 0.006
FAST_DEFORMATION = {"kind": "pinch_drag", "move_frames": 3, "settle_frames": 6}


NOVEL_OPTIM = OptimConfig(steps=2, replan_steps=1, restarts=2)


@pytest.fixture(scope="module")
def novel_episode():
    """A one-shot transfer at tiny resolution: demonstration seed 0, execution seed 3, honest defaults."""
    config = EpisodeConfig(
        task_config=dict(TINY, initial_deformation=FAST_DEFORMATION),
        seed=3,
        demo_seed=0,
        horizon_frames=8,
        chunk_frames=4,
        lift_frames=4,
        optim=NOVEL_OPTIM,
    )
    return run_episode(config)


def test_episode_smoke_runs_all_stages_on_a_novel_instance(novel_episode):
    s = novel_episode.summary
    assert s["executed_stages"] == s["stages"] and len(s["stages"]) >= 2
    assert s["planner"] == "offline" and s["observation"] == "camera"
    assert np.isfinite(s["final_c_pos_m"]) and s["iterations"] == 2 + 1
    assert s["gradient_health"] == 0.0  # every update had a finite gradient through Newton
    assert s["success"] is (s["failure_module"] is None)
    if not s["success"]:
        assert s["failure_module"] in ERROR_MODULES
    after, no_motion = believed_costs(s, NOVEL_OPTIM)
    assert after < no_motion, f"believed keypoint cost {after:.4f}, not moving: {no_motion:.4f}"
    # the honest defaults: dense transfer, a world the agent's model does not know
    assert s["transfer_method"] == "dense" and s["transfer_dense"]["keypoints"] == 40
    assert set(s["physics_mismatch"]) == {"stretch_stiffness", "bend_stiffness", "damping", "friction", "particle_mass"}
    assert all(0 < abs(v) < 0.3 for v in s["physics_mismatch"].values())
    assert s["initial_deformation"]["kind"] == "pinch_drag"
    # scored with the truth after the episode: nonzero and plausible errors
    assert 0.0 < s["transfer_keypoint_error_mean_m"] < 0.15
    assert 0.0 < s["tracking_keypoint_error_mean_m"] < 0.15
    assert 0.0 < s["rigid_keypoint_error_final_m"] < 0.1
    # the belief was corrected after the lift and after each executed chunk
    assert [t["frame"] for t in s["tracking"]] == [4, 8, 12]
    assert all(t["observed_deformable_points"] >= 20 for t in s["tracking"])
    assert all(t["surface_distance_m"] < SURFACE_TOLERANCE for t in s["tracking"])
    # robot B's arm base was placed from the demonstration, and the report uses that base
    assert s["arm_base_placement"]["reachable_fraction"] == 1.0
    assert np.allclose(s["arm_reachability"]["arm_base_pose"], s["arm_base_placement"]["arm_base_pose"], atol=1e-6)


def test_bad_transfer_option_is_refused():
    with pytest.raises(EpisodeError, match="demo.transfer"):
        run_episode(EpisodeConfig(transfer="nearest"))


def test_user_meshes_by_path(tmp_path):
    import trimesh

    stick = trimesh.creation.box(extents=(0.5, 0.2, 0.02))
    stick.apply_translation((0.2, 0.0, 0.0))  # grip at the origin, +x into the bag
    path = tmp_path / "stick.stl"
    stick.export(path)
    inst = get_task("racket").build(dict(TINY, rigid_mesh=str(path)), 0)
    assert np.ptp(inst.scene.rigid.surface_points[:, 0]) == pytest.approx(0.5, abs=0.02)
    assert inst.params["bag_length"] == pytest.approx(0.5 + TINY.get("bag_margin_length", 0.12), abs=0.02)
    sheet = trimesh.creation.box(extents=(0.6, 0.4, 0.002))
    cloth_path = tmp_path / "sheet.obj"
    sheet.export(cloth_path)
    with pytest.raises(ValueError, match="no region"):
        get_task("racket").build(dict(TINY, deformable_mesh=str(cloth_path)), 0)
