"""Procedural shape families: seeded randomisation is reproducible, meshes are valid."""

import numpy as np
import pytest
from smdjax.scenes import backpack, book, hanger, scoop, shirt

from smdjax.meshes import validate_mesh
from smdjax.sim.base import RigidSpec

SEEDS = (0, 1, 2)


def _edges(faces):
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def _check_cloth(mesh):
    validate_mesh(mesh.vertices, mesh.faces, mesh.family)  # finite, in range, no zero-area faces
    uniq, count = _edges(mesh.faces)
    assert count.max() <= 2, "non-manifold edge"
    assert np.all(np.isin(np.arange(mesh.num_vertices), mesh.faces)), "unused vertex"
    assert mesh.template.shape == mesh.vertices.shape
    assert mesh.template.min() >= -1e-9 and mesh.template.max() <= 1 + 1e-9
    assert np.unique(mesh.skeleton).size == mesh.skeleton.size
    for name, idx in mesh.regions.items():
        assert idx.size > 0, name
        assert idx.min() >= 0 and idx.max() < mesh.num_vertices, name
    return uniq[count == 1]


def _check_rigid(spec):
    assert isinstance(spec, RigidSpec)
    validate_mesh(spec.mesh_vertices, spec.mesh_faces, "rigid")
    assert np.all(np.isfinite(spec.surface_points)) and spec.surface_points.shape[1] == 3
    lo, hi = spec.mesh_vertices.min(0), spec.mesh_vertices.max(0)
    assert np.all(spec.surface_points >= lo - 1e-3) and np.all(spec.surface_points <= hi + 1e-3)


FAMILIES = {
    "shirt": (shirt.sample_shirt_params, lambda p: shirt.make_shirt(p, spacing=0.04)),
    "backpack": (backpack.sample_backpack_params, lambda p: backpack.make_backpack(p, spacing=0.04)),
    "hanger": (hanger.sample_hanger_params, lambda p: hanger.make_hanger(p, 256)),
    "book": (book.sample_book_params, lambda p: book.make_book(p, 256)),
    "scoop": (scoop.sample_scoop_params, lambda p: scoop.make_scoop(p, 256)),
}


FAMILY_MODULES = {"shirt": shirt, "backpack": backpack, "hanger": hanger, "book": book, "scoop": scoop}


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_randomisation_reproducible_and_varied(family):
    sample, make = FAMILIES[family]
    params = [sample(np.random.default_rng(s)) for s in SEEDS]
    assert params[0] == sample(np.random.default_rng(SEEDS[0]))
    assert len({p for p in params}) == len(SEEDS)
    a, b = make(params[0]), make(sample(np.random.default_rng(SEEDS[0])))
    va = a.vertices if hasattr(a, "vertices") else a.mesh_vertices
    vb = b.vertices if hasattr(b, "vertices") else b.mesh_vertices
    np.testing.assert_array_equal(va, vb)
    for p in params:
        obj = make(p)
        if family in ("shirt", "backpack"):
            _check_cloth(obj)
        else:
            _check_rigid(obj)
    # Ranges are overridable: a fixed value pins a parameter.
    key = next(iter(FAMILY_MODULES[family].DEFAULT_RANGES))
    pinned = sample(np.random.default_rng(5), {key: 0.123})
    assert getattr(pinned, key) == 0.123


def test_shirt_topology_and_regions():
    p = shirt.ShirtParams()
    m = shirt.make_shirt(p, spacing=0.03)
    boundary = _check_cloth(m)
    n_v, n_e, n_f = m.num_vertices, _edges(m.faces)[0].shape[0], m.faces.shape[0]
    assert n_v - n_e + n_f == 2 - 4  # a sphere with four holes: hem, collar, two sleeves
    x, y, z = m.vertices[boundary.ravel()].T
    half, span = 0.5 * p.body_width, 0.5 * p.body_width + p.sleeve_length
    on_hem = np.isclose(x, 0.0)
    on_collar = np.isclose(x, p.length) & (np.abs(y) <= 0.5 * p.neck_width + 1e-9)
    on_sleeve = np.isclose(np.abs(y), span)
    assert np.all(on_hem | on_collar | on_sleeve)
    front = set(m.regions["front"]) - set(m.regions["seams"])
    for side, sign in (("collar_left", -1), ("collar_right", 1)):
        idx = m.regions[side]
        assert set(idx) <= front and np.all(np.sign(m.vertices[idx, 1]) == sign)
        assert np.all(m.vertices[idx, 2] > 0)  # front layer, not stitched
    assert np.all(np.abs(m.vertices[m.regions["hem"], 1]) < half)
    for side in ("collar_left", "collar_right"):  # the planner's lift keypoints
        assert np.isin(m.skeleton, m.regions[side]).any(), side
    assert m.family == "shirt" and m.skeleton.size == 2 * (25 + 4 + 2)


def test_backpack_is_open_on_top_only():
    p = backpack.BackpackParams()
    m = backpack.make_backpack(p, spacing=0.03)
    boundary = _check_cloth(m)
    np.testing.assert_allclose(m.vertices[boundary.ravel(), 0], p.height)
    np.testing.assert_allclose(np.ptp(m.vertices, axis=0), [p.height, p.width, p.depth])
    assert np.all(m.vertices[m.regions["opening_front"], 2] == p.depth)
    assert np.all(m.vertices[m.regions["opening_back"], 2] == 0.0)
    assert np.array_equal(m.regions["opening_top"], m.regions["opening_front"])
    assert np.isin(m.skeleton, m.regions["opening_top"]).sum() >= 2  # the planner's lift keypoint


def test_rigid_regions_and_pile():
    p = hanger.HangerParams()
    spec = hanger.make_hanger(p)
    reg = hanger.hanger_regions(p, spec.surface_points)
    assert all(reg[k].size > 0 for k in reg)
    assert np.all(spec.surface_points[reg["tip_left"], 1] < 0) and np.all(spec.surface_points[reg["tip_right"], 1] > 0)
    np.testing.assert_allclose(np.ptp(spec.surface_points[:, 1]), p.width + 2 * p.radius, rtol=0.02)
    b = book.BookParams()
    spec = book.make_book(b)
    reg = book.book_regions(b, spec.surface_points)
    assert all(reg[k].size > 0 for k in reg)
    s = scoop.ScoopParams()
    spec = scoop.make_scoop(s)
    reg = scoop.scoop_regions(s, spec.surface_points)
    assert all(reg[k].size > 0 for k in reg)
    pile = scoop.peanut_pile(np.random.default_rng(0), 40, (0.2, -0.1), 0.01)
    d = np.linalg.norm(pile[:, None] - pile[None], axis=-1) + np.eye(40)
    assert d.min() >= 0.02 * 0.99 and pile[:, 2].min() >= 0.01 - 1e-12
    np.testing.assert_array_equal(pile, scoop.peanut_pile(np.random.default_rng(0), 40, (0.2, -0.1), 0.01))
    assert not np.allclose(pile, scoop.peanut_pile(np.random.default_rng(1), 40, (0.2, -0.1), 0.01))
