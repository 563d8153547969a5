"""User meshes: good files load in every format; broken ones are rejected with clear errors."""

import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from smdjax.meshes import MeshError, cloth_from_mesh, collision_boxes, load_mesh, rigid_from_mesh, validate_mesh
from smdjax.sim.base import RigidSpec

sys.path.insert(0, str(Path(__file__).resolve().parent))

FORMATS = ("obj", "stl", "ply", "glb")


def _box_mesh(extents=(0.3, 0.2, 0.05)):
    return trimesh.creation.box(extents)


@pytest.mark.parametrize("fmt", FORMATS)
def test_good_meshes_load_in_each_format(tmp_path, fmt):
    box = _box_mesh()
    path = tmp_path / f"box.{fmt}"
    box.export(path)
    mesh = load_mesh(path)
    np.testing.assert_allclose(mesh.vertices.min(0), -0.5 * np.array([0.3, 0.2, 0.05]), atol=1e-6)
    np.testing.assert_allclose(mesh.face_areas().sum(), box.area, rtol=1e-6)


def test_units_and_up_axis(tmp_path):
    box = _box_mesh((30.0, 20.0, 5.0))  # written in cm, y up: 20 cm is the height
    path = tmp_path / "box.obj"
    box.export(path)
    mesh = load_mesh(path, units="cm", up_axis="y")
    np.testing.assert_allclose(np.ptp(mesh.vertices, axis=0), [0.3, 0.05, 0.2], atol=1e-9)
    with pytest.raises(MeshError, match="units='cm' would give"):
        load_mesh(path)  # read as metres the box is 36 m across


def test_bad_meshes_are_rejected_with_clear_errors(tmp_path):
    tri = np.array([[0, 1, 2]])
    with pytest.raises(MeshError, match="empty mesh"):
        validate_mesh(np.zeros((0, 3)), np.zeros((0, 3), int))
    with pytest.raises(MeshError, match="1 of 3 vertices are NaN or infinite"):
        validate_mesh(np.array([[0, 0, 0], [0.1, 0, 0], [np.nan, 0.1, 0]]), tri)
    with pytest.raises(MeshError, match="out of range"):
        validate_mesh(np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]), np.array([[0, 1, 3]]))
    good = _box_mesh()
    faces = np.concatenate([good.faces, [[0, 0, 1], [2, 2, 2]]])
    with pytest.raises(MeshError, match="2 of 14 faces are degenerate"):
        validate_mesh(good.vertices, faces)
    with pytest.raises(MeshError, match=r"0.000364 m with units='mm'.*units='m' would give 0.364 m"):
        validate_mesh(good.vertices * 1e-3, good.faces, units="mm")  # a metre file read as mm
    with pytest.raises(MeshError, match=r"units='mm' would give 0.364 m"):
        validate_mesh(good.vertices * 1e3, good.faces)  # a mm file read as metres
    with pytest.raises(MeshError, match="no unit fits"):
        validate_mesh(good.vertices * 1e-5, good.faces)
    # Files: degenerate faces on disk, an empty file, a missing file, an unsupported suffix.
    bad = trimesh.Trimesh(good.vertices, faces, process=False)
    path = tmp_path / "bad.ply"
    bad.export(path)
    with pytest.raises(MeshError, match="2 of 14 faces are degenerate"):
        load_mesh(path)
    assert load_mesh(path, drop_degenerate=True).faces.shape == (12, 3)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    with pytest.raises(MeshError, match="empty mesh"):
        load_mesh(empty)
    with pytest.raises(MeshError, match="no such file"):
        load_mesh(tmp_path / "missing.stl")
    with pytest.raises(MeshError, match="unsupported file type"):
        load_mesh(tmp_path / "mesh.fbx")
    with pytest.raises(MeshError, match="unknown units"):
        load_mesh(path, units="inch")


@pytest.mark.slow  # ~25 s (the cluster-box fit of a full mesh); the collision-box tests stay in the default suite
def test_rigid_from_mesh_gives_a_rigid_spec():
    box = trimesh.creation.box((0.3, 0.2, 0.05))
    box.apply_translation((1.0, 0.5, 0.0))
    mesh = validate_mesh(box.vertices, box.faces)
    spec = rigid_from_mesh(mesh, num_surface_points=300, num_boxes=3, seed=0)
    assert isinstance(spec, RigidSpec)
    assert spec.surface_points.shape == (300, 3)
    np.testing.assert_allclose(spec.mesh_vertices.mean(0), 0.0, atol=1e-9)  # recentred
    # a box-shaped mesh collides as one box, the mesh's own
    assert spec.boxes.shape == (1, 10)
    # (to 3 mm: the principal frame of the samples tilts a little from the box's own)
    np.testing.assert_allclose(np.sort(2 * spec.boxes[0, 7:]), [0.05, 0.2, 0.3], atol=3e-3)
    np.testing.assert_allclose(spec.boxes[0, :3], 0.0, atol=1e-3)
    # Surface points lie on the surface.
    half = np.array([0.15, 0.1, 0.025])
    dist = np.min(np.abs(np.abs(spec.surface_points) - half), axis=1)
    assert np.all(dist < 1e-9) and np.all(np.abs(spec.surface_points) <= half + 1e-9)
    again = rigid_from_mesh(mesh, num_surface_points=300, num_boxes=3, seed=0)
    np.testing.assert_array_equal(again.surface_points, spec.surface_points)
    np.testing.assert_array_equal(again.boxes, spec.boxes)


def _occupied(points, capsules, boxes):
    """Which ``points (N, 3)`` lie inside any capsule ``(C, 7)`` or oriented box ``(K, 10)`` (sharp) or
    ``(K, 11)`` (the last column the rounding radius of its edges along its x axis)."""
    from smdjax.geometry_np import quat_to_matrix

    inside = np.zeros(len(points), bool)
    for c in capsules:
        a, ab = c[:3], c[3:6] - c[:3]
        t = np.clip((points - a) @ ab / (ab @ ab), 0.0, 1.0)
        inside |= np.linalg.norm(points - a - t[:, None] * ab, axis=1) <= c[6]
    for b in boxes:
        local = (points - b[:3]) @ np.asarray(quat_to_matrix(b[3:7]))
        inside |= meshes.rounded_box_distance(local, b[7:10], b[10] if len(b) > 10 else 0.0) <= 0.0
    return inside


#: The collision model of the procedural racket's render mesh against the racket's own primitives
#: (16 frame capsules, a 4 mm string bed): measured IoU 0.64 with the default 32 boxes (26 used;
#: 0.60 before the solid's own frame was a candidate; the four slab boxes before them: 0.28, a 22 mm thick head).
RACKET_COLLISION_IOU = 0.55


def test_collision_boxes_follow_a_racket_frame_and_its_string_bed():
    from smdjax.scenes.racket import make_racket, sample_racket

    racket = make_racket(sample_racket("tennis", np.random.default_rng(0), (1.0, 1.0)), seed=0)
    spec = rigid_from_mesh(validate_mesh(racket.mesh_vertices, racket.mesh_faces), recenter=False, seed=0)
    assert 1 <= len(spec.boxes) <= 32
    lo, hi = racket.mesh_vertices.min(0) - 0.02, racket.mesh_vertices.max(0) + 0.02
    points = lo + np.random.default_rng(0).random((200_000, 3)) * (hi - lo)
    ours = _occupied(points, spec.capsules, spec.box_rows())
    truth = _occupied(points, racket.capsules, racket.boxes)
    assert np.sum(ours & truth) / np.sum(ours | truth) > RACKET_COLLISION_IOU
    assert np.sum(truth & ~ours) < 0.05 * np.sum(truth)  # it covers the racket
    # thickness across the string bed's centre and across the frame at the head's tip [m]
    z = np.linspace(-0.05, 0.05, 2001)
    for x, want in ((racket.boxes[0, 0], 0.004), (racket.capsules[3, 0], 2 * 0.011)):
        line = np.column_stack([np.full_like(z, x), np.zeros_like(z), z])
        thickness = _occupied(line, spec.capsules, spec.box_rows()).sum() * (z[1] - z[0])
        assert thickness == pytest.approx(want, abs=0.002)


@pytest.mark.parametrize("shape", ["coarse_sheet", "fine_sheet"])
def test_cloth_from_mesh_is_resampled_flat_and_parametrised(shape):
    if shape == "coarse_sheet":  # two triangles: must be subdivided
        v = np.array([[0, 0, 0], [0.4, 0, 0], [0.4, 0.3, 0], [0, 0.3, 0.0]])
        f = np.array([[0, 1, 2], [0, 2, 3]])
    else:  # a fine sheet, tilted and offset: must be decimated and laid flat
        g = trimesh.creation.box((0.4, 0.3, 1e-3)).subdivide().subdivide().subdivide().subdivide()
        g.apply_transform(trimesh.transformations.rotation_matrix(0.5, [1, 0, 0]))
        g.apply_translation((0.3, -0.2, 0.5))
        v, f = g.vertices, g.faces
    cloth = cloth_from_mesh(validate_mesh(v, f), target_particles=200, num_skeleton=40)
    assert 100 <= cloth.num_vertices <= 250
    assert cloth.skeleton.shape == (40,) and np.unique(cloth.skeleton).size == 40
    np.testing.assert_allclose(np.ptp(cloth.vertices[:, :2], axis=0), [0.4, 0.3], rtol=0.1)
    assert np.ptp(cloth.vertices[:, 2]) < 0.01 and cloth.vertices[:, 2].min() == 0.0
    assert cloth.template.min() >= 0.0 and cloth.template.max() <= 1.0
    t = cloth.vertices[cloth.faces]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    assert np.all(area > 0)
    if shape == "coarse_sheet":  # an open sheet has a boundary; the thin closed box has none
        assert cloth.regions["boundary"].size > 0


# --------------------------------------------------------------------------------------------
# User meshes in the tasks: regions found on the geometry or set by the user; rigid frames
# registered to the family's reference shape
# --------------------------------------------------------------------------------------------
from mesh_fixtures import OPEN_BAG_OBJ, open_bag, racket_obj, write_obj  # noqa: E402

from smdjax import meshes  # noqa: E402
from smdjax.tasks import get_task  # noqa: E402
from smdjax.tasks.common import require_regions, user_meshes  # noqa: E402

NO_DEFORMATION = {"initial_deformation": {"kind": "none"}}


def test_open_bag_file_is_the_fixture():
    v, f = open_bag()
    mesh = load_mesh(OPEN_BAG_OBJ)
    np.testing.assert_allclose(mesh.vertices, v, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, f)


def test_open_bag_regions_are_found_on_the_geometry():
    v, f = open_bag(length=0.8, width=0.36, height=0.05)
    v = v @ meshes.euler_matrix([0.0, 0.0, 120.0]).T + np.array([0.3, -0.2, 0.0])  # modelled turned, off centre
    cloth = cloth_from_mesh(validate_mesh(v, f), target_particles=400)
    x = cloth.vertices
    r = cloth.regions
    # laid out like the procedural bag: closed end at x = 0, the opening (last ring) at +x, centred in y
    np.testing.assert_allclose([x[:, 0].min(), x[:, 0].max()], [0.0, 0.8], atol=1e-6)
    np.testing.assert_allclose(x[r["opening"], 0], 0.8, atol=1e-6)
    assert len(r["opening"]) == 24 and np.all(x[r["closed_end"], 0] < 0.02)
    np.testing.assert_allclose(x[:, 1].min(), -x[:, 1].max(), atol=1e-6)
    # layers split at mid thickness; the opening's edges ordered across the bag (-y to +y)
    assert np.all(x[r["top"], 2] > 0.025) and np.all(x[r["bottom"], 2] <= 0.025)
    assert len(r["opening_top"]) + len(r["opening_bottom"]) == 24
    for name in ("opening_top", "opening_bottom"):
        assert np.all(np.diff(x[r[name], 1]) > 0)
    np.testing.assert_array_equal(r["front"], r["top"])


def test_a_flat_sheet_and_a_closed_mesh_have_no_opening():
    sheet = validate_mesh(
        np.array([[0, 0, 0], [0.4, 0, 0], [0.4, 0.3, 0], [0, 0.3, 0.0]]), np.array([[0, 1, 2], [0, 2, 3]])
    )
    box = trimesh.creation.box((0.3, 0.2, 0.05))
    for mesh in (sheet, validate_mesh(box.vertices, box.faces)):
        cloth = cloth_from_mesh(mesh, target_particles=100)
        assert "opening_top" not in cloth.regions and "closed_end" not in cloth.regions


def test_user_regions_by_vertex_ids_and_by_box():
    v, f = open_bag()
    first = len(v) - 24  # the opening: the last ring
    top_ring = np.arange(first, first + 24)[1:12]  # its upper half (sin > 0)
    regions = {"opening_top": top_ring.tolist(), "lift_patch": {"box": [[0.3, -0.05, 0.0], [0.5, 0.05, 0.1]]}}
    cloth = cloth_from_mesh(validate_mesh(v, f), target_particles=400, regions=regions)  # no resampling at 409
    assert cloth.num_vertices == len(v)
    np.testing.assert_array_equal(np.sort(cloth.regions["opening_top"]), top_ring)
    assert np.all(np.diff(cloth.vertices[cloth.regions["opening_top"], 1]) > 0)
    patch = v[cloth.regions["lift_patch"]]
    assert len(patch) > 0 and np.all((patch[:, 0] >= 0.3) & (patch[:, 0] <= 0.5) & (np.abs(patch[:, 1]) <= 0.05))
    with pytest.raises(MeshError, match="regions.x: vertex ids must be integers in"):
        cloth_from_mesh(validate_mesh(v, f), regions={"x": [10_000]})
    with pytest.raises(MeshError, match="no particle of the cloth lies inside"):
        cloth_from_mesh(validate_mesh(v, f), regions={"x": {"box": [[5, 5, 5], [6, 6, 6]]}})


def test_racket_task_builds_with_a_user_bag_without_regions():
    task = get_task("racket")
    instance = task.build({"deformable_mesh": str(OPEN_BAG_OBJ), **NO_DEFORMATION}, 0)
    assert instance.params["bag_length"] == pytest.approx(0.8) and instance.params["bag_width"] == pytest.approx(0.36)
    assert instance.scene.cloth.num_particles == 397
    grasp = instance.scene.grasp_indices
    assert set(grasp.tolist()) <= set(instance.regions["opening_top"].tolist()) and len(grasp) == 3
    frame = task.deformable_frame(instance.scene.cloth.vertices, instance)
    # the closed end at the bag's origin
    np.testing.assert_allclose(frame[:2], instance.extras["bag_pose"][:2], atol=0.01)


def test_resampling_that_closes_the_opening_is_an_error():
    v, f = open_bag()  # 5 cm thick: cells of ~8 cm for 120 particles weld the opening shut
    with pytest.raises(MeshError, match="closed the mesh's open edges.*raise target_particles"):
        cloth_from_mesh(validate_mesh(v, f), target_particles=120)


def test_missing_regions_say_how_to_set_them():
    box = trimesh.creation.box((0.3, 0.2, 0.05))
    cloth = cloth_from_mesh(validate_mesh(box.vertices, box.faces), target_particles=100)
    with pytest.raises(
        ValueError, match=r"racket: .*no region\(s\) \['opening_top', 'closed_end'\].*regions.opening_top="
    ):
        require_regions("racket", cloth, ["opening_top", "closed_end", "top"])


def test_a_racket_modelled_head_along_minus_x_is_turned_like_the_reference(tmp_path):
    plus = racket_obj(tmp_path / "plus.obj")
    minus = racket_obj(tmp_path / "minus.obj", head_along_minus_x=True)
    task = get_task("racket")
    reference = task.build(NO_DEFORMATION, 0).scene.rigid.surface_points
    a, info_a = meshes.align_rigid_mesh(load_mesh(plus), reference)
    b, info_b = meshes.align_rigid_mesh(load_mesh(minus), reference)
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-6)
    assert info_a["flip"] != info_b["flip"]
    # head along +x, origin at the grip: the ends match the procedural racket's within 2 cm
    np.testing.assert_allclose([a.vertices[:, 0].min(), a.vertices[:, 0].max()],
                               [reference[:, 0].min(), reference[:, 0].max()], atol=0.02)  # fmt: skip
    # a whole task instance is the same from either file
    built = [task.build({"rigid_mesh": str(p), **NO_DEFORMATION}, 0) for p in (plus, minus)]
    np.testing.assert_allclose(built[0].scene.rigid.surface_points, built[1].scene.rigid.surface_points, atol=1e-6)
    np.testing.assert_allclose(built[0].rigid_initial_pose, built[1].rigid_initial_pose, atol=1e-6)
    # the documented overrides: a half turn about z; the file's own frame
    turned, _ = meshes.align_rigid_mesh(load_mesh(plus), reference, rotate_deg=[0, 0, 180])
    np.testing.assert_allclose(turned.vertices[:, :2], -a.vertices[:, :2], atol=1e-6)
    raw, _ = meshes.align_rigid_mesh(load_mesh(minus), reference, align="none")
    np.testing.assert_allclose(raw.vertices, load_mesh(minus).vertices)


def test_user_mesh_specs_reject_unknown_keys(tmp_path):
    path = write_obj(tmp_path / "bag.obj", *open_bag())
    with pytest.raises(MeshError, match=r"unknown deformable mesh option\(s\) \['unit'\]"):
        user_meshes({"deformable_mesh": {"path": str(path), "unit": "cm"}}, 0)
    with pytest.raises(MeshError, match=r"unknown rigid mesh option\(s\) \['regions'\]"):
        user_meshes({"rigid_mesh": {"path": str(path), "regions": {}}}, 0)
    _, cloth = user_meshes({"deformable_mesh": {"path": str(path), "units": "m", "target_particles": 200}}, 0)
    assert 160 <= cloth.num_vertices <= 250 and "opening_top" in cloth.regions


@pytest.mark.slow
def test_a_user_bag_without_regions_runs_the_racket_task_to_a_summary(tmp_path):
    from smdjax.io import read_json
    from smdjax.runner import run_from_config

    cfg = {
        "task": "racket",
        "output_dir": str(tmp_path),
        "task_config": {
            "deformable_mesh": str(OPEN_BAG_OBJ),
            "lift_frames": 6,
            "insert_frames": 18,
            "initial_deformation": {"kind": "none"},
        },
        "closed_loop": {"horizon_frames": 4, "chunk_frames": 2, "lift_frames": 3},
        "optim": {"steps": 2, "replan_steps": 1, "restarts": 2},
    }
    summary = run_from_config(cfg)
    (path,) = tmp_path.glob("racket-*/summary.json")
    stored = read_json(path)
    assert stored["success"] == summary["success"] and stored["iterations"] == 3
    assert np.isfinite(stored["final_c_pos_m"]) and stored["success_metrics"]["inside_fraction"] >= 0.0
    # In four frames the tiny episode cannot insert the racket; the failure goes to the optimisation, or
    # to C_dense: the tracked keypoints of this out-of-family bag drift to the 3 cm threshold (measured,
    # 2026-12-22: 2.6-3.1 cm over frames 3-7, attributed to "dense"; the dense model is trained on the
    # task families' bags, not on user meshes).
    assert stored["success"] or stored["failure_module"] in ("optimization", "dense")


def test_collision_boxes_round_a_tube_and_keep_a_blocks_corners():
    """A cylinder's box is rounded to its radius across the axis (so it collides as the tube, not the
    square prism around it); a block's box stays sharp."""
    import trimesh

    tube = trimesh.creation.cylinder(radius=0.015, height=0.3, sections=48)
    tube.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    rows = collision_boxes(validate_mesh(tube.vertices, tube.faces), max_boxes=1, rounded=True)
    assert rows.shape == (1, 11)
    assert np.sort(rows[0, 7:10])[:2] == pytest.approx([0.015, 0.015], abs=1e-3)
    assert rows[0, 10] == pytest.approx(0.015, abs=0.015 / 8 + 1e-3)
    block = trimesh.creation.box(extents=[0.05, 0.2, 0.3])
    rows = collision_boxes(validate_mesh(block.vertices, block.faces), max_boxes=1, rounded=True)
    assert rows[0, 10] == 0.0
    np.testing.assert_array_equal(
        collision_boxes(validate_mesh(block.vertices, block.faces), max_boxes=1), rows[:, :10]
    )


def _winding_number(points, triangles):
    """Generalised winding number of a closed triangle surface at ``points`` (van Oosterom-Strackee
    solid angles): 1 inside, 0 outside; independent of the ray casting under test."""
    a, b, c = (triangles[None, :, i] - points[:, None] for i in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    det = np.einsum("nfk,nfk->nf", a, np.cross(b, c))
    dot = lambda u, v: np.einsum("nfk,nfk->nf", u, v)  # noqa: E731
    den = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb
    return np.abs((2 * np.arctan2(det, den)).sum(axis=1) / (4 * np.pi))


@pytest.mark.parametrize("shape", ["tube", "plate", "ring"])
def test_mid_surface_points_lie_on_the_axis_or_mid_plane_inside_the_solid(shape):
    from smdjax.meshes import mid_surface_points, sample_surface

    solid = {
        "tube": lambda: trimesh.creation.cylinder(radius=0.01, height=0.3, sections=48),
        "plate": lambda: trimesh.creation.box(extents=(0.3, 0.2, 0.01)),
        "ring": lambda: trimesh.creation.annulus(r_min=0.1, r_max=0.12, height=0.02, sections=64),
    }[shape]()
    mesh = validate_mesh(solid.vertices, solid.faces)
    mid = mid_surface_points(mesh, 300, seed=3)
    surface = sample_surface(mesh, 300, seed=3)
    assert mid.shape == (300, 3)
    assert np.all(_winding_number(mid, mesh.vertices[mesh.faces]) > 0.99)  # every sample moved inside
    assert np.all(np.linalg.norm(mid - surface, axis=1) > 1e-4)
    # samples of the large faces (tube side, plate faces, ring top / bottom / walls) land on the middle
    if shape == "tube":
        side = np.abs(surface[:, 2]) < 0.15 - 1e-6
        assert np.linalg.norm(mid[side, :2], axis=1).max() < 1e-3
    elif shape == "plate":
        faces = np.abs(np.abs(surface[:, 2]) - 0.005) < 1e-9
        assert faces.mean() > 0.8 and np.abs(mid[faces, 2]).max() < 1e-6
    else:
        radius, z = np.linalg.norm(surface[:, :2], axis=1), surface[:, 2]
        caps = np.abs(np.abs(z) - 0.01) < 1e-9
        walls = ~caps
        assert np.abs(mid[caps, 2]).max() < 1e-6
        mid_radius = np.linalg.norm(mid[walls, :2], axis=1)
        assert np.abs(mid_radius - 0.11).max() < 2e-3, (radius[walls].min(), mid_radius.min(), mid_radius.max())


def test_a_user_racket_is_scored_on_its_mid_surface_like_the_procedural_one(tmp_path):
    """A racket mesh's check samples lie where the procedural racket's do (frame axes, string
    mid-plane), inside its solid; the procedural racket's are its own samples."""
    task = get_task("racket")
    procedural = task.build(NO_DEFORMATION, 0)
    assert not procedural.extras["user_mesh_check"]
    assert procedural.extras["check_points"] is procedural.scene.rigid.surface_points
    user = task.build(
        {"rigid_mesh": str(racket_obj(tmp_path / "minus.obj", head_along_minus_x=True)), **NO_DEFORMATION}, 0
    )
    rigid = user.scene.rigid
    check = user.extras["check_points"]
    assert user.extras["user_mesh_check"] and check.shape == rigid.surface_points.shape
    assert np.mean(_winding_number(check, rigid.mesh_vertices[rigid.mesh_faces]) > 0.5) > 0.97
    # the racket lies in its body x-y plane: the procedural samples' median height is 0, the mesh's
    # surface samples' is half its thickness; its check samples come back to the plane
    height = lambda points: float(np.median(np.abs(points[:, 2])))  # noqa: E731
    assert height(procedural.extras["check_points"]) < 1e-4
    assert height(rigid.surface_points) > 1e-3 and height(check) < 0.1 * height(rigid.surface_points)
