"""The world/agent boundary: the agent never reads the world's truth (smdjax.boundary)."""

import ast
from pathlib import Path

import numpy as np
import pytest
from episode_costs import believed_costs

import smdjax
from smdjax import boundary, observe
from smdjax.boundary import Truth, TruthAccessError, agent_side, world_only, world_side
from smdjax.interface import Command, DemoRecord, Percept
from smdjax.tasks import get_task

# Agent-side modules: what they may not import (the world's truth and its scoring).
AGENT_MODULES = ("agent.py", "perception.py", "tracking.py", "interface.py")
WORLD_MODULES = {"smdjax.world", "smdjax.scoring", "smdjax.tasks.initial_state"}


def test_truth_is_readable_on_the_world_side_only():
    truth = Truth(secret=np.arange(3))
    with pytest.raises(TruthAccessError, match="secret"):
        truth.secret  # noqa: B018
    with agent_side(), pytest.raises(TruthAccessError):
        truth.secret  # noqa: B018
    with world_side():
        np.testing.assert_array_equal(truth.secret, np.arange(3))
    with pytest.raises(TruthAccessError):
        truth.secret = 1


def test_world_only_functions_refuse_the_agent():
    @world_only
    def read(t):
        return t.secret

    truth = Truth(secret=7)
    assert read(truth) == 7  # the function runs on the world side
    with agent_side(), pytest.raises(TruthAccessError, match="read"):
        read(truth)
    with agent_side(), pytest.raises(TruthAccessError, match="build"):
        get_task("racket").build({"cell_size": 0.1}, 0)  # drawing an instance is the world's


def test_agent_modules_import_nothing_of_the_world():
    root = Path(smdjax.__file__).parent
    for name in AGENT_MODULES:
        tree = ast.parse((root / name).read_text())
        imported = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                base = "smdjax" if node.level == 1 else ""
                mod = ".".join(p for p in (base, node.module or "") if p)
                imported |= {mod} | {f"{mod}.{a.name}" for a in node.names}
            elif isinstance(node, ast.Import):
                imported |= {a.name for a in node.names}
        assert not imported & WORLD_MODULES, f"{name} imports {imported & WORLD_MODULES}"


def _guard_agent_calls(monkeypatch):
    """Every public Agent method must receive only percepts, commands, records, stages and plain
    values, never a World, a Truth or a task instance of the world."""
    from smdjax import agent as agent_module
    from smdjax.world import World

    calls = []
    for name in ("learn", "begin", "plan", "auxiliary_command", "optimise", "update", "finish", "place_arm"):
        original = getattr(agent_module.Agent, name)

        def spy(self, *args, _original=original, _name=name, **kwargs):
            for a in list(args) + list(kwargs.values()):
                assert not isinstance(a, (World, Truth)), f"Agent.{_name} was handed {type(a).__name__}"
                if isinstance(a, (Percept, DemoRecord, Command)):
                    continue
            assert boundary.in_agent() is False  # the call enters the agent side itself
            calls.append(_name)
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(agent_module.Agent, name, spy)
    return calls


def test_full_episode_behind_the_guard(monkeypatch):
    """A whole tiny episode (novel instance, dense transfer) with every agent call checked; any read
    of the truth from agent code raises TruthAccessError and fails the episode."""
    from smdjax.optim import OptimConfig
    from smdjax.pipeline import EpisodeConfig, run_episode

    calls = _guard_agent_calls(monkeypatch)
    reads = []
    original = Truth.__getattr__

    def counting(self, name):
        reads.append((name, boundary.in_agent()))
        return original(self, name)

    monkeypatch.setattr(Truth, "__getattr__", counting)
    config = EpisodeConfig(
        task_config={"cell_size": 0.1, "lift_frames": 6, "insert_frames": 18,
                     "initial_deformation": {"kind": "pinch_drag", "move_frames": 3, "settle_frames": 6}},
        seed=5, demo_seed=0, horizon_frames=4, chunk_frames=4, lift_frames=3,
        optim=OptimConfig(steps=1, replan_steps=1, restarts=2),
    )  # fmt: skip
    summary = run_episode(config).summary
    after, no_motion = believed_costs(summary, config.optim)
    assert after < no_motion, f"believed keypoint cost {after:.4f}, not moving: {no_motion:.4f}"
    assert {"learn", "begin", "plan", "optimise", "update", "finish"} <= set(calls)
    assert reads and not any(in_agent for _, in_agent in reads), "the truth was read on the agent side"
    assert summary["transfer_method"] == "dense"


def test_percepts_carry_no_truth():
    fields = {f for f in Percept.__dataclass_fields__}
    assert fields == {"frame", "clouds", "cameras", "tool_pose", "tool_in_hand", "grasp_points", "grasp_closed"}
    cams = observe.default_cameras()
    assert all(isinstance(c, observe.Camera) for c in cams)
