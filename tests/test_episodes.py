"""A multi-stage episode of every registered task at tiny resolution, from observed clouds, and a
one-shot transfer to a second shape (slow: ``python -m pytest -m slow tests/test_episodes.py``)."""

import numpy as np
import pytest

from smdjax.optim import OptimConfig
from smdjax.pipeline import EpisodeConfig, run_episode
from smdjax.tasks import registered_tasks

# Coarse cloths and short stages keep one episode to a minute or two on a 2-core CPU.
TINY = {
    "racket": {"cell_size": 0.1, "lift_frames": 6, "insert_frames": 18},
    "hanger": {"cell_size": 0.06},
    "book": {"cell_size": 0.06},
    "peanuts": {"cell_size": 0.06},
}
FAST = {"initial_deformation": {"kind": "pinch_drag", "move_frames": 3, "settle_frames": 6}}


def _tiny_episode(task: str, seed: int = 0, demo_seed: int = 0):
    config = EpisodeConfig(
        task=task,
        task_config={**TINY[task], **FAST},
        seed=seed,
        demo_seed=demo_seed,
        horizon_frames=4,
        chunk_frames=2,
        lift_frames=3,
        optim=OptimConfig(steps=2, replan_steps=1, restarts=2),
    )
    return run_episode(config).summary


def test_every_task_has_tiny_settings():
    assert set(TINY) == set(registered_tasks())


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(TINY))
def test_multistage_episode_from_observed_clouds(task):
    s = _tiny_episode(task)
    assert s["executed_stages"] == s["stages"], "every planned stage runs, in order"
    assert s["observation"] == "camera" and len(s["tracking"]) >= 1
    assert np.isfinite(s["final_c_pos_m"]) and np.isfinite(s["tracking_keypoint_error_mean_m"])
    assert isinstance(s["success"], bool)
    if not s["success"]:
        assert s["failure_module"] in ("plan", "sparse", "dense", "rigid_tracking", "optimization", "other")


@pytest.mark.slow
def test_one_shot_transfer_to_a_second_shape():
    s = _tiny_episode("racket", seed=7, demo_seed=0)
    assert s["seed"] == 7 and s["demo_seed"] == 0 and "transfer" in s
    assert s["executed_stages"] == s["stages"] and np.isfinite(s["final_c_pos_m"])
