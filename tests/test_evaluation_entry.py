"""experiments/evaluate.py end to end with real episodes (quick settings: tiny cloth, two optimiser steps).

The default suite runs one method for one episode in-process; the slow one runs every method the
pipeline wires today on Ray workers and checks that a rerun resumes from the stored episodes.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from smdjax.tasks import registered_tasks

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "experiments" / "conf"
#: Methods whose switches the pipeline runs today (the others are refused before any simulation
#: until their switches are wired; see smdjax.evaluation.methods.SWITCHES).
WIRED = [
    "ours",
    "rekep",
    "unigarment",
    "sampling",
    "no_sparse",
    "no_dense",
    "no_pos",
    "no_ori",
    "no_sim_grad",
    "demo_targets",
]


def _evaluate(out: Path, *overrides: str, timeout: int = 900) -> dict:
    command = [sys.executable, str(ROOT / "experiments" / "evaluate.py"), "task=racket", "episodes=1", "quick=true"]
    proc = subprocess.run(
        [*command, f"output_dir={out}", *overrides], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads((out / "results.json").read_text())


def test_evaluate_config_selects_every_task_and_lists_every_method():
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        for name in registered_tasks():
            cfg = compose("evaluate", overrides=[f"task={name}"])
            assert cfg.task == name and cfg.first_seed >= 10000
        assert set(cfg.methods) == {p.stem for p in (CONF / "method").glob("*.yaml")}
        assert set(cfg.paper.baseline.methods) | set(cfg.paper.ablation.methods) <= set(cfg.methods)


@pytest.mark.slow  # one full episode through the entry point, about two minutes
def test_quick_evaluation_of_one_episode(tmp_path):
    out = tmp_path / "eval"
    results = _evaluate(out, "eval.methods=[ours]", "eval.workers=0")
    ours = results["methods"]["ours"]
    assert ours["episodes"] == 1 and ours["successes"] in (0, 1) and len(ours["ci95"]) == 2
    assert ours["ci95"] == ([0.0, pytest.approx(0.7935, abs=1e-4)] if ours["successes"] == 0 else [0.2065, 1.0])
    stored = json.loads((out / "episodes" / "racket" / "ours" / "seed-10000.json").read_text())
    assert stored["config"]["optim"]["steps"] == 2 and stored["config"]["task_config"]["cell_size"] == 0.1
    assert stored["summary"]["seed"] == 10000 and stored["summary"]["demo_seed"] == 0
    assert (out / "tables.md").read_text().count("| racket |") >= 1
    assert len(list((out / "gifs" / "racket" / "ours").glob("*.gif"))) == 1


@pytest.mark.slow
def test_every_wired_method_on_ray_workers_and_a_rerun_resumes(tmp_path):
    out = tmp_path / "eval"
    methods = "eval.methods=[" + ",".join(WIRED) + "]"
    results = _evaluate(out, methods, "eval.workers=2", timeout=3000)
    assert {name: m["episodes"] for name, m in results["methods"].items()} == dict.fromkeys(WIRED, 1)
    files = sorted(out.glob("episodes/racket/*/seed-10000.json"))
    assert len(files) == len(WIRED)
    before = {f: f.read_text() for f in files}
    again = _evaluate(out, methods, "eval.workers=2", timeout=600)
    assert again["methods"] == results["methods"] and {f: f.read_text() for f in files} == before
