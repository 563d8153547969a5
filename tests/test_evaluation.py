"""The evaluation harness: Wilson intervals, methods and switches, episode store, Ray fan-out, reports.

Episodes here are a stand-in function (fast and deterministic); tests/test_evaluation_entry.py runs
real episodes through experiments/evaluate.py.
"""

import json
import os
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from smdjax.evaluation import (
    EpisodeStore,
    EvaluationError,
    MethodError,
    ProtocolError,
    aggregate,
    dense_all_correspondences,
    evaluate_from_config,
    generic_sparse_correspondences,
    make_specs,
    parse_methods,
    preflight,
    run_episodes,
    wilson_interval,
    write_docs_section,
)
from smdjax.evaluation.report import DOCS_BEGIN, DOCS_END
from smdjax.sparse import DegenerateKeypointsError


# ---------------------------------------------------------------------------------------------- stats
@pytest.mark.parametrize(
    "k, n, low, high",
    [  # Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson score)
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
        (0, 20, 0.0, 0.1611),
        (1, 29, 0.0061, 0.1718),
    ],
)
def test_wilson_interval_matches_published_values(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-4) and hi == pytest.approx(high, abs=1e-4)


def test_wilson_interval_edges_and_symmetry():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(20, 20)
    assert hi == 1.0 and lo == pytest.approx(1 - wilson_interval(0, 20)[1])
    lo, hi = wilson_interval(5, 10)
    assert lo + hi == pytest.approx(1.0)
    with pytest.raises(ValueError, match="0 <= successes <= episodes"):
        wilson_interval(3, 2)


# ---------------------------------------------------------------------------------------------- methods
METHODS = {
    "ours": {"label": "Ours", "group": "baseline", "overrides": {}},
    "no_pos": {"label": "Ours w/o c_pos", "group": "ablation", "overrides": {"optim": {"w_pos": 0.0}}},
    "sampling": {"label": "CEM", "group": "baseline", "overrides": {"optim": {"method": "cem", "restarts": 8}}},
}


def test_bad_method_values_are_clear_errors():
    with pytest.raises(MethodError, match=r"optim.method must be one of \['gradient', 'cem', 'rekep'\]"):
        parse_methods({"x": {"overrides": {"optim": {"method": "mppi"}}}})
    with pytest.raises(MethodError, match="group must be one of"):
        parse_methods({"x": {"group": "other"}})
    with pytest.raises(MethodError, match="optim.w_pos must be a number"):
        parse_methods({"x": {"overrides": {"optim": {"w_pos": "zero"}}}})


def _base_config():
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    conf = Path(__file__).resolve().parents[1] / "experiments" / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base=None):
        return OmegaConf.to_container(compose("config"), resolve=True)


def test_preflight_names_switches_the_episode_config_ignores_or_rejects():
    import dataclasses

    from smdjax.errors import ConfigError
    from smdjax.runner import validated_episode_config

    base = _base_config()
    methods = parse_methods(
        {
            **METHODS,
            "no_sparse": {"overrides": {"sparse": {"selection": "generic"}}},
            "no_dense": {"overrides": {"observation": {"tracker": {"keypoints": "generic"}}}},
        }
    )
    preflight(methods, base)  # every switch is wired into the episode config

    def broken(cfg):
        """An episode mapping that drops sparse.selection and rejects the tracker's keypoints."""
        tracker = (cfg.get("observation") or {}).get("tracker") or {}
        if tracker.get("keypoints") == "generic":
            raise ConfigError("observation.tracker.keypoints", "generic", "'dense'")
        return dataclasses.replace(validated_episode_config(cfg), sparse_selection="c_sparse")

    with pytest.raises(MethodError) as err:
        preflight(methods, base, mapper=broken)
    text = str(err.value)
    assert "no_sparse: sparse.selection='generic' is ignored" in text
    assert "no_dense: observation.tracker.keypoints='generic' is rejected" in text
    assert "ours" not in text and "no_pos" not in text


# ---------------------------------------------------------------------------------------------- harness
def fake_episode(config: dict):
    """Deterministic stand-in: even seeds succeed, w_pos = 0 always fails, seed 10003 raises a
    DegenerateKeypointsError, seed 10005 kills its process; reports switches like the pipeline should."""
    seed = int(config["seed"])
    if seed == 10003:
        raise DegenerateKeypointsError("only 2 mutual keypoint pairs")
    if seed == 10005:
        os._exit(3)
    optim = config.get("optim", {})
    ok = seed % 2 == 0 and optim.get("w_pos", 1.0) > 0
    summary = {
        "success": ok,
        "failure_module": None if ok else "optimization",
        "wall_time_s": 1.0 + seed % 3,
        "final_c_pos_m": 0.01 * (seed % 4),
        "optimizer_rollouts": 80 if optim.get("method", "gradient") == "gradient" else 1280,
        "switches": {"optim.method": optim.get("method", "gradient")},
    }
    traj = np.zeros((4, 5, 3), np.float32) + np.linspace(0, 0.1, 4)[:, None, None]
    scene = SimpleNamespace(rigid=SimpleNamespace(surface_points=np.eye(3, dtype=np.float32) * 0.05))
    return SimpleNamespace(
        summary=summary,
        executed_trajectory=traj,
        executed_poses=np.tile(np.array([0, 0, 0.1, 0, 0, 0, 1], np.float32), (4, 1)),
        instance=SimpleNamespace(scene=scene),
    )


def _specs(seeds, names=("ours", "no_pos", "sampling")):
    methods = parse_methods({k: METHODS[k] for k in names})
    return methods, make_specs(methods, {"racket": {"task": "racket", "optim": {"w_pos": 1.0}}}, seeds)


def test_store_writes_atomically_resumes_and_names_unreadable_files(tmp_path, capsys):
    methods, specs = _specs([10000, 10001])
    store = EpisodeStore(tmp_path)
    calls = []

    def counted(config):
        calls.append((config["seed"], config["optim"]))
        return fake_episode(config)

    records = run_episodes(specs, methods, store, episode_fn=counted, progress=False)
    assert len(calls) == 6 and [r["summary"]["success"] for r in records] == [True, False, False, False, True, False]
    assert not list(tmp_path.rglob("*.tmp"))  # no temporary file left behind
    stored = json.loads(store.path(specs[0]).read_text())
    assert stored["valid"] and stored["fingerprint"] == specs[0].fingerprint
    # a rerun resumes: nothing runs again, except the file that cannot be read
    store.path(specs[3]).write_text('{"summary": {"succ')
    calls.clear()
    again = run_episodes(specs, methods, store, episode_fn=counted, progress=False)
    assert [c[0] for c in calls] == [10001] and again == records[:3] + [again[3]] + records[4:]
    assert f"unreadable episode file {store.path(specs[3])}" in capsys.readouterr().out
    # a stored episode made with another config is refused, not silently reused or overwritten
    _, other = _specs([10000])
    other = [type(other[0])(s.method, s.task, s.seed, dict(s.config, tau=0.2), s.switches) for s in other]
    with pytest.raises(ValueError, match="made with another episode config"):
        run_episodes(other, methods, store, episode_fn=counted, progress=False)


def test_exceptions_keep_their_module_and_unreported_switches_make_episodes_invalid(tmp_path):
    methods, specs = _specs([10003, 10004])

    def silent(config):  # runs, but does not say which optimiser it used
        record = fake_episode(config)
        record.summary.pop("switches", None)
        return record

    records = run_episodes(specs, methods, EpisodeStore(tmp_path), episode_fn=silent, progress=False)
    by_id = {r["id"]: r for r in records}
    crashed = by_id["racket/ours/seed-10003"]["summary"]
    assert crashed["failure_module"] == "sparse" and "DegenerateKeypointsError" in crashed["failure"]
    assert by_id["racket/ours/seed-10004"]["valid"]  # ours sets no reported switch
    assert by_id["racket/sampling/seed-10003"]["valid"]  # a crash counts as the method's failure
    invalid = by_id["racket/sampling/seed-10004"]
    assert not invalid["valid"] and "optim.method='cem'" in invalid["invalid_reason"]
    results = aggregate(records)
    assert results["methods"]["sampling"]["episodes"] == 1 and results["methods"]["sampling"]["invalid"] == 1


def test_ray_fan_out_loses_only_the_killed_workers_episode(tmp_path):
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    methods, specs = _specs([10004, 10005, 10006, 10008], names=("ours",))
    records = run_episodes(specs, methods, EpisodeStore(tmp_path), workers=2, episode_fn=fake_episode, progress=False)
    assert records[0]["summary"]["success"] is True and records[0]["worker"]["pid"] != os.getpid()
    # every episode in a fresh worker process (a reused one would keep the compiled programs of all)
    pids = [records[i]["worker"]["pid"] for i in (0, 2, 3)]
    assert len(set(pids)) == 3 and records[3]["summary"]["success"] is True
    lost = records[1]["summary"]
    assert lost["success"] is False and lost["failure_module"] == "other"
    assert lost["failure"].startswith("worker lost: ") and records[1]["valid"]
    assert json.loads(EpisodeStore(tmp_path).path(specs[1]).read_text())["summary"] == lost


def test_a_rerun_runs_lost_episodes_again_but_not_failed_ones(tmp_path):
    from smdjax.evaluation.harness import is_lost, lost_episode

    methods, specs = _specs([10001, 10002], names=("ours",))
    store = EpisodeStore(tmp_path)
    failed = {"summary": {"success": False, "failure_module": "optimization"}, "completed": True, "worker": {"pid": 1}}
    store.write(specs[0], failed, methods["ours"])
    store.write(specs[1], lost_episode(specs[1], MemoryError("node out of memory")), methods["ours"])
    assert not is_lost(store.load(specs[0])) and is_lost(store.load(specs[1]))
    ran = []

    def counted(config):
        ran.append(config["seed"])
        return fake_episode(config)

    records = run_episodes(specs, methods, store, episode_fn=counted, progress=False)
    assert ran == [10002]  # the lost one only; the failure is an outcome and stays
    assert records[0]["summary"]["failure_module"] == "optimization"
    assert not is_lost(records[1]) and records[1]["summary"]["success"] is True


# ---------------------------------------------------------------------------------------------- reports
def _cfg(tmp_path, **changes):
    cfg = {
        "task": "racket",
        "suite": "single",
        "methods": METHODS,
        "episodes": 4,
        "first_seed": 10000,
        "output_dir": str(tmp_path / "out"),
        "eval": {"methods": ["ours", "no_pos"], "workers": 0, "gifs": True, "docs": str(tmp_path / "results.md")},
        "paper": {
            "baseline": {"methods": ["ours", "sampling"], "tasks": ["racket"]},
            "ablation": {"methods": ["ours", "no_pos"], "tasks": ["racket"]},
        },
        "optim": {"w_pos": 1.0},
    }
    for key, value in changes.items():
        cfg[key] = value
    return cfg


def _no_crash_episode(config):
    if int(config["seed"]) in (10003, 10005):
        config = dict(config, seed=int(config["seed"]) + 1)
    return fake_episode(config)


def test_evaluation_writes_results_tables_chart_and_gifs(tmp_path, monkeypatch):
    monkeypatch.setattr("smdjax.evaluation.preflight", lambda *a, **k: None)  # the stand-in config is not a real one
    cfg = _cfg(tmp_path)
    results = evaluate_from_config(cfg, {"racket": cfg}, episode_fn=_no_crash_episode, progress=False)
    ours = results["methods"]["ours"]
    assert (ours["episodes"], ours["successes"]) == (4, 3)  # seeds 10000-10003: odd seeds fail, 10003 runs as 10004
    assert ours["ci95"] == pytest.approx(list(wilson_interval(3, 4)))
    assert results["methods"]["no_pos"]["successes"] == 0
    assert results["methods"]["no_pos"]["failure_modules"] == {"optimization": 4}
    assert ours["mean_optimizer_rollouts"] == 80 and ours["tasks"]["racket"]["episodes"] == 4
    assert results["protocol"]["seed_set"] == "held_out"
    out = Path(cfg["output_dir"])
    assert json.loads((out / "results.json").read_text())["methods"]["ours"]["successes"] == 3
    tables = (out / "tables.md").read_text()
    assert "| Ours w/o c_pos | 0/4 (0%, 0-49) | 0.0% | optimization 4 |" in tables
    assert "FPFH" in tables and (out / "success_rates.png").stat().st_size > 1000
    gifs = sorted(p.name for p in (out / "gifs" / "racket" / "ours").iterdir())
    assert gifs == ["failure-seed-10001.gif", "success-seed-10000.gif"]  # the first of each kind
    assert [p.name for p in (out / "gifs" / "racket" / "no_pos").iterdir()] == ["failure-seed-10000.gif"]
    assert not (tmp_path / "results.md").exists()  # suite=single never writes the docs


def test_replay_draws_the_gifs_of_cells_run_without_them(tmp_path, monkeypatch):
    monkeypatch.setattr("smdjax.evaluation.preflight", lambda *a, **k: None)
    cfg = _cfg(tmp_path)
    cfg["eval"] = dict(cfg["eval"], gifs=False)
    evaluate_from_config(cfg, {"racket": cfg}, episode_fn=_no_crash_episode, progress=False)
    out = Path(cfg["output_dir"])
    assert not (out / "gifs").exists()
    calls = []

    def counted(config):
        calls.append(int(config["seed"]))
        return _no_crash_episode(config)

    cfg["eval"] = dict(cfg["eval"], run=False, replay_gifs=True)
    results = evaluate_from_config(cfg, {"racket": cfg}, episode_fn=counted, progress=False)
    assert sorted(calls) == [10000, 10000, 10001]  # ours: first success and failure; no_pos: first failure
    assert sorted(p.name for p in (out / "gifs" / "racket" / "ours").iterdir()) == [
        "failure-seed-10001.gif",
        "success-seed-10000.gif",
    ]
    assert [p.name for p in (out / "gifs" / "racket" / "no_pos").iterdir()] == ["failure-seed-10000.gif"]
    replays = {r["id"]: r for r in results["gif_replays"]}
    assert set(replays) == {"racket/ours/seed-10000", "racket/ours/seed-10001", "racket/no_pos/seed-10000"}
    assert all(r["gif"] and r["replay_success"] == r["stored_success"] for r in replays.values())
    assert results["methods"]["ours"]["episodes"] == 4  # replays are never counted
    assert (out / "replays" / "episodes" / "racket" / "ours" / "seed-10000.json").is_file()
    again = evaluate_from_config(cfg, {"racket": cfg}, episode_fn=counted, progress=False)
    assert len(calls) == 3 and again["gif_replays"] == []  # every GIF is there: nothing replays


def test_replay_that_ends_otherwise_draws_no_gif(tmp_path, monkeypatch):
    monkeypatch.setattr("smdjax.evaluation.preflight", lambda *a, **k: None)
    cfg = _cfg(tmp_path)
    cfg["eval"] = dict(cfg["eval"], methods=["ours"], gifs=False)
    evaluate_from_config(cfg, {"racket": cfg}, episode_fn=_no_crash_episode, progress=False)
    cfg["eval"] = dict(cfg["eval"], run=False, replay_gifs=True)

    def flipped(config):  # another machine: seed 10000 no longer succeeds
        return _no_crash_episode(dict(config, seed=10001) if int(config["seed"]) == 10000 else config)

    results = evaluate_from_config(cfg, {"racket": cfg}, episode_fn=flipped, progress=False)
    replays = {r["id"]: r for r in results["gif_replays"]}
    assert replays["racket/ours/seed-10000"] == {
        "id": "racket/ours/seed-10000",
        "stored_success": True,
        "replay_success": False,
        "stored_final_c_pos_m": 0.0,
        "replay_final_c_pos_m": 0.01,
        "gif": False,
    }
    folder = Path(cfg["output_dir"]) / "gifs" / "racket" / "ours"
    assert [p.name for p in folder.iterdir()] == ["failure-seed-10001.gif"]  # the success GIF is not drawn


def test_docs_tables_only_from_held_out_seeds(tmp_path, monkeypatch):
    monkeypatch.setattr("smdjax.evaluation.preflight", lambda *a, **k: None)
    docs = tmp_path / "results.md"
    docs.write_text(f"# Results\n\nhand-written\n\n{DOCS_BEGIN}\nold numbers\n{DOCS_END}\n\n## More\n")
    dev = _cfg(tmp_path, suite="paper", first_seed=0, episodes=2)
    with pytest.raises(ProtocolError, match="held-out seeds"):
        evaluate_from_config(dev, {"racket": dev}, episode_fn=_no_crash_episode, progress=False)
    assert not (tmp_path / "out" / "episodes").exists()  # refused before any episode ran
    held = _cfg(tmp_path, suite="paper", episodes=2)
    evaluate_from_config(held, {"racket": held}, episode_fn=_no_crash_episode, progress=False)
    text = docs.read_text()
    assert text.startswith("# Results\n\nhand-written\n\n") and text.endswith(f"{DOCS_END}\n\n## More\n")
    assert "old numbers" not in text and "### Baselines" in text and "### Ablations" in text
    assert "| racket | 1/2 (50%, 9-91) | 73.6% |" in text  # ours beside the paper's 73.6%
    with pytest.raises(ProtocolError):
        write_docs_section(docs, "x", {"protocol": {"seed_set": "development", "seeds": [0, 9]}})


def test_invalid_episodes_are_reported_after_the_outputs_are_written(tmp_path, monkeypatch):
    monkeypatch.setattr("smdjax.evaluation.preflight", lambda *a, **k: None)

    def silent(config):
        record = _no_crash_episode(config)
        record.summary.pop("switches")
        return record

    cfg = _cfg(tmp_path, episodes=1)
    cfg["eval"]["methods"] = ["ours", "sampling"]
    with pytest.raises(EvaluationError, match="racket/sampling/seed-10000"):
        evaluate_from_config(cfg, {"racket": cfg}, episode_fn=silent, progress=False)
    results = json.loads((Path(cfg["output_dir"]) / "results.json").read_text())
    assert results["methods"]["sampling"]["episodes"] == 0 and results["methods"]["sampling"]["invalid"] == 1


# ---------------------------------------------------------------------------------------------- baselines
def _grid(n, z=0.0):
    x, y = np.meshgrid(np.linspace(0, 0.3, n), np.linspace(0, 0.2, n))
    return np.column_stack([x.ravel(), y.ravel(), np.full(n * n, z)])


def test_dense_all_keeps_every_close_confident_pair():
    rigid_body = _grid(5)
    kr = rigid_body + np.array([0.0, 0.0, 0.02])
    kd = _grid(9)  # every rigid keypoint has one exactly 2 cm below
    corr = dense_all_correspondences(kr, kd, rigid_body, tau=0.03)
    assert corr.num_pairs == 25
    d = np.linalg.norm(kr[corr.rigid_indices] - kd[corr.deformable_indices], axis=1)
    np.testing.assert_allclose(d, np.min(np.linalg.norm(kr[:, None] - kd[None], axis=-1), axis=1)[corr.rigid_indices])
    # embeddings: deformable keypoints that today's cloud does not contain are dropped
    emb = np.eye(kd.shape[0])
    target = emb[: kd.shape[0] // 2]
    confident = dense_all_correspondences(kr, kd, rigid_body, 0.03, emb, target)
    assert 3 <= confident.num_pairs < 25 and np.all(confident.deformable_indices < kd.shape[0] // 2)
    with pytest.raises(DegenerateKeypointsError, match="dropped for a match score"):
        dense_all_correspondences(kr, kd, rigid_body, 0.03, emb, emb[:1])


def test_generic_pairs_follow_descriptors_not_distances():
    rng = np.random.default_rng(0)
    cloud = rng.uniform([-0.1, -0.1, 0], [0.1, 0.1, 0], (600, 3))
    centres, widths = rng.uniform(-0.12, 0.12, (10, 2)), rng.uniform(0.02, 0.06, 10)
    heights = rng.uniform(-0.03, 0.03, 10)
    d2 = ((cloud[:, None, :2] - centres[None]) ** 2).sum(-1)
    cloud[:, 2] = (heights * np.exp(-d2 / widths**2)).sum(1)  # bumps everywhere: no two places alike
    far_copy = cloud + np.array([1.0, 0.0, 0.0])  # the same shape 1 m away: distances say nothing
    kr_idx = rng.choice(600, 30, replace=False)
    kd_idx = np.concatenate([kr_idx[::-1], rng.choice(600, 10, replace=False)])
    kr, kd = cloud[kr_idx], far_copy[kd_idx]
    corr = generic_sparse_correspondences(kr, kd, kr - kr.mean(0), cloud, far_copy, num_pairs=4)
    assert corr.num_pairs == 4 and np.isnan(corr.tau)
    # each rigid keypoint is paired with the deformable keypoint at the same place of the shape
    np.testing.assert_allclose(kd[corr.deformable_indices] - kr[corr.rigid_indices], [[1.0, 0.0, 0.0]] * 4, atol=1e-9)
    np.testing.assert_allclose(corr.demo_distances, 1.0, atol=1e-9)


def test_an_episode_error_keeps_its_module_and_the_summary_so_far(tmp_path):
    from smdjax.errors import EpisodeError

    def failing(config):
        err = EpisodeError("rigid_tracking", "the tool left the cameras' view")
        err.summary = {"task": "racket", "seed": config["seed"], "transfer_method": "dense", "wall_time_s": 12.5}
        raise err

    methods, specs = _specs([10000], names=("ours",))
    (record,) = run_episodes(specs, methods, EpisodeStore(tmp_path), episode_fn=failing, progress=False)
    s = record["summary"]
    assert (s["failure_module"], s["transfer_method"], s["wall_time_s"]) == ("rigid_tracking", "dense", 12.5)
    assert s["failure"] == "EpisodeError: the tool left the cameras' view" and record["valid"]


def test_preflight_validates_each_methods_whole_config():
    methods = parse_methods({"few_worlds": {"overrides": {"optim": {"restarts": 0}}}})
    with pytest.raises(MethodError, match=r"few_worlds: its episode config is invalid \(optim.restarts=0"):
        preflight(methods, _base_config())
