"""User meshes: good files load in every format; broken ones are rejected with clear errors."""

import numpy as np
import pytest
import trimesh

from smdjax.meshes import MeshError, cloth_from_mesh, load_mesh, rigid_from_mesh, validate_mesh
from smdjax.sim.base import RigidSpec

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


def test_rigid_from_mesh_gives_a_rigid_spec():
    box = trimesh.creation.box((0.3, 0.2, 0.05))
    box.apply_translation((1.0, 0.5, 0.0))
    mesh = validate_mesh(box.vertices, box.faces)
    spec = rigid_from_mesh(mesh, num_surface_points=300, num_boxes=3, seed=0)
    assert isinstance(spec, RigidSpec)
    assert spec.surface_points.shape == (300, 3) and spec.boxes.shape == (3, 10)
    np.testing.assert_allclose(spec.mesh_vertices.mean(0), 0.0, atol=1e-9)  # recentred
    # Boxes tile the oriented bounding box: total volume equals the box volume.
    vol = np.prod(2 * spec.boxes[:, 7:], axis=1).sum()
    np.testing.assert_allclose(vol, 0.3 * 0.2 * 0.05, rtol=1e-2)
    # Surface points lie on the surface.
    half = np.array([0.15, 0.1, 0.025])
    dist = np.min(np.abs(np.abs(spec.surface_points) - half), axis=1)
    assert np.all(dist < 1e-9) and np.all(np.abs(spec.surface_points) <= half + 1e-9)
    again = rigid_from_mesh(mesh, num_surface_points=300, num_boxes=3, seed=0)
    np.testing.assert_array_equal(again.surface_points, spec.surface_points)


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
