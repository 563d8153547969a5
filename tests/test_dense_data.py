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
