"""experiments/dense_gpu_job.py's checks that run before any data is made (no training here)."""

import sys
from pathlib import Path

import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import dense_gpu_job as job  # noqa: E402

from smdjax.dense import train as train_lib  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "experiments" / "conf" / "dense" / "train_sim_gpu.yaml"
OFFSET_CHECKPOINT = Path(__file__).resolve().parents[1] / "smdjax" / "dense" / "checkpoints" / "sim_gpu_offset"


def _config(variant, overrides=()):
    train = job.variant_config(yaml.safe_load(CONFIG.read_text()), variant, False, list(overrides))
    return train_lib.train_config_from_dict(train)


def test_overrides_reach_every_stage_and_bad_ones_name_themselves():
    cfg = _config("offset", ["data.sim_seeds=12", "finetune.learning_rate=0.0003"])
    assert cfg.data.sim_seeds == 12 and cfg.finetune.learning_rate == pytest.approx(3e-4)
    assert cfg.student_network.layer_offset and not cfg.student_network.normal_features
    with pytest.raises(ValueError, match="KEY=VALUE"):
        job.apply_overrides({}, ["sim_seeds"])
    with pytest.raises(ValueError, match="unknown train config keys"):
        _config("offset", ["no_such_key=1"])


def test_init_from_accepts_the_same_network_and_names_what_differs():
    job.check_init_from(OFFSET_CHECKPOINT, {"offset": _config("offset")})
    with pytest.raises(ValueError, match=r"variant 'xyz'.*layer_offset"):
        job.check_init_from(OFFSET_CHECKPOINT, {"xyz": _config("xyz")})
    with pytest.raises(ValueError, match="--init-from .*no_such_model"):
        job.check_init_from(OFFSET_CHECKPOINT.parent / "no_such_model", {"offset": _config("offset")})


def test_labelled_variants_of_one_kind_take_their_own_overrides_over_the_kinds_defaults():
    sets = ["offset-w3:loss.offset_weight=3", "offset-w3:finetune.learning_rate=0.0001", "offset:loss.co_weight=2"]
    plain = _config("offset", job.variant_overrides("offset", sets))
    heavy = _config("offset-w3", job.variant_overrides("offset-w3", sets))
    assert plain.loss.offset_weight == job.OFFSET_WEIGHT and plain.loss.co_weight == 2
    assert heavy.loss.offset_weight == 3 and heavy.finetune.learning_rate == pytest.approx(1e-4)
    assert heavy.student_network.layer_offset and heavy.loss.co_weight == plain.loss.co_weight / 2
    with pytest.raises(ValueError, match="known kinds"):
        job.variant_base("offsets-w3")
    with pytest.raises(ValueError, match="VARIANT:KEY=VALUE"):
        job.variant_overrides("offset", ["loss.offset_weight=3"])
