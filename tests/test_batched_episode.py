"""Batched episodes (smdjax.batched): B instances in lockstep give each instance the episode it has alone.

One tiny racket batch, the demonstrated instance (seed 0, its world restarted after the
demonstration) and a novel one (seed 5), against the same two episodes run one by one: the same
outcome, the same executed truth, the same keypoint errors, one demonstration instead of two, and
every world step and belief prediction of the execution batched. Those two comparisons run four
episodes (about 100 s on a 2-core CPU): slow suite, ``python -m pytest -m slow tests/test_batched_episode.py``.
"""

import dataclasses

import numpy as np
import pytest

from smdjax import agent as agent_module
from smdjax import batched, world
from smdjax.optim import OptimConfig
from smdjax.pipeline import EpisodeConfig, run_episode
from smdjax.tracking import TrackerConfig

TINY = EpisodeConfig(
    task="racket",
    task_config={"cell_size": 0.1, "lift_frames": 6, "insert_frames": 18,
                 "initial_deformation": {"kind": "pinch_drag", "move_frames": 3, "settle_frames": 6}},
    demo_seed=0, horizon_frames=4, chunk_frames=2, lift_frames=3, transfer="template",
    tracker=TrackerConfig(dense="off"), optim=OptimConfig(steps=2, replan_steps=1, restarts=2),
)  # fmt: skip
SEEDS = (0, 5)
# On the CPU a batched rollout is the single-world one bit for bit, and each instance's optimiser
# update is its own: the batch reproduces the sequential episodes exactly; the tolerance [m] leaves
# room for float32 round-off should a future XLA or Warp reorder a sum.
TRAJECTORY_ATOL = 1e-6


def _counting(monkeypatch, cls, name, calls):
    original = getattr(cls, name)

    def spy(self, *args, **kwargs):
        key = f"{cls.__name__}.{name}"
        calls[key] = calls.get(key, 0) + 1
        return original(self, *args, **kwargs)

    monkeypatch.setattr(cls, name, spy)


@pytest.fixture(scope="module")
def episodes():
    configs = [dataclasses.replace(TINY, seed=s) for s in SEEDS]
    with pytest.MonkeyPatch.context() as mp:
        calls: dict = {}
        for cls, name in (
            (world.World, "demonstrate"),
            (world.World, "step"),
            (world.World, "_advance"),
            (world.WorldBatch, "step"),
            (agent_module.Belief, "predict"),
        ):
            _counting(mp, cls, name, calls)
        together = batched.run_batched_episodes(configs)
        batched_calls = dict(calls)
        calls.clear()
        alone = [run_episode(c) for c in configs]
        alone_calls = dict(calls)
    return alone, together, (batched_calls, alone_calls)


@pytest.mark.slow  # four tiny episodes, about 100 s on a 2-core CPU
def test_a_batch_reproduces_the_episodes_run_one_by_one(episodes):
    alone, together, _ = episodes
    for a, b in zip(alone, together):
        sa, sb = a.summary, b.summary
        assert sb["seed"] == sa["seed"] and sb["batch"]["size"] == len(SEEDS)
        assert (sb["success"], sb["failure_module"]) == (sa["success"], sa["failure_module"])
        assert sb["executed_stages"] == sa["executed_stages"] == sa["stages"]
        np.testing.assert_allclose(b.executed_trajectory, a.executed_trajectory, rtol=0, atol=TRAJECTORY_ATOL)
        np.testing.assert_allclose(b.executed_poses, a.executed_poses, rtol=0, atol=TRAJECTORY_ATOL)
        for key in ("final_c_pos_m", "final_c_ori_deg", "transfer_keypoint_error_mean_m",
                    "tracking_keypoint_error_mean_m", "rigid_keypoint_error_final_m"):  # fmt: skip
            assert sb[key] == pytest.approx(sa[key], abs=1e-6), key
        assert sb["iterations"] == sa["iterations"] and sb["replans"] == sa["replans"]
        assert sb["optimizer_gradient_rollouts"] == sa["optimizer_gradient_rollouts"] > 0
        for la, lb in zip(a.loss_history, b.loss_history):
            np.testing.assert_allclose(lb, la, rtol=1e-6, atol=1e-9)
    assert together[0].summary["transfer_method"] == "same_object"
    assert together[1].summary["transfer_method"] == "template"
    outcome = batched.same_outcomes([a.summary for a in alone], [b.summary for b in together])
    assert outcome == (True, [])


@pytest.mark.slow  # four tiny episodes, about 100 s on a 2-core CPU
def test_a_batch_demonstrates_once_and_steps_its_worlds_together(episodes):
    _, together, (calls, alone) = episodes
    assert calls["World.demonstrate"] == 1 and alone["World.demonstrate"] == len(SEEDS)
    assert "World.step" not in calls, "every world step of the batch runs in a WorldBatch"
    # the instances' commands have the same lengths: each batched step serves every instance
    assert len(SEEDS) * calls["WorldBatch.step"] == alone["World.step"] == calls["World._advance"] >= 2 * 3
    # the only single-world predictions are the demonstration's replay in the one `learn`
    assert calls["Belief.predict"] == len(together[0].lesson.tracking)
    assert together[0].lesson is together[1].lesson


def test_same_outcomes_names_each_difference():
    a = [{"seed": 1, "success": True, "failure_module": None, "final_c_pos_m": 0.01, "final_c_ori_deg": 3.0}]
    b = [dict(a[0], final_c_pos_m=0.01 + 2 * batched.OUTCOME_TOLERANCE["final_c_pos_m"])]
    same, differences = batched.same_outcomes(a, b)
    assert not same and len(differences) == 1 and "final_c_pos_m" in differences[0] and "seed 1" in differences[0]
    assert batched.same_outcomes(a, [dict(a[0])]) == (True, [])
    c = [dict(a[0], success=False, failure_module="optimization")]
    assert batched.same_outcomes(a, c)[1] == [
        "seed 1: success True vs False",
        "seed 1: failure_module None vs 'optimization'",
    ]


def test_a_batch_is_checked_before_any_simulation():
    with pytest.raises(ValueError, match=r"differ only in seed.*\['horizon_frames'\]"):
        batched.check_batch([TINY, dataclasses.replace(TINY, seed=1, horizon_frames=6)])
    with pytest.raises(ValueError, match="distinct seeds"):
        batched.check_batch([dataclasses.replace(TINY, seed=1)] * 2)
    with pytest.raises(ValueError, match="sim.backend=newton"):
        batched.check_batch([dataclasses.replace(TINY, backend="mjx")])
    with pytest.raises(ValueError, match="at least one"):
        batched.check_batch([])


# ------------------------------------------------------------------ eval.batch and the sweep's batch
class _Record:
    def __init__(self, config):
        seed = config["seed"] if isinstance(config, dict) else config.seed
        self.summary = {"seed": seed, "success": seed % 2 == 0, "failure_module": None if seed % 2 == 0 else "dense"}


def test_the_harness_runs_each_cells_episodes_in_batches(tmp_path):
    from smdjax.errors import EpisodeError
    from smdjax.evaluation import EpisodeStore, make_specs, parse_methods, run_episodes
    from smdjax.evaluation.harness import batches as batches_of

    methods = parse_methods(
        {"ours": {"label": "Ours"}, "no_pos": {"label": "w/o pos", "overrides": {"optim": {"w_pos": 0.0}}}}
    )
    specs = make_specs(methods, {"racket": {"task": "racket"}}, [10000, 10001, 10002])
    batches = []

    def batch_fn(configs):
        batches.append([(c["seed"], c.get("optim", {}).get("w_pos")) for c in configs])
        if configs[0].get("optim", {}).get("w_pos") == 0.0 and len(configs) == 1:
            raise ValueError("a rejected batch")
        return [EpisodeError("sparse", "two pairs") if c["seed"] == 10001 else _Record(c) for c in configs]

    records = run_episodes(specs, methods, EpisodeStore(tmp_path), batch=2, batch_fn=batch_fn, progress=False)
    assert batches == [[(10000, None), (10001, None)], [(10002, None)], [(10000, 0.0), (10001, 0.0)], [(10002, 0.0)]]
    summaries = {r["id"]: r["summary"] for r in records}
    assert summaries["racket/ours/seed-10000"]["success"] is True
    assert summaries["racket/ours/seed-10001"]["failure_module"] == "sparse"
    assert summaries["racket/ours/seed-10002"]["success"] is True
    rejected = summaries["racket/no_pos/seed-10002"]
    assert rejected["success"] is False and "a rejected batch" in rejected["failure"]
    assert run_episodes(specs, methods, EpisodeStore(tmp_path), batch=2, batch_fn=batch_fn, progress=False) == records
    assert len(batches) == 4, "a rerun resumes from the stored episodes"
    seed_major = sorted(specs, key=lambda spec: spec.seed)  # the evaluation's order
    assert [[(s.method, s.seed) for s in run] for run in batches_of(seed_major, 2)] == [
        [("ours", 10000), ("ours", 10001)],
        [("no_pos", 10000), ("no_pos", 10001)],
        [("ours", 10002)],
        [("no_pos", 10002)],
    ]
    with pytest.raises(ValueError, match="eval.batch must be an integer >= 1"):
        run_episodes(specs, methods, EpisodeStore(tmp_path / "x"), batch=0, progress=False)
    mjx = make_specs(methods, {"peanuts": {"task": "peanuts", "sim": {"backend": "mjx"}}}, [10000])
    with pytest.raises(ValueError, match=r"needs sim.backend=newton.*ours on peanuts: 'mjx'"):
        run_episodes(specs + mjx, methods, EpisodeStore(tmp_path / "y"), batch=2, progress=False)
    assert not (tmp_path / "y").exists() or not any((tmp_path / "y").rglob("*.json"))


def test_the_transfer_sweep_runs_its_instances_in_batches(tmp_path, monkeypatch):
    from smdjax.tasks import transfer_sweep

    calls = []

    def fake_batch(configs):
        calls.append([c.seed for c in configs])
        return [_Record(c) for c in configs]

    monkeypatch.setattr(batched, "run_batched_episodes", fake_batch)
    monkeypatch.setattr("smdjax.pipeline.run_episode", lambda c: calls.append([c.seed]) or _Record(c))
    result = transfer_sweep(TINY, range(1, 6), tmp_path, batch=2)
    assert calls == [[1, 2], [3, 4], [5]] and result["successes"] == 2
    assert result["failure_modules"] == {"dense": 3}
    (tmp_path / "instance-3.json").unlink()
    result = transfer_sweep(TINY, range(1, 7), tmp_path, batch=2)
    assert calls[3:] == [[3, 6]] and [r["resumed"] for r in result["rows"]] == [True, True, False, True, True, False]
    with pytest.raises(ValueError, match="batch must be an integer >= 1"):
        transfer_sweep(TINY, range(1, 2), tmp_path, batch=0)
