"""One-shot transfer sweep (``smdjax.tasks.transfer_sweep``): bookkeeping with a stand-in episode
(quick), and the real thing at tiny resolution (slow: ``python -m pytest -m slow tests/test_transfer_sweep.py``)."""

import dataclasses
import json

import numpy as np
import pytest

import smdjax.pipeline as pipeline
from smdjax.errors import EpisodeError
from smdjax.optim import OptimConfig
from smdjax.pipeline import EpisodeConfig
from smdjax.tasks import transfer_sweep


class _Fake:
    def __init__(self, fail_seeds=(), crash_seeds=(), sparse_seeds=()):
        self.calls, self.fail, self.crash, self.sparse = [], set(fail_seeds), set(crash_seeds), set(sparse_seeds)

    def __call__(self, config, progress=None):
        self.calls.append((config.seed, config.demo_seed))
        if config.seed in self.crash:
            raise RuntimeError("simulated blow-up")
        if config.seed in self.sparse:
            raise EpisodeError("sparse", "only 2 mutual pairs under tau")
        ok = config.seed not in self.fail
        summary = {"seed": config.seed, "success": ok, "success_reason": "ok" if ok else "outside"}
        summary.update(final_c_pos_m=0.01 * config.seed, final_c_ori_deg=1.0, wall_time_s=0.1)
        if not ok:
            summary["failure_module"] = "optimization"
        return pipeline.EpisodeRecord(summary, *([None] * 5))


def test_sweep_writes_each_instance_and_resumes(tmp_path, monkeypatch):
    fake = _Fake(fail_seeds={2}, crash_seeds={3})
    monkeypatch.setattr(pipeline, "run_episode", fake)
    config = EpisodeConfig(task="racket", demo_seed=0)
    seen = []
    result = transfer_sweep(config, range(1, 4), tmp_path, lambda row, resumed: seen.append((row["seed"], resumed)))
    assert fake.calls == [(1, 0), (2, 0), (3, 0)] and seen == [(1, False), (2, False), (3, False)]
    assert result["ran"] == 3 and result["successes"] == 1
    assert result["failure_modules"] == {"optimization": 1, "other": 1}
    crashed = json.loads((tmp_path / "instance-3.json").read_text())
    assert not crashed["success"] and "simulated blow-up" in crashed["failure"]
    assert json.loads((tmp_path / "summary.json").read_text())["successes"] == 1
    # a rerun with one more instance runs only the new one
    result = transfer_sweep(config, range(1, 5), tmp_path, lambda row, resumed: seen.append((row["seed"], resumed)))
    assert fake.calls[3:] == [(4, 0)] and seen[3:] == [(1, True), (2, True), (3, True), (4, False)]
    assert result["ran"] == 4 and result["successes"] == 2
    assert [r["final_c_pos_m"] for r in result["rows"]][:2] == [0.01, 0.02]
    # stored instances of another config are not mixed in
    with pytest.raises(ValueError, match="another config"):
        transfer_sweep(dataclasses.replace(config, horizon_frames=7), range(1, 2), tmp_path)


def test_an_unreadable_instance_is_reported_by_path_and_run_again(tmp_path, monkeypatch):
    fake = _Fake(sparse_seeds={2})
    monkeypatch.setattr(pipeline, "run_episode", fake)
    config = EpisodeConfig(task="racket", demo_seed=0)
    transfer_sweep(config, [1, 2], tmp_path)
    assert json.loads((tmp_path / "instance-2.json").read_text())["failure_module"] == "sparse"
    broken = tmp_path / "instance-1.json"
    broken.write_text(broken.read_text()[:40])  # truncated, as by a run killed mid-write
    with pytest.warns(UserWarning, match=rf"{broken}: is not valid JSON.*running this instance again"):
        result = transfer_sweep(config, [1, 2], tmp_path)
    assert fake.calls == [(1, 0), (2, 0), (1, 0)]  # seed 1 again, seed 2 resumed
    assert result["rerun_unreadable"] == [str(broken)] and result["successes"] == 1
    assert result["failure_modules"] == {"sparse": 1}
    assert json.loads(broken.read_text())["success"] is True  # rewritten whole
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.slow
def test_sweep_runs_real_episodes_at_tiny_resolution(tmp_path):
    config = EpisodeConfig(
        task="racket",
        task_config={"cell_size": 0.1, "lift_frames": 6, "insert_frames": 18, "initial_deformation": {"kind": "none"}},
        demo_seed=0,
        horizon_frames=4,
        chunk_frames=2,
        lift_frames=3,
        optim=OptimConfig(steps=2, replan_steps=1, restarts=2),
    )
    result = transfer_sweep(config, [1, 2], tmp_path)
    assert result["ran"] == 2 and [r["seed"] for r in result["rows"]] == [1, 2]
    for r in result["rows"]:
        assert isinstance(r["success"], bool) and np.isfinite(r["final_c_pos_m"])
        assert r["success"] or r["failure_module"] in pipeline.ERROR_MODULES
        stored = json.loads((tmp_path / f"instance-{r['seed']}.json").read_text())
        assert stored["seed"] == r["seed"] and stored["demo_seed"] == 0 and "transfer_method" in stored
