"""Figures of an episode: keypoints and correspondences, loss curves, rollout GIF (matplotlib, Agg)."""

from __future__ import annotations

import io
from pathlib import Path

import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import geometry  # noqa: E402


def _rigid_world(pose, body_points):
    return np.asarray(geometry.transform_points(jnp.asarray(pose), jnp.asarray(body_points)))


def episode_figure(record, path: Path) -> None:
    """PNG: the agent's model of the demonstration's final state with K_r (blue), K_d (red) and the
    C_sparse pairs (green), plus the loss curves."""
    fig = plt.figure(figsize=(12, 4.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    lesson = record.lesson
    q = lesson.final_positions
    ax.scatter(*q.T, s=2, c="0.7")
    kr = _rigid_world(lesson.final_tool_pose, lesson.rigid_keypoints)
    kd = lesson.skeleton_final
    ax.scatter(*kr.T, s=12, c="tab:blue", label="K_r")
    ax.scatter(*kd.T, s=12, c="tab:red", label="K_d")
    corr = lesson.correspondences
    for i, j in zip(corr.rigid_indices, corr.deformable_indices):
        ax.plot(*np.stack([kr[i], kd[j]]).T, c="tab:green", lw=2)
    ax.set_title("demonstration (the agent's model): keypoints and C_sparse")
    ax.legend(loc="upper left")
    ax.set_box_aspect((np.ptp(q[:, 0]) + 1e-3, np.ptp(q[:, 1]) + 1e-3, max(np.ptp(q[:, 2]), 0.05)))
    ax2 = fig.add_subplot(1, 2, 2)
    offset = 0
    for k, h in enumerate(record.loss_history):
        steps = np.arange(offset, offset + h.shape[0])
        ax2.plot(steps, h[:, 0], label=f"replan {k}")
        offset += h.shape[0]
    ax2.set_yscale("log")
    ax2.set_xlabel("optimiser iteration")
    ax2.set_ylabel("loss (unperturbed world)")
    if record.loss_history:
        ax2.legend()
    ax2.set_title("loss")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def rollout_gif(record, path: Path, every: int = 2) -> None:
    """GIF of the executed rollout (side and top views of particles and the rigid body)."""
    import imageio.v2 as imageio

    q = record.executed_trajectory
    rigid = record.instance.scene.rigid.surface_points[::3]
    lo = np.minimum(q.reshape(-1, 3).min(0), _rigid_world(record.executed_poses[0], rigid).min(0)) - 0.05
    hi = np.maximum(q.reshape(-1, 3).max(0), _rigid_world(record.executed_poses[0], rigid).max(0)) + 0.05
    frames = []
    for t in range(0, q.shape[0], every):
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
        r = _rigid_world(record.executed_poses[t], rigid)
        for ax, (a, b), name in zip(axes, [(0, 2), (0, 1)], ["side (x-z)", "top (x-y)"]):
            ax.scatter(q[t, :, a], q[t, :, b], s=3, c="tab:red", alpha=0.6)
            ax.scatter(r[:, a], r[:, b], s=2, c="tab:blue")
            ax.set_xlim(lo[a], hi[a])
            ax.set_ylim(lo[b], hi[b])
            ax.set_aspect("equal")
            ax.set_title(f"{name}, frame {t}")
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=70)
        plt.close(fig)
        buf.seek(0)
        frames.append(imageio.imread(buf))
    imageio.mimsave(path, frames, duration=0.1, loop=0)
