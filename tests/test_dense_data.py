"""smdjax.dense.data: deformations, observations with ground truth, cache manifest and corruption."""

import json

import numpy as np
import pytest

from smdjax.dense import data

TINY = data.DataConfig(
    families=("bag",),
    train_objects=2,
    novel_objects=1,
    flat_per_object=1,
    mild_per_object=1,
    train_per_object=2,
    test_per_object=2,
    num_points=64,
    image_width=24,
    image_height=24,
    seed=5,
)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("dense_cache") / "tiny"
    data.load_dataset(TINY, d, progress=False)
    return d


def test_deformations_keep_vertex_count_and_move():
    rng = np.random.default_rng(0)
    mesh = data.make_object("bag", rng)
    for level in ("flat", "mild", "full", "task"):
        v = data.deform(mesh, np.random.default_rng(1), level)
        assert v.shape == mesh.vertices.shape and np.all(np.isfinite(v))
    r = data.random_rotation(rng)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(r) > 0


def test_dataset_layout_and_ground_truth(cache_dir):
    ds = data.load_dataset(TINY, cache_dir, rebuild=False, progress=False)
    assert set(ds) == set(data.SPLITS)
    s = ds["train"]
    assert s["points"].shape == (4, 64, 3) and s["mask"].dtype == bool
    assert s["skeleton_index"].shape == (4, data.MAX_SKELETON)
    assert np.all(ds["test_novel"]["object_id"] == 2)  # the held-out object
    # noise-free points lie close to the noisy ones (depth noise 2 mm, grazing rays amplify it)
    m = s["mask"]
    assert np.median(np.linalg.norm(s["points"][m] - s["true_points"][m], axis=-1)) < 0.01
    # a cloud matched with itself by template is the identity
    idx, valid = data.template_correspondence(s["template"][0], m[0], s["template"][0], m[0], 1e-6)
    assert np.all(idx[valid] == np.flatnonzero(valid)) and valid.sum() == m[0].sum()
    manifest = json.loads((cache_dir / "manifest.json").read_text())
    assert manifest["generator_version"] == data.GENERATOR_VERSION
    assert manifest["seed"] == TINY.seed and manifest["counts"]["train"] == 4


def test_generation_is_deterministic():
    a = data.generate_split(TINY, "test_seen", progress=False)
    b = data.generate_split(TINY, "test_seen", progress=False)
    np.testing.assert_array_equal(a["points"], b["points"])


def test_corrupt_and_stale_cache(tmp_path, cache_dir):
    import shutil

    d = tmp_path / "copy"
    shutil.copytree(cache_dir, d)
    with open(d / "train.npz", "r+b") as f:
        f.seek(100)
        f.write(b"garbage!")
    with pytest.raises(data.CacheError, match="corrupt"):
        data.load_dataset(TINY, d, rebuild=False, progress=False)
    ds = data.load_dataset(TINY, d, rebuild=True, progress=False)  # rebuilt, then read
    assert ds["train"]["points"].shape[0] == 4
    manifest = json.loads((d / "manifest.json").read_text())
    manifest["generator_version"] = "old"
    (d / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(data.CacheError, match="stale"):
        data.load_dataset(TINY, d, rebuild=False, progress=False)
    (d / "manifest.json").unlink()
    with pytest.raises(data.CacheError, match="manifest"):
        data.check_cache(TINY, d)
    other = data.DataConfig(**{**TINY.to_dict(), "seed": 6})
    with pytest.raises(data.CacheError, match="stale"):
        data.check_cache(other, cache_dir)


def test_task_level_states_lie_on_the_table_and_use_task_cameras():
    cfg = data.DataConfig(num_points=256, train_level="task", test_level="task", bag_puff_range=(0.01, 0.05))
    for family in data.FAMILIES:
        mesh = data.make_object(family, np.random.default_rng(3), bag_puff=cfg.bag_puff_range)
        v = data.deform_task(mesh, np.random.default_rng(4))
        assert v.shape == mesh.vertices.shape and abs(v[:, 2].min()) < 1e-9  # on the table
        s = data.sample_state(mesh, np.random.default_rng(5), cfg, "task", test=True)
        m = s["mask"]
        assert m.sum() > 100 and np.all(s["points"][m][:, 2] > -0.02)
        assert np.median(np.linalg.norm(s["points"][m] - s["true_points"][m], axis=-1)) < 0.01


def test_episode_views_and_voxel_filter_of_task_family_states():
    from smdjax.geometry_np import voxel_representatives

    base = dict(families=("racket", "book"), train_objects=1, novel_objects=0, num_points=4096, train_level="task")
    plain = data.DataConfig(**base)
    episode = data.DataConfig(**base, task_views="episode", voxel=0.015)
    assert plain.viewpoint_rows() == 2 and episode.viewpoint_rows() == 3  # the racket task's own `tool` view
    assert [c.name for c in data.task_cameras(None, 0.0, "racket", "episode")] == ["front", "side", "tool"]
    assert [c.name for c in data.task_cameras(None, 0.0, "book", "episode")] == ["front", "side"]
    (_, _, _, mesh, inst), (_, _, _, book, book_inst) = data._object_list(episode)
    a = data.sample_task_state(mesh, inst, np.random.default_rng(0), plain, "task", test=True)
    b = data.sample_task_state(mesh, inst, np.random.default_rng(0), episode, "task", test=True)
    c = data.sample_task_state(book, book_inst, np.random.default_rng(0), episode, "task", test=True)
    assert a["viewpoints"].shape == (2, 3) and b["viewpoints"].shape == c["viewpoints"].shape == (3, 3)
    np.testing.assert_allclose(c["viewpoints"][2], c["viewpoints"][1])  # padded by the last centre
    pb = b["points"][b["mask"]]
    assert a["points"][a["mask"]][:, 0].max() < 0.72 < pb[:, 0].max()  # the `tool` view sees the far end
    assert voxel_representatives(pb, 0.015).size == pb.shape[0]  # one point per 1.5 cm voxel
    with pytest.raises(ValueError, match="data.task_views must be one of"):
        data.DataConfig(task_views="all")
    with pytest.raises(ValueError, match="data.voxel must be >= 0"):
        data.DataConfig(voxel=-1.0)


def test_skeleton_labels_follow_the_family_coordinates_not_the_snapped_vertices():
    """Two bags meshed at different resolutions snap their k-th skeleton vertex to different template
    coordinates; with the family's coordinates the labelled k-th point is the same point of both."""
    import dataclasses

    from smdjax.scenes.cloth import make_pocket

    ref = make_pocket(0.30, 0.25, 7, 6, skeleton_shape=(5, 4))
    fine = make_pocket(0.30, 0.265, 8, 7, skeleton_shape=(5, 4))
    coords = ref.template[ref.skeleton]
    assert np.abs(fine.template[fine.skeleton] - coords).max() > 0.05  # snapping moved them
    cfg = data.DataConfig(num_points=2048, image_width=96, image_height=96)
    labelled = dataclasses.replace(fine, skeleton_template=coords)
    np.testing.assert_array_equal(labelled.skeleton_coordinates(), coords)
    np.testing.assert_array_equal(fine.skeleton_coordinates(), fine.template[fine.skeleton])
    s = data.observe_state(labelled, fine.vertices, np.random.default_rng(0), cfg, top_down=True)
    k = np.flatnonzero(s["skeleton_valid"][: len(coords)])
    assert k.size >= 10  # the top layer is seen from above
    got = s["template"][s["skeleton_index"][k]]
    assert np.abs(got - coords[k]).max(axis=1).max() < 0.05  # the family's point, not the vertex's
