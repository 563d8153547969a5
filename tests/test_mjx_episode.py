"""A whole peanuts episode on the MJX backend (``sim.backend=mjx``): demonstration, sparse
correspondences, the lift, one optimised interaction chunk, success check, figures.

Slow: on this 2-core CPU the MJX rollouts of the peanuts bag (98 particles) compile for minutes (the
105-frame demonstration, the lift, the gradient of the interaction horizon). Run with
``pytest -m slow tests/test_mjx_episode.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco.mjx")

from smdjax import viz  # noqa: E402
from smdjax.optim import OptimConfig  # noqa: E402
from smdjax.pipeline import EpisodeConfig, run_episode  # noqa: E402

#: Tiny closed loop: one optimised chunk of HORIZON frames (no re-plan), OPTIM_STEPS iterations.
HORIZON = 3
LIFT_FRAMES = 3
OPTIM_STEPS = 2


@pytest.mark.slow
def test_peanuts_episode_runs_on_mjx(tmp_path):
    config = EpisodeConfig(
        task="peanuts",
        backend="mjx",
        horizon_frames=HORIZON,
        chunk_frames=HORIZON,
        lift_frames=LIFT_FRAMES,
        optim=OptimConfig(steps=OPTIM_STEPS, replan_steps=1, restarts=1),
    )
    record = run_episode(config)
    summary = record.summary
    assert summary["backend"] == "mjx" and summary["task"] == "peanuts"
    assert isinstance(summary["success"], bool) and summary["success_reason"]
    assert summary["iterations"] == OPTIM_STEPS and summary["replans"] == 1
    # every update used a finite gradient (float32 MJX gave NaN after the solver converged, and
    # through CG's iterations on this 294-dof scene: the default solver is Newton)
    assert summary["skipped_gradient_steps"] == 0
    assert np.isfinite(summary["final_c_pos_m"]) and np.isfinite(summary["optimizer_terms"]["loss"])
    scene = record.instance.scene
    traj = record.executed_trajectory
    # every executed stage (the pipeline decides which: lift, scoop, ...) plus the optimised chunk
    assert traj.shape[0] >= HORIZON + 1 and traj.shape[1:] == (scene.num_particles, 3)
    assert record.executed_poses.shape == (traj.shape[0], 7)
    assert np.all(np.isfinite(traj)) and np.all(np.isfinite(record.executed_poses))
    assert all(np.all(np.isfinite(h)) for h in record.loss_history)
    # the figures of experiments/optimize.py
    viz.episode_figure(record, tmp_path / "keypoints_and_loss.png")
    viz.rollout_gif(record, tmp_path / "rollout.gif")
    assert (tmp_path / "keypoints_and_loss.png").stat().st_size > 0
    assert (tmp_path / "rollout.gif").stat().st_size > 0
