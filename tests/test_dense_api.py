"""smdjax.dense API: the committed checkpoint loads and beats the xyz baseline; matching, confidence,
corrupt checkpoints."""

import json
import shutil
import warnings

import numpy as np
import pytest

import smdjax.dense as dense
from smdjax.dense import checkpoint, data, evaluate

# A small set in the task distribution the checkpoint is trained for (the tasks' own objects on the
# table seen by the task cameras, docs/dense.md), with a data seed the checkpoint never saw: new
# deformations of task seed 0 ("seen") and the held-out development object 900 ("novel"); the test
# splits only, so generation stays fast.
EVAL_DATA = data.DataConfig(
    families=("racket", "hanger"),
    train_objects=1,
    novel_objects=1,
    test_per_object=3,
    num_points=512,
    seed=2024,
    train_level="task",
    test_level="task",
)
# The committed model must beat the xyz baseline by this margin (share within 5% of the diagonal)
# on held-out deformations of these unseen objects.
MIN_MARGIN = 0.15


@pytest.fixture(scope="module")
def model():
    return dense.load_model()


@pytest.fixture(scope="module")
def eval_set():
    return {s: data.generate_split(EVAL_DATA, s, progress=False) for s in ("test_seen", "test_novel")}


# "sim_gpu_xyz", "sim_gpu_offset", "sim_gpu_offset96": GPU runs of the task-family recipe (docs/dense.md
# "Results"), shipped beside the default; the last two with the layer-offset head, the third fine-tuned further.
@pytest.mark.parametrize("name", ["default", "sim_gpu_xyz", "sim_gpu_offset", "sim_gpu_offset96"])
def test_shipped_checkpoint_beats_xyz_baseline(name, model, eval_set):
    shipped = model if name == "default" else dense.load_model(name)
    r = evaluate.evaluate_methods({"xyz": "xyz", "model": shipped}, eval_set, progress=False)
    assert r["model"]["seen"]["points"] > 300 and r["model"]["novel"]["points"] > 300
    for split in ("seen", "novel"):
        assert r["model"][split]["within"] > r["xyz"][split]["within"] + MIN_MARGIN, (split, r)


def test_samples_with_no_visible_point_take_part_in_no_pair(eval_set):
    # A state the cameras saw none of (e.g. the bag lifted out of view) must not stop the evaluation.
    blind = {k: {f: v.copy() for f, v in split.items()} for k, split in eval_set.items()}
    blind["test_seen"]["mask"][1] = False
    blind["test_novel"]["mask"][0] = False
    with pytest.warns(UserWarning, match="1 test_seen and 1 test_novel samples have no visible object point"):
        pairs = evaluate.eval_pairs(blind)
    used = {(a, i) for a, i, _, _ in sum(pairs.values(), [])} | {(b, j) for _, _, b, j in sum(pairs.values(), [])}
    assert ("test_seen", 1) not in used and ("test_novel", 0) not in used
    assert len(pairs["novel"]) == blind["test_novel"]["mask"].shape[0] - 1
    with pytest.warns(UserWarning):
        r = evaluate.evaluate_methods({"xyz": "xyz"}, blind, progress=False)
    assert r["xyz"]["seen"]["points"] > 0 and np.isfinite(r["xyz"]["novel"]["within"])


def test_keypoint_tracker(model, eval_set):
    s = eval_set["test_seen"]
    ref, cur = s["points"][0][s["mask"][0]], s["points"][1][s["mask"][1]]
    tracker = dense.KeypointTracker(model, ref, ref[[0, 5, 9]], refine_k=1)
    positions, confidence = tracker(ref)
    np.testing.assert_allclose(positions, ref[[0, 5, 9]], atol=1e-6)  # same cloud: the points themselves
    res = dense.KeypointTracker(model, ref, ref[[0, 5, 9]])(cur)
    assert res.positions.shape == (3, 3) and res.confidence.shape == (3,) and res.low_confidence.shape == (3,)
    assert np.all(np.isfinite(res.positions)) and np.all(res.confidence <= 1.0 + 1e-5)


def test_embed_match_track_transfer(model, eval_set):
    s = eval_set["test_seen"]
    pts, mask = s["points"][0], s["mask"][0]
    e = dense.embed(model, pts, mask)
    assert e.shape == (512, 64)
    np.testing.assert_allclose(np.linalg.norm(e[mask], axis=1), 1.0, atol=1e-4)
    assert np.all(e[~mask] == 0)
    cloud = pts[mask]
    idx, score = dense.match(dense.embed(model, cloud)[:5], cloud, dense.embed(model, cloud))
    assert idx.shape == (5,) and np.all(score <= 1.0 + 1e-5)
    kp = np.array([0, 10, 20])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", dense.LowConfidenceWarning)
        res = dense.track_keypoints(model, cloud, kp, cloud)
    np.testing.assert_allclose(res.positions, cloud[kp], atol=1e-6)  # same cloud: the points themselves
    assert res.confidence.shape == (3,) and np.all(res.score > 0.99)
    assert not res.low_confidence.any() and np.all((res.confidence > 0.5) & (res.confidence <= 1.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", dense.LowConfidenceWarning)
        res = dense.transfer_keypoints(model, cloud, cloud[kp] + 1e-4, s["points"][1][s["mask"][1]])
    assert res.positions.shape == (3, 3) and res.confidence.shape == (3,) and res.low_confidence.shape == (3,)


def test_low_confidence_is_reported(model):
    cloud = np.random.default_rng(0).uniform(-0.2, 0.2, size=(300, 3)).astype(np.float32)
    with pytest.warns(dense.LowConfidenceWarning):
        res = dense.track_keypoints(model, cloud, [0, 1], cloud, threshold=1.01)
    assert res.low_confidence.all() and res.any_low_confidence


@pytest.mark.slow
def test_large_cloud_subset_path(model):
    cloud = np.random.default_rng(1).uniform(-0.2, 0.2, size=(700, 3)).astype(np.float32)
    e = dense.embed(model, cloud, max_points=256)
    assert e.shape == (700, 64)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-4)


def test_corrupt_checkpoints_raise(tmp_path):
    src = checkpoint.DEFAULT_CHECKPOINT
    bad = tmp_path / "bad"
    shutil.copytree(src, bad)
    with open(bad / checkpoint.PARAMS_FILE, "r+b") as f:
        f.seek(200)
        f.write(b"\x00\x01\x02\x03")
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        dense.load_model(bad)
    with pytest.raises(checkpoint.CheckpointError, match="does not exist"):
        dense.load_model(tmp_path / "nowhere")
    shape = tmp_path / "shape"
    shutil.copytree(src, shape)
    meta = json.loads((shape / checkpoint.META_FILE).read_text())
    meta["network"]["embed_dim"] = 32
    (shape / checkpoint.META_FILE).write_text(json.dumps(meta))
    with pytest.raises(checkpoint.CheckpointError, match="shape"):
        dense.load_model(shape)
    (shape / checkpoint.META_FILE).write_text("{not json")
    with pytest.raises(checkpoint.CheckpointError, match="JSON"):
        dense.load_model(shape)
    (shape / checkpoint.META_FILE).unlink()
    with pytest.raises(checkpoint.CheckpointError, match="missing"):
        dense.load_model(shape)


def test_saved_model_loads_exactly(tmp_path):
    """load_model builds the network from shapes only (no random initialisation) and fills every
    parameter from the file: the loaded model equals the saved one, parameters and embeddings."""
    from smdjax.dense.network import TINY_CONFIG, make_network

    saved = make_network(TINY_CONFIG, seed=3)
    loaded = dense.load_model(checkpoint.save_model(tmp_path / "tiny", saved))
    a, b = checkpoint.flatten_params(saved), checkpoint.flatten_params(loaded)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    points = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    np.testing.assert_array_equal(dense.embed(saved, points), dense.embed(loaded, points))
