"""Turn a run config (Hydra/OmegaConf or a plain dict) into an episode, with progress and outputs.

:func:`run_from_config` validates the whole config first (:mod:`smdjax.validation`: a bad option
fails in seconds, naming the option, the value and what is allowed), then runs the episode. Every
run writes ``summary.json``: a failed one records ``success: false``, the failure module
(:data:`smdjax.errors.FAILURE_MODULES`), the message and the traceback, then the error is raised
again (the command exits non-zero).
"""

from __future__ import annotations

import dataclasses
import time
import traceback
from pathlib import Path

from . import validation
from .errors import ConfigError, failure_module_of
from .io import write_json_atomic
from .optim import OptimConfig
from .pipeline import EpisodeConfig, run_episode

#: Options of the run config's ``observation`` section.
OBSERVATION_KEYS = ("seed", "cameras", "tracker")


def _to_dict(cfg) -> dict:
    if isinstance(cfg, dict):
        return cfg
    from omegaconf import OmegaConf

    return OmegaConf.to_container(cfg, resolve=True)


def _section(c: dict, name: str, cls, option: str) -> dict:
    """Options of ``c[name]`` for dataclass ``cls``; an unknown key raises :class:`ConfigError`."""
    values = dict(c.get(name) or {})
    known = {f.name for f in dataclasses.fields(cls)}
    for key in values:
        if key not in known:
            raise ConfigError(f"{option}.{key}", values[key], f"a known option of {option}: {sorted(known)}")
    return values


def dense_checkpoint_option(cfg) -> str | None:
    """The run config's ``dense.checkpoint`` (a checkpoint folder) or None (the committed one)."""
    return (_to_dict(cfg).get("dense") or {}).get("checkpoint")


def episode_config(cfg) -> EpisodeConfig:
    """Map the run config (see experiments/conf/config.yaml) onto :class:`EpisodeConfig`.

    Values are passed on as given (no casts), so :func:`smdjax.validation.validate_episode_config`
    sees what the user wrote. Unknown ``optim`` / ``observation.tracker`` keys raise
    :class:`~smdjax.errors.ConfigError`.
    """
    from .tracking import TrackerConfig

    c = _to_dict(cfg)
    obs = dict(c.get("observation") or {})
    for key in obs:
        if key not in OBSERVATION_KEYS:
            raise ConfigError(
                f"observation.{key}", obs[key], f"a known option of observation: {list(OBSERVATION_KEYS)}"
            )
    optim = _section(c, "optim", OptimConfig, "optim")
    tracker = _section(obs, "tracker", TrackerConfig, "observation.tracker")
    demo, sparse, loop = dict(c.get("demo") or {}), dict(c.get("sparse") or {}), dict(c.get("closed_loop") or {})
    fields = dict(
        task=c["task"],
        task_config=dict(c.get("task_config") or {}),
        seed=c.get("seed", 0),
        demo_seed=demo.get("seed", 0),
        transfer=demo.get("transfer", "dense"),
        backend=(c.get("sim") or {}).get("backend", "newton"),
        planner=c.get("planner", "offline"),
        num_rigid_keypoints=sparse.get("num_rigid_keypoints", 40),
        tau=sparse.get("tau", 0.05),
        num_pairs=sparse.get("num_pairs", 4),
        sparse_selection=sparse.get("selection", "c_sparse"),
        directional_target=sparse.get("directional_target", "parallel"),
        positional_target=sparse.get("positional_target", "zero"),
        horizon_frames=loop.get("horizon_frames", 30),
        chunk_frames=loop.get("chunk_frames", 15),
        lift_frames=loop.get("lift_frames", 10),
        observation_seed=obs.get("seed", 0),
        cameras=dict(obs.get("cameras") or {}),
        tracker=TrackerConfig(**tracker),
    )
    fields["dense_checkpoint"] = dense_checkpoint_option(c)
    try:
        fields["optim"] = OptimConfig(**optim)
    except ValueError as err:  # OptimConfig checks the pose options itself
        raise ConfigError("optim", optim, str(err)) from None
    return EpisodeConfig(**fields)


def validated_episode_config(cfg) -> EpisodeConfig:
    """:func:`episode_config` followed by the whole validation step (no simulation, no compilation),
    including the dense checkpoint of ``dense.checkpoint`` when the episode uses the dense model."""
    config = episode_config(cfg)
    validation.validate_episode_config(config)
    checkpoint = dense_checkpoint_option(cfg)
    if checkpoint is not None:
        validation.validate_option("dense.checkpoint", checkpoint)
        if validation.uses_dense_model(config) and getattr(config, "dense_checkpoint", None) is None:
            validation.check_dense_checkpoint(checkpoint)
    return config


def failure_summary(error: BaseException, cfg, wall_time_s: float) -> dict:
    """``summary.json`` of a failed run: what failed (module, message, traceback) and the run's options."""
    c = _to_dict(cfg)
    summary = dict(getattr(error, "summary", None) or {})  # what the episode recorded before failing
    summary.update(
        task=c.get("task"),
        seed=c.get("seed"),
        demo_seed=(c.get("demo") or {}).get("seed"),
        success=False,
        failure_module=failure_module_of(error),
        failure=str(error),
        error_type=type(error).__name__,
        traceback="".join(traceback.format_exception(type(error), error, error.__traceback__)),
        wall_time_s=wall_time_s,
        config={k: v for k, v in c.items() if k != "hydra"},
    )
    if isinstance(error, ConfigError):
        summary["failure_option"] = error.option
    return summary


def run_from_config(cfg) -> dict:
    """Validate, run one episode with a progress bar; save summary.json, a PNG and a GIF; print a
    summary. On any failure summary.json records it (see the module docstring) and the error is
    raised again."""
    t_start = time.perf_counter()
    c = _to_dict(cfg)
    out = Path(c.get("output_dir", "outputs")) / f"{c.get('task')}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    bar = None
    try:
        config = validated_episode_config(c)
        from tqdm import tqdm

        bar = tqdm(total=100, desc=f"{config.task}", bar_format="{l_bar}{bar}| {elapsed} {postfix}")

        def progress(stage: str, fraction: float) -> None:
            bar.n = int(100 * fraction)
            bar.set_postfix_str(stage)
            bar.refresh()

        record = run_episode(config, progress=progress)
    except Exception as error:
        if bar is not None:
            bar.close()
        summary = failure_summary(error, c, time.perf_counter() - t_start)
        write_json_atomic(out / "summary.json", summary)
        print(f"FAILURE ({summary['failure_module']}): {summary['failure']}\n  summary in {out / 'summary.json'}")
        raise
    bar.close()
    summary = record.summary
    write_json_atomic(out / "summary.json", summary)
    _save_figures(record, out)
    _print_summary(summary, out)
    return summary


def _save_figures(record, out: Path) -> None:
    from . import viz

    viz.episode_figure(record, out / "keypoints_and_loss.png")
    viz.rollout_gif(record, out / "rollout.gif")


def _print_summary(summary: dict, out: Path) -> None:
    status = "SUCCESS" if summary["success"] else f"FAILURE ({summary['failure_module']})"
    tracking = summary.get("tracking_keypoint_error_mean_m")
    print(
        f"{status}: {summary.get('failure') or summary['success_reason']}\n"
        f"  final c_pos = {summary['final_c_pos_m']:.4f} m, final c_ori = {summary['final_c_ori_deg']:.2f} deg "
        f"(as the agent believes them), iterations = {summary['iterations']}, wall time = "
        f"{summary['wall_time_s']:.1f} s\n"
        f"  planner = {summary['planner']}, transfer = {summary['transfer_method']}; keypoint errors against the "
        f"truth: transfer {summary['transfer_keypoint_error_mean_m']:.4f} m, tracking "
        f"{float('nan') if tracking is None else tracking:.4f} m, rigid "
        f"{summary['rigid_keypoint_error_final_m']:.4f} m\n"
        f"  outputs in {out}"
    )
