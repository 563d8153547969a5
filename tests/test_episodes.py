"""A multi-stage episode of every registered task at tiny resolution, from observed clouds, and a
one-shot transfer to a second shape (slow: ``python -m pytest -m slow tests/test_episodes.py``)."""

import numpy as np
import pytest
from episode_costs import believed_costs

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


TINY_OPTIM = OptimConfig(steps=2, replan_steps=1, restarts=2)
#: Measured on seed 0 (2026-12-22), as (believed keypoint cost at the end, the optimiser's own
#: objective at its last plan, not moving): racket 0.8265, 0.8262, 0.8830; peanuts 0.1158, 0.1100,
#: 0.1144; hanger 0.2371, 0.2368, 0.2369; book 0.3837, 0.3830, 0.3828 (the transfer to seed 7: 0.7916
#: at the end vs 0.8504). In the 4-frame horizon the book's and the hanger's tools barely move, and
#: for the peanuts the end belief carries the tracker's correction (the belief follows the tracked
#: clouds; 1.4 cm of keypoint error at the end), so there a cost may only not grow by more than
#: COST_TOLERANCE; the others fall below not moving.
REDUCES_PLAN = ("peanuts", "racket")
REDUCES_COST = ("racket",)
COST_TOLERANCE = 0.02


def _tiny_episode(task: str, seed: int = 0, demo_seed: int = 0):
    config = EpisodeConfig(
        task=task,
        task_config={**TINY[task], **FAST},
        seed=seed,
        demo_seed=demo_seed,
        horizon_frames=4,
        chunk_frames=2,
        lift_frames=3,
        optim=TINY_OPTIM,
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
    assert s["success"] is (s["failure_module"] is None)
    if not s["success"]:
        assert s["failure_module"] in ("plan", "sparse", "dense", "rigid_tracking", "optimization", "other")
    after, no_motion = believed_costs(s, TINY_OPTIM)
    planned = s["optimizer_terms"]["loss"]  # its last plan's objective: keypoint cost plus penalties
    print(f"{task}: believed keypoint cost {after:.4f}, planned objective {planned:.4f} (no motion {no_motion:.4f})")
    assert _below(planned, no_motion, task in REDUCES_PLAN), ("planned", planned, no_motion)
    assert _below(after, no_motion, task in REDUCES_COST), ("believed", after, no_motion)


def _below(cost: float, no_motion: float, strictly: bool) -> bool:
    return cost < no_motion * (1.0 if strictly else 1.0 + COST_TOLERANCE)


@pytest.mark.slow
def test_one_shot_transfer_to_a_second_shape():
    s = _tiny_episode("racket", seed=7, demo_seed=0)
    assert s["seed"] == 7 and s["demo_seed"] == 0 and s["transfer_method"] == "dense"
    assert s["executed_stages"] == s["stages"] and np.isfinite(s["final_c_pos_m"])
    after, no_motion = believed_costs(s, TINY_OPTIM)
    print(f"transfer: believed keypoint cost {after:.4f} (no motion {no_motion:.4f}), success {s['success']}")
    assert after < no_motion, "the executed optimisation must lower the believed keypoint cost"
