"""The validation step runs before any simulation, names the option, the value and what is
allowed; every failed run writes summary.json with the failure module and message."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import smdjax.runner as runner
from smdjax import validation
from smdjax.errors import FAILURE_MODULES, ConfigError, EpisodeError, failure_module_of
from smdjax.io import ResultFileError, read_json, write_json_atomic
from smdjax.tasks import registered_tasks

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "experiments" / "conf"


def run_config(*overrides: str, task: str = "racket") -> dict:
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = compose(config_name="config", overrides=[f"task={task}", *overrides])
    return OmegaConf.to_container(cfg, resolve=True)


# The four options, and more of the same kind: option, value as written, allowed text.
BAD_OPTIONS = [
    ("optim.steps=0", "optim.steps", "0", "an integer >= 1"),
    ("seed=-1", "seed", "-1", "an integer >= 0"),
    ("sparse.tau=0", "sparse.tau", "0", "> 0"),
    ("sparse.num_pairs=9", "sparse.num_pairs", "9", "in [3, 6]"),
    ("sparse.num_rigid_keypoints=5", "sparse.num_rigid_keypoints", "5", "in [20, 100]"),
    ("sparse.tau=-1", "sparse.tau", "-1", "> 0"),
    ("optim.learning_rate=0", "optim.learning_rate", "0", "> 0"),
    ("optim.initial_guess=random", "optim.initial_guess", "'random'", "'stay', 'kabsch'"),
    ("closed_loop.chunk_frames=40", "closed_loop.chunk_frames", "40", "<= closed_loop.horizon_frames (30)"),
    ("planner=gpt", "planner", "'gpt'", "'auto', 'offline', 'vlm'"),
    ("sim.backend=bullet", "sim.backend", "'bullet'", "'mjx', 'newton'"),
    ("demo.transfer=magic", "demo.transfer", "'magic'", "'template', 'dense'"),
    ("+sparse.directional_target=normal", "sparse.directional_target", "'normal'", "'parallel', 'demonstration'"),
    ("+sparse.positional_target=offset", "sparse.positional_target", "'offset'", "'zero', 'demonstration'"),
    ("+observation.mode=privileged", "observation.mode", "'privileged'", "a known option of observation"),
    ("+observation.tracker.dense=on", "observation.tracker.dense", "'on'", "'off', 'report', 'anchor'"),
    ("+optim.stepz=3", "optim.stepz", "3", "a known option of optim"),
    ("+task_config.cell_sise=0.1", "task_config.cell_sise", "0.1", "unknown key 'cell_sise'"),
    ("+task_config.physics.frction=0.1", "task_config.physics.frction", "0.1", "unknown key 'frction'"),
    ("+task_config.cell_size=0", "task_config.cell_size", "0", "> 0"),
    ("+task_config.insert_frames=0", "task_config.insert_frames", "0", "an integer >= 1"),
    ("+task_config.bag_yaw_range_deg=[8,-8]", "task_config.bag_yaw_range_deg", "[8, -8]", "low <= high"),
    ("+task_config.subtype=squash", "task_config.subtype", "'squash'", "'badminton', 'table_tennis', 'tennis'"),
    ("+task_config.success.inside_fraction=1.5", "task_config.success.inside_fraction", "1.5", "in [0.0, 1.0]"),
    ("+task_config.initial_deformation.kind=wobble", "task_config.initial_deformation.kind", "'wobble'", "'drop'"),
    ("+task_config.initial_deformation.drop_hight=1", "task_config.initial_deformation.drop_hight", "1", "unknown"),
]


@pytest.mark.parametrize("override, option, value, allowed", BAD_OPTIONS)
def test_bad_option_is_named_with_its_value_and_the_allowed_values(override, option, value, allowed):
    with pytest.raises(ConfigError) as info:
        runner.validated_episode_config(run_config(override))
    error = info.value
    assert error.option == option and error.failure_module == "config"
    assert str(error).startswith(f"{option}={value} is not allowed")
    assert allowed in str(error)


@pytest.mark.parametrize("task", registered_tasks())
def test_default_config_of_every_task_passes(task):
    config = runner.episode_config(run_config(task=task))
    validation.validate_episode_config(config, check_files=False)


def test_planner_vlm_without_an_endpoint_fails_before_the_episode(monkeypatch):
    for name in ("SMDJAX_VLM_BASE_URL", "SMDJAX_VLM_MODEL"):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(ConfigError, match=r"planner='vlm' is not allowed: .*SMDJAX_VLM_BASE_URL"):
        runner.validated_episode_config(run_config("planner=vlm"))
    monkeypatch.setenv("SMDJAX_VLM_BASE_URL", "http://127.0.0.1:9/v1")
    monkeypatch.setenv("SMDJAX_VLM_MODEL", "m")
    assert runner.validated_episode_config(run_config("planner=vlm")).planner == "vlm"


def test_mesh_spec_keys_units_and_files_are_checked(tmp_path):
    obj = tmp_path / "bag.obj"
    obj.write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n")
    ok = {"deformable_mesh": {"path": str(obj), "units": "m", "regions": {"closed_end": [0, 1]}}}
    validation.validate_task_config("racket", ok)
    cases = [
        ({"deformable_mesh": {"path": str(obj), "unit": "cm"}}, "task_config.deformable_mesh", "['unit']"),
        ({"rigid_mesh": {"path": str(obj), "units": "inch"}}, "task_config.rigid_mesh", "units must be one of"),
        ({"rigid_mesh": str(tmp_path / "missing.obj")}, "task_config.rigid_mesh", "no such file"),
        ({"rigid_mesh": {"path": str(obj), "align": "magic"}}, "task_config.rigid_mesh", "align must be one of"),
        ({"deformable_mesh": {"path": str(obj), "regions": {"top": "up"}}}, "task_config.deformable_mesh", "rule"),
    ]
    for task_config, option, words in cases:
        with pytest.raises(ConfigError) as info:
            validation.validate_task_config("racket", task_config)
        assert info.value.option == option and words in str(info.value)


def test_a_corrupt_dense_checkpoint_fails_before_the_episode(tmp_path):
    from smdjax.dense.checkpoint import DEFAULT_CHECKPOINT

    bad = tmp_path / "ckpt"
    shutil.copytree(DEFAULT_CHECKPOINT, bad)
    params = bad / "params.npz"
    data = bytearray(params.read_bytes())
    data[len(data) // 2] ^= 0xFF
    params.write_bytes(bytes(data))
    with pytest.raises(ConfigError, match=r"dense.checkpoint=.*corrupt") as info:
        runner.validated_episode_config(run_config(f"dense.checkpoint={bad}"))
    assert info.value.option == "dense.checkpoint"
    # the committed checkpoint, selected by path, passes; unused (no dense model) it is not loaded
    runner.validated_episode_config(run_config(f"dense.checkpoint={DEFAULT_CHECKPOINT}"))
    runner.validated_episode_config(run_config(f"dense.checkpoint={bad}", "+observation.tracker.dense=off"))


def test_failed_runs_write_summary_with_module_and_message(tmp_path, monkeypatch):
    cfg = run_config("optim.steps=0", f"output_dir={tmp_path / 'a'}")
    with pytest.raises(ConfigError):
        runner.run_from_config(cfg)
    (summary_path,) = (tmp_path / "a").glob("racket-*/summary.json")
    summary = read_json(summary_path)
    assert summary["success"] is False and summary["failure_module"] == "config"
    assert summary["failure_option"] == "optim.steps" and "optim.steps=0" in summary["failure"]
    assert "Traceback" in summary["traceback"] and summary["wall_time_s"] < 5.0
    # an episode's own error keeps its module; anything else is "other"
    for error, module in [(EpisodeError("sparse", "only 2 pairs under tau"), "sparse"), (RuntimeError("x"), "other")]:

        def failing_episode(config, progress=None, error=error):
            raise error

        monkeypatch.setattr(runner, "run_episode", failing_episode)
        out = tmp_path / module
        with pytest.raises(type(error)):
            runner.run_from_config(run_config(f"output_dir={out}"))
        (summary_path,) = out.glob("racket-*/summary.json")
        summary = read_json(summary_path)
        assert summary["failure_module"] == module and summary["failure"] == str(error)


def test_error_types():
    assert set(FAILURE_MODULES) >= {"plan", "sparse", "dense", "rigid_tracking", "optimization", "config", "other"}
    with pytest.raises(ValueError, match="failure module"):
        EpisodeError("physics", "x")
    assert failure_module_of(ValueError("x")) == "other" and failure_module_of(EpisodeError("dense", "x")) == "dense"
    import pickle

    error = pickle.loads(pickle.dumps(ConfigError("seed", -1, "an integer >= 0")))
    assert error.option == "seed" and error.failure_module == "config" and "seed=-1" in str(error)


def test_atomic_json_and_reads_that_name_the_file(tmp_path):
    import numpy as np

    path = write_json_atomic(tmp_path / "sub" / "r.json", {"a": np.float32(1.5), "b": np.arange(3)})
    assert read_json(path) == {"a": 1.5, "b": [0, 1, 2]}
    assert [p.name for p in path.parent.iterdir()] == ["r.json"]  # no temporary file left behind
    path.write_text('{"a": 1.5, "b": [0, 1')  # truncated, as by an interrupted plain write
    with pytest.raises(ResultFileError, match=rf"{path}: is not valid JSON") as info:
        read_json(path)
    assert info.value.path == path
    with pytest.raises(ResultFileError, match="no such file"):
        read_json(tmp_path / "none.json")


def test_main_job_exits_nonzero_within_seconds_and_records_the_failure(tmp_path):
    t0 = time.perf_counter()
    result = subprocess.run(
        [sys.executable, "experiments/optimize.py", "task=racket", "optim.steps=0", f"output_dir={tmp_path}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "HYDRA_FULL_ERROR": "0"},
        timeout=120,
    )
    elapsed = time.perf_counter() - t0
    assert result.returncode != 0
    assert "optim.steps=0 is not allowed: optim.steps must be an integer >= 1" in result.stdout + result.stderr
    (summary_path,) = tmp_path.glob("racket-*/summary.json")
    summary = json.loads(summary_path.read_text())
    assert summary["failure_module"] == "config" and summary["success"] is False
    assert summary["wall_time_s"] < 5.0, summary["wall_time_s"]  # validation only; the rest is imports
    assert elapsed < 180.0  # interpreter start and imports (jax, warp, newton) on a loaded 2-core machine
