"""smdjax.dense.train: a few steps lower the loss on tiny data; stages export, resume and plot."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from smdjax.dense import checkpoint, data, train
from smdjax.dense.network import TINY_CONFIG, make_network

SEED = 0
TINY_DATA = data.DataConfig(
    families=("bag",),
    train_objects=2,
    novel_objects=1,
    flat_per_object=2,
    mild_per_object=1,
    train_per_object=2,
    test_per_object=1,
    num_points=64,
    image_width=24,
    image_height=24,
    seed=3,
)
TWO_LEVEL = dataclasses.replace(
    TINY_CONFIG,
    sa_points=(16, 4),
    sa_radii=(0.4, 1.0),
    sa_neighbors=(8, 4),
    sa_mlps=((16,), (16,)),
    fp_mlps=((16,), (16,)),
    head_width=16,
    embed_dim=8,
)
LOSS = train.LossConfig(num_queries=16, num_negatives=12, c2f_num_hard=4)
# The loss of the last logged step must be below the first by at least this much.
MIN_DECREASE = 0.05


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    return data.load_dataset(TINY_DATA, tmp_path_factory.mktemp("dense_train_cache") / "d", progress=False)


def _fixed_run(tiny_dataset, workdir, steps, checkpoint_every=100):
    batch = train.TripletSampler(tiny_dataset["flat"], SEED).batch(2)
    model = make_network(TWO_LEVEL, seed=SEED)

    def loss_fn(m, b, key, extra):  # fixed key: the same queries every step
        return train.triplet_loss(m, b, jax.random.key(SEED), LOSS, planar=False, with_c2f=False)

    stage = train.StageConfig(steps=steps, batch_size=2, learning_rate=1e-2, warmup_steps=1)
    return train.run_stage(
        "fixed", model, loss_fn, lambda: batch, stage, workdir, SEED,
        checkpoint_every=checkpoint_every, log_every=1, progress=False,
    )  # fmt: skip


def test_few_steps_lower_the_loss_and_each_checkpoint_leaves_a_partial_export(tiny_dataset, tmp_path):
    model, history = _fixed_run(tiny_dataset, tmp_path, steps=12, checkpoint_every=5)
    assert history[-1]["total"] < history[0]["total"] - MIN_DECREASE
    assert (tmp_path / "fixed" / "loss.png").is_file()
    loaded = checkpoint.load_model(tmp_path / "fixed" / "model")
    assert loaded.config == TWO_LEVEL
    meta = checkpoint.read_metadata(tmp_path / "fixed" / "model")
    assert meta["metadata"]["steps"] == 12 and "partial" not in meta["metadata"]
    partial = checkpoint.read_metadata(tmp_path / "fixed" / "latest")["metadata"]  # the last checkpoint's
    assert partial["partial"] is True and partial["steps"] == 10 and partial["planned_steps"] == 12
    assert checkpoint.load_model(tmp_path / "fixed" / "latest").config == TWO_LEVEL  # checksum checked


@pytest.mark.slow
def test_stage_resumes_from_orbax(tiny_dataset, tmp_path):
    _fixed_run(tiny_dataset, tmp_path, steps=6, checkpoint_every=3)
    assert (tmp_path / "fixed" / "orbax").is_dir()
    _, history = _fixed_run(tiny_dataset, tmp_path, steps=9, checkpoint_every=3)
    steps = [h["step"] for h in history]
    assert steps == sorted(set(steps)) and steps[-1] == 9
    assert json.loads((tmp_path / "fixed" / "history.json").read_text())[-1]["step"] == 9


def test_triplet_sampler_pairs():
    split = {
        "object_id": np.array([0, 0, 1, 1, 2]),
        "family_id": np.array([0, 0, 0, 0, 1]),
        "points": np.zeros((5, 4, 3)),
    }
    s = train.TripletSampler(split, SEED)
    idx = s.indices(32)
    obj = split["object_id"]
    assert np.all(obj[idx[0]] == obj[idx[1]])
    two = obj[idx[0]] != 2
    assert np.all(obj[idx[2]][two] != obj[idx[0]][two])  # another object of the family
    assert np.all(split["family_id"][idx[2]] == split["family_id"][idx[0]])


def test_train_config_from_dict():
    cfg = train.train_config_from_dict(
        {"student_network": {"preset": "thin"}, "finetune": {"steps": 7}, "loss": {"num_negatives": 150}}
    )
    assert cfg.finetune.steps == 7 and cfg.loss.num_negatives == 150
    assert cfg.teacher_network.planar and not cfg.student_network.planar
    with pytest.raises(ValueError):
        train.train_config_from_dict({"bogus": 1})
