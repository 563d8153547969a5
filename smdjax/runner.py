"""Turn a run config (Hydra/OmegaConf or a plain dict) into an episode, with progress and outputs."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from .optim import OptimConfig
from .pipeline import EpisodeConfig, run_episode


def episode_config(cfg) -> EpisodeConfig:
    """Map the run config (see experiments/conf/config.yaml) onto :class:`EpisodeConfig`."""
    from omegaconf import OmegaConf

    c = OmegaConf.to_container(cfg, resolve=True) if not isinstance(cfg, dict) else cfg
    optim_fields = {f.name for f in dataclasses.fields(OptimConfig)}
    unknown = set(c.get("optim", {})) - optim_fields
    if unknown:
        raise ValueError(f"unknown optim options {sorted(unknown)}; known: {sorted(optim_fields)}")
    from .tracking import TrackerConfig

    obs = dict(c.get("observation") or {})
    tracker_fields = {f.name for f in dataclasses.fields(TrackerConfig)}
    unknown = set(obs.get("tracker") or {}) - tracker_fields
    if unknown:
        raise ValueError(f"unknown observation.tracker options {sorted(unknown)}; known: {sorted(tracker_fields)}")
    return EpisodeConfig(
        task=c["task"],
        task_config=dict(c.get("task_config") or {}),
        seed=int(c.get("seed", 0)),
        demo_seed=int(c.get("demo", {}).get("seed", 0)),
        transfer=str(c.get("demo", {}).get("transfer", "dense")),
        backend=c.get("sim", {}).get("backend", "newton"),
        planner=c.get("planner", "offline"),
        num_rigid_keypoints=int(c["sparse"]["num_rigid_keypoints"]),
        tau=float(c["sparse"]["tau"]),
        num_pairs=int(c["sparse"]["num_pairs"]),
        horizon_frames=int(c["closed_loop"]["horizon_frames"]),
        chunk_frames=int(c["closed_loop"]["chunk_frames"]),
        lift_frames=int(c["closed_loop"]["lift_frames"]),
        observation_seed=int(obs.get("seed", 0)),
        cameras=dict(obs.get("cameras") or {}),
        tracker=TrackerConfig(**(obs.get("tracker") or {})),
        optim=OptimConfig(**c.get("optim", {})),
    )


def run_from_config(cfg) -> dict:
    """Run one episode with a progress bar; save summary.json, a PNG and a GIF; print a summary."""
    from tqdm import tqdm

    from . import viz

    config = episode_config(cfg)
    out_root = Path(cfg["output_dir"] if isinstance(cfg, dict) else cfg.output_dir)
    out = out_root / f"{config.task}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=100, desc=f"{config.task}", bar_format="{l_bar}{bar}| {elapsed} {postfix}")

    def progress(stage: str, fraction: float) -> None:
        bar.n = int(100 * fraction)
        bar.set_postfix_str(stage)
        bar.refresh()

    record = run_episode(config, progress=progress)
    bar.close()
    summary = record.summary
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    viz.episode_figure(record, out / "keypoints_and_loss.png")
    viz.rollout_gif(record, out / "rollout.gif")
    status = "SUCCESS" if summary["success"] else "FAILURE"
    print(
        f"{status}: {summary.get('failure') or summary['success_reason']}\n"
        f"  final c_pos = {summary['final_c_pos_m']:.4f} m, final c_ori = {summary['final_c_ori_deg']:.2f} deg, "
        f"iterations = {summary['iterations']}, wall time = {summary['wall_time_s']:.1f} s\n"
        f"  planner = {summary['planner']}, transfer = {summary['transfer_method']}, keypoint errors against "
        f"the truth: transfer {summary['transfer_keypoint_error_mean_m']:.4f} m, tracking "
        f"{summary['tracking_keypoint_error_mean_m'] or float('nan'):.4f} m, rigid "
        f"{summary['rigid_keypoint_error_final_m']:.4f} m; outputs in {out}"
    )
    return summary
