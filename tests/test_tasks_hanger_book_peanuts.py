"""Hanger, book and peanuts tasks: build, randomisation, stepping, success checks, demonstrations."""

import numpy as np
import pytest
from smdjax.scenes.primitives import transform_points_np

from smdjax.tasks import common, get_task, registered_tasks

TASKS = ("hanger", "book", "peanuts")
# A coarse cloth keeps the CPU tests quick.
SMALL = {"cell_size": 0.06}
STEP_FRAMES = 4
LIFT = 0.06  # [m] synthetic lift of the upper layer in the check tests


def test_registered():
    assert set(TASKS) <= set(registered_tasks())


@pytest.mark.parametrize("name", TASKS)
def test_build_reproducible_and_randomised(name):
    task = get_task(name)
    a, b, c = task.build(SMALL, 0), task.build(SMALL, 0), task.build(SMALL, 1)
    np.testing.assert_array_equal(a.scene.cloth.vertices, b.scene.cloth.vertices)
    np.testing.assert_array_equal(a.rigid_initial_pose, b.rigid_initial_pose)
    assert a.params == b.params and a.params != c.params
    assert not np.allclose(a.rigid_initial_pose, c.rigid_initial_pose)
    assert a.scene.grasp_indices.size > 0 and a.deformable_skeleton.size > 0
    assert a.stages and a.stages[0]["type"] in ("auxiliary", "interaction")
    assert "grasp" in a.extras["rigid_regions"]
    poses, targets = task.demo_trajectory(a)
    assert poses.shape[1:] == (7,) and targets.shape[1:] == (a.scene.grasp_indices.size, 4)
    assert np.all(np.isfinite(poses)) and np.allclose(np.linalg.norm(poses[:, 3:], axis=1), 1.0, atol=1e-5)
    # The frame of the untouched deformable is its placement.
    frame = task.deformable_frame(a.scene.cloth.vertices, a)
    assert np.all(np.isfinite(frame))
    assert task.default_config()["seed"] == 0


@pytest.mark.parametrize("name", ["hanger", "book", "peanuts"])
def test_steps_without_blowing_up(name):
    from smdjax.sim import get_backend
    from smdjax.sim.health import check_health

    task = get_task(name)
    inst = task.build(SMALL, 0)
    poses, targets = task.demo_trajectory(inst)
    rollout = get_backend("newton").make_rollout(inst.scene, 1, STEP_FRAMES)
    import jax.numpy as jnp

    _, traj = rollout(rollout.initial_state(), jnp.asarray(poses[None, : STEP_FRAMES + 1]),
                      jnp.asarray(targets[None, : STEP_FRAMES + 1]))  # fmt: skip
    traj = np.asarray(traj)
    assert traj.shape == (1, STEP_FRAMES + 1, inst.scene.num_particles, 3)
    check_health(traj, inst.scene)


def _lift_upper(task_name, inst, q):
    """Particles with the upper layer raised by LIFT (the state the demonstrations end in)."""
    upper = {"hanger": "front", "book": "front", "peanuts": "top"}[task_name]
    lower = {"hanger": "back", "book": "back", "peanuts": "bottom"}[task_name]
    free = np.setdiff1d(inst.regions[upper], inst.regions[lower])
    up = common.quat_rotate_np(np.asarray(task_frame(inst)[3:], np.float64), np.array([0.0, 0.0, 1.0]))
    q = q.copy()
    q[free] += LIFT * up
    return q


def task_frame(inst):
    return get_task(inst.name).deformable_frame(inst.scene.cloth.vertices, inst)


@pytest.mark.parametrize("name", ["hanger", "book"])
def test_success_check_rigid_tasks(name):
    task = get_task(name)
    inst = task.build(SMALL, 0)
    rest = np.asarray(inst.scene.cloth.vertices, np.float64)
    final = task.demo_final_pose(inst)
    good = task.success(inst, _lift_upper(name, inst, rest), final)
    assert good.success, good.reason
    # Known-bad states: the rigid where it starts; lying on top of the flat cloth; half inserted;
    # inserted but turned 90 degrees.
    assert not task.success(inst, rest, inst.rigid_initial_pose).success
    on_top = final.copy()
    on_top[:3] += common.quat_rotate_np(np.asarray(task_frame(inst)[3:], np.float64), [0, 0, 0.02])
    report = task.success(inst, rest, on_top)
    assert not report.success and "inside" in report.reason
    half = final.copy()
    axis = common.quat_rotate_np(np.asarray(task_frame(inst)[3:], np.float64), [1.0, 0.0, 0.0])
    extent = np.ptp(inst.scene.rigid.surface_points[:, 0])
    half[:3] += (0.5 * extent + 0.06) * axis
    assert not task.success(inst, _lift_upper(name, inst, rest), half).success
    turned = final.copy()
    turned[3:] = common.quat_mul(common.yaw_quat(np.pi / 2), final[3:])
    assert not task.success(inst, _lift_upper(name, inst, rest), turned).success


def test_success_check_peanuts():
    task = get_task("peanuts")
    inst = task.build(SMALL, 0)
    n = inst.scene.cloth.num_particles
    rest = np.asarray(inst.scene.cloth.vertices, np.float64)
    pile = np.asarray(inst.scene.loose_particles, np.float64)
    start = np.concatenate([rest, pile])
    assert not task.success(inst, start, inst.rigid_initial_pose).success  # peanuts still in the pile
    # All peanuts inside: place them on the bottom layer, under the lifted top layer.
    size = inst.extras["bag_size"]
    k = pile.shape[0]
    local = np.stack([np.linspace(0.3, 0.7, k) * size["length"], np.zeros(k), np.full(k, 0.02)], 1)
    frame = np.asarray(task_frame(inst), np.float64)
    inside = transform_points_np(frame, local)
    lifted = _lift_upper("peanuts", inst, rest)
    report = task.success(inst, np.concatenate([lifted, inside]), inst.rigid_initial_pose)
    assert report.success, report.reason
    one_out = inside.copy()
    one_out[0] = pile[0]
    report = task.success(inst, np.concatenate([lifted, one_out]), inst.rigid_initial_pose)
    assert not report.success and report.metrics["inside_count"] == k - 1
    assert n + k == inst.scene.num_particles


def test_peanuts_inside_next_to_the_seams():
    """A peanut on the bottom layer in the cell-wide strip along the closed end or a side seam is
    inside: the top faces there share the stitched vertices (once counted outside)."""
    task = get_task("peanuts")
    inst = task.build(SMALL, 0)
    rest = np.asarray(inst.scene.cloth.vertices, np.float64)
    size = inst.extras["bag_size"]
    cell = SMALL["cell_size"]
    radius = task.default_config()["peanut_radius"]
    k = np.asarray(inst.scene.loose_particles).shape[0]
    # half a cell from the closed end (x = 0) and from the side seam (y = width / 2); the rest mid-bag
    local = np.stack([np.linspace(0.3, 0.7, k) * size["length"], np.zeros(k), np.full(k, radius)], 1)
    local[0, :2] = 0.5 * cell, 0.0
    local[1, :2] = 0.5 * size["length"], 0.5 * size["width"] - 0.5 * cell
    frame = np.asarray(task_frame(inst), np.float64)
    lifted = _lift_upper("peanuts", inst, rest)
    report = task.success(inst, np.concatenate([lifted, transform_points_np(frame, local)]), inst.rigid_initial_pose)
    assert report.success, report.reason
    # beyond the side seam is outside
    local[1, 1] = 0.5 * size["width"] + 2.0 * task.default_config()["success"]["tolerance"]
    report = task.success(inst, np.concatenate([lifted, transform_points_np(frame, local)]), inst.rigid_initial_pose)
    assert report.metrics["inside_count"] == k - 1


def test_peanuts_grasp_and_lift_options():
    """Robot A holds ``grasp_count`` particles of the opening's top edge (a clear error beyond the
    edge); ``lift_pull`` moves the lift towards the closed end in the demonstration and in the
    pipeline's lift stage alike."""
    task = get_task("peanuts")
    base = task.build(SMALL, 0)
    opening = list(np.asarray(base.regions["opening_top"]))
    assert set(base.scene.grasp_indices) <= set(opening)
    with pytest.raises(ValueError, match="grasp_count"):
        task.build(dict(SMALL, grasp_count=len(opening) + 1), 0)
    pulled = task.build(dict(SMALL, lift_pull=0.05), 0)
    _, demo_targets = task.demo_trajectory(pulled)
    held = task.grasp_particles(pulled, int(pulled.deformable_skeleton[0]), 3)
    np.testing.assert_array_equal(held, pulled.scene.grasp_indices)
    rest = pulled.scene.cloth.vertices[held]
    lift = task.lift_targets(pulled, rest, 10, task.default_lift_height(pulled))
    bag = np.asarray(pulled.extras["bag_pose"], np.float64)
    inv = common.inverse(bag)
    start = transform_points_np(inv, rest)
    for final in (demo_targets[-1, :, :3], lift[-1]):
        moved = transform_points_np(inv, final) - start
        np.testing.assert_allclose(moved.mean(0), [-0.05, 0.0, task.default_config()["lift_height"]], atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["hanger", "book"])
def test_demonstration_succeeds(name):
    from smdjax.sim import get_backend

    task = get_task(name)
    inst = task.build(None, 0)
    demo = task.demonstrate(inst, get_backend("newton"))
    assert demo.success.success, demo.success.reason
    assert demo.final_relative_pose.shape == (7,)
    assert demo.particle_trajectory.shape[0] == demo.rigid_poses.shape[0]


@pytest.mark.slow
def test_peanuts_demonstration_succeeds():
    """The demonstration seed's world instance (drawn physics, world substeps, pinch-and-drag start),
    as an episode's demonstration runs it (the rate over seeds: docs/tasks.md)."""
    from smdjax.sim import get_backend
    from smdjax.tasks import build_instance

    backend = get_backend("newton")
    demo = get_task("peanuts").demonstrate(build_instance("peanuts", None, 0, backend), backend)
    assert demo.success.success, demo.success.reason


def test_user_meshes(tmp_path):
    import trimesh

    box = trimesh.creation.box((22.0, 16.0, 2.5))  # a book written in cm
    path = tmp_path / "book.obj"
    box.export(path)
    task = get_task("book")
    inst = task.build({**SMALL, "rigid_mesh": {"path": str(path), "units": "cm"}}, 0)
    np.testing.assert_allclose(np.ptp(inst.scene.rigid.mesh_vertices, axis=0), [0.22, 0.16, 0.025], atol=1e-6)
    assert inst.extras["rigid_regions"]["grasp"].size > 0
    assert not task.success(inst, inst.scene.cloth.vertices, inst.rigid_initial_pose).success
    sheet = trimesh.creation.box((0.4, 0.3, 0.002))
    cloth_path = tmp_path / "sheet.ply"
    sheet.export(cloth_path)
    with pytest.raises(ValueError, match="has no region"):
        get_task("hanger").build({**SMALL, "deformable_mesh": str(cloth_path)}, 0)
    with pytest.raises(Exception, match="implausible scale"):
        task.build({**SMALL, "rigid_mesh": str(path)}, 0)  # cm file read as metres


@pytest.mark.parametrize("name", ["hanger", "book"])
def test_pipeline_grasp_and_lift_follow_the_demonstration(name):
    """The plan's lift stage holds the demonstration's patch and moves it as the demonstration
    does; the rigid grasp_lift primitive starts at the given pose and ends where the demo slides in."""
    task = get_task(name)
    inst = task.build(SMALL, 0)
    held = task.grasp_particles(inst, int(inst.deformable_skeleton[0]), 3)
    np.testing.assert_array_equal(np.sort(held), np.sort(inst.scene.grasp_indices))
    demo_poses, demo_targets = task.demo_trajectory(inst)
    lift = task.lift_targets(inst, inst.scene.cloth.vertices[held], 10, task.default_lift_height(inst))
    assert lift.shape == (11, held.size, 3)
    lifted = int(np.argmax(demo_targets[:, 0, 3] > 0)) + inst.extras["config"]["frames"]["lift"]
    rows = slice(None) if name == "book" else inst.extras["grasp_sides"]["right"]
    np.testing.assert_allclose(lift[-1, rows], demo_targets[lifted, rows, :3], atol=1e-5)
    path = task.rigid_primitive(inst, "grasp_lift", inst.rigid_initial_pose, {"height_m": 0.05})
    np.testing.assert_allclose(path[0], inst.rigid_initial_pose, atol=1e-6)
    assert np.all(np.isfinite(path)) and np.allclose(np.linalg.norm(path[:, 3:], axis=1), 1.0, atol=1e-5)
    if name == "hanger":  # carried flat to where the demonstration starts sliding in
        np.testing.assert_allclose(path[-1], task.carry_pose(inst), atol=1e-5)
    else:  # picked straight up
        np.testing.assert_allclose(path[-1, :3] - path[0, :3], [0.0, 0.0, 0.05], atol=1e-6)
    with pytest.raises(ValueError, match="no rigid primitive"):
        task.rigid_primitive(inst, "scoop", inst.rigid_initial_pose)


def test_peanuts_carry_and_pour_primitives_follow_the_demonstration():
    """The plan's carry primitive ends where the demonstration's carry ends; the pour primitive
    from there tips the scoop to the demonstration's pouring pose and holds it."""
    task = get_task("peanuts")
    inst = task.build(SMALL, 0)
    poses, _ = task.demo_trajectory(inst)
    fr = inst.extras["config"]["frames"]
    carried = fr["ready"] + fr["sweep"] + fr["tilt"] + fr["carry"]
    scooped = task.rigid_primitive(inst, "scoop", inst.rigid_initial_pose)
    path = task.rigid_primitive(inst, "carry", scooped[-1])
    assert path.shape == (fr["carry"] + 1, 7)
    np.testing.assert_allclose(path[-1], poses[carried], atol=1e-5)
    pour = task.rigid_primitive(inst, "pour", path[-1])
    assert pour.shape == (fr["pour"] + fr["settle"] + 1, 7)
    np.testing.assert_allclose(pour[-1, :3], poses[-1, :3], atol=1e-5)
    assert abs(abs(float(np.dot(pour[-1, 3:], poses[-1, 3:]))) - 1.0) < 1e-5, "the demonstration's pouring tilt"


def test_peanuts_plan_lifts_the_opening_as_high_as_the_demonstration():
    """The stage file's lift of the bag opening and the task's ``lift_height`` (used by the
    demonstration) must agree: C_sparse is taken from the demonstration's lifted opening, so a
    plan that lifts it to another height pours against a different opening (docs/results.md)."""
    from smdjax.tasks.common import load_stages

    lift = next(s for s in load_stages("peanuts") if s["name"] == "lift_bag_opening")
    assert lift["params"]["height_m"] == pytest.approx(get_task("peanuts").default_config()["lift_height"])
