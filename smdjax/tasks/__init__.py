"""Task registry: ``get_task(name)``, ``registered_tasks()``; one module per task."""

from __future__ import annotations

import importlib

from .base import Demonstration, SuccessReport, Task, TaskInstance

# name -> module that registers it (imported on first use, so importing smdjax stays cheap).
_TASK_MODULES = {
    "racket": "smdjax.tasks.racket",
    "hanger": "smdjax.tasks.hanger",
    "book": "smdjax.tasks.book",
    "peanuts": "smdjax.tasks.peanuts",
}
_REGISTRY: dict[str, Task] = {}


def register(name: str):
    """Class decorator: register a task class under ``name`` (an instance is created once)."""

    def wrap(cls):
        _REGISTRY[name] = cls()
        return cls

    return wrap


def registered_tasks() -> tuple[str, ...]:
    return tuple(sorted(_TASK_MODULES))


def get_task(name: str) -> Task:
    if name not in _TASK_MODULES:
        raise ValueError(f"unknown task {name!r}; registered tasks: {', '.join(registered_tasks())}")
    if name not in _REGISTRY:
        importlib.import_module(_TASK_MODULES[name])
    return _REGISTRY[name]


__all__ = [
    "Demonstration",
    "SuccessReport",
    "Task",
    "TaskInstance",
    "build_instance",
    "demonstration_sweep",
    "transfer_sweep",
    "get_task",
    "register",
    "registered_tasks",
]


def build_instance(name: str, task_config: dict | None, seed: int, backend):
    """The instance an episode's world starts from: ``task.build``, the instance's drawn physics, the
    world's substeps and the seeded initial deformation of ``task_config`` (:func:`smdjax.world.world_instance`)."""
    from ..world import world_instance

    return world_instance(name, task_config, seed, backend)[0]


def demonstration_sweep(name: str, seeds, backend, task_config: dict | None = None, progress=None) -> list[dict]:
    """Run the scripted demonstration of task ``name`` on each seed's world instance (drawn physics,
    world substeps, initial deformation: what an episode's demonstration runs on); one record per seed:
    ``{"seed", "success", "reason", "metrics", "initial_deformation", "physics_factors"}`` (exceptions
    are recorded as failures with their message, never swallowed silently)."""
    from ..world import world_instance

    task = get_task(name)
    rows = []
    for seed in seeds:
        try:
            inst, factors = world_instance(name, task_config, int(seed), backend)
            report = task.demonstrate(inst, backend).success
            row = {"seed": int(seed), "success": bool(report.success), "reason": report.reason}
            row["metrics"] = report.metrics
            row["initial_deformation"] = inst.extras.get("initial_deformation")
            row["physics_factors"] = factors
        except Exception as err:  # recorded with its type: a crash is a failure with a cause
            row = {"seed": int(seed), "success": False, "reason": f"{type(err).__name__}: {err}"}
        rows.append(row)
        if progress is not None:
            progress(row)
    return rows


def _sweep_fingerprint(config) -> dict:
    """The options of an episode config that a resumed sweep must share with the stored instances
    (everything but the execution seed), as plain JSON data."""
    import dataclasses
    import json

    data = dataclasses.asdict(config)
    data.pop("seed", None)
    return json.loads(json.dumps(data, default=str))


def transfer_sweep(config, seeds, out_dir=None, progress=None, batch: int = 1) -> dict:
    """One-shot transfer: one demonstration (``config.demo_seed``) executed on each novel instance.

    Args:
      config: a :class:`smdjax.pipeline.EpisodeConfig`; its ``seed`` is replaced by each of ``seeds``.
      seeds: the execution instances (task seeds), e.g. ``range(1, 11)``.
      out_dir: if given, ``instance-<seed>.json`` (the episode summary) is written there (atomically)
        as soon as each instance finishes, and an instance whose file exists with the same config is
        loaded instead of run again (resumable); a stored instance made with another config raises;
        an unreadable one (truncated, not JSON) is reported by path (a warning, and
        ``rerun_unreadable`` in the result) and run again. ``summary.json`` is rewritten after every
        instance.
      progress: ``progress(row, resumed)`` after each instance (``row`` as in the returned rows).
      batch: instances run this many at a time as one batched episode
        (:func:`smdjax.batched.run_batched_episodes`, the same outcomes as one by one); 1: one by one.

    Returns:
      ``{"task", "demo_seed", "seeds", "ran", "successes", "failure_modules" (module -> count),
      "rerun_unreadable" (paths), "rows"}``; one row per instance: seed, success, failure_module,
      reason, success metrics, final c_pos [m] / c_ori [deg], gradient health (skipped optimiser
      updates, if the episode reports them), wall time [s], resumed. An exception in an episode is
      recorded as a failure (its ``failure_module``, else ``"other"``) with its message.
    """
    import dataclasses
    import time
    import traceback
    import warnings
    from pathlib import Path

    from .. import pipeline
    from ..errors import failure_module_of
    from ..io import ResultFileError, read_json, write_json_atomic

    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
    fingerprint = _sweep_fingerprint(config)
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    rows, unreadable = [], []

    def summarise():
        ok = sum(bool(r["success"]) for r in rows)
        modules: dict = {}
        for r in rows:
            if not r["success"]:
                modules[r["failure_module"]] = modules.get(r["failure_module"], 0) + 1
        return {
            "task": config.task,
            "demo_seed": int(config.demo_seed),
            "seeds": [int(s) for s in seeds],
            "ran": len(rows),
            "successes": ok,
            "failure_modules": modules,
            "rerun_unreadable": [str(p) for p in unreadable],
            "config": fingerprint,
            "rows": rows,
        }

    def stored_instance(path):
        if path is None or not path.is_file():
            return None
        try:
            stored = read_json(path)
        except ResultFileError as err:
            warnings.warn(f"transfer sweep: {err}; running this instance again", stacklevel=3)
            unreadable.append(path)
            return None
        if stored.get("sweep_config") != fingerprint:
            raise ValueError(
                f"{path} was made with another config than this sweep's; use another output_dir or remove it"
            )
        return stored

    def failed(seed, err, t0):  # a crash is a failure with a cause, never hidden
        return {
            "task": config.task,
            "seed": seed,
            "demo_seed": int(config.demo_seed),
            "success": False,
            "failure_module": failure_module_of(err),
            "failure": f"{type(err).__name__}: {err}",
            "traceback": "".join(traceback.format_exception(err)),
            "wall_time_s": time.perf_counter() - t0,
        }

    def run(chunk):  # the summaries of the instances of ``chunk``, run together
        t0 = time.perf_counter()
        configs = [dataclasses.replace(config, seed=seed) for seed in chunk]
        try:
            if len(chunk) == 1:
                outcomes = [pipeline.run_episode(configs[0])]
            else:
                from .. import batched

                outcomes = batched.run_batched_episodes(configs)
        except Exception as err:
            outcomes = [err] * len(chunk)
        return {
            seed: failed(seed, o, t0) if isinstance(o, BaseException) else o.summary for seed, o in zip(chunk, outcomes)
        }

    order = [int(seed) for seed in seeds]
    paths = {seed: out / f"instance-{seed}.json" if out is not None else None for seed in order}
    stored = {seed: stored_instance(paths[seed]) for seed in order}
    todo = [seed for seed in order if stored[seed] is None]
    chunks = {seed: todo[i - i % batch : i - i % batch + batch] for i, seed in enumerate(todo)}
    fresh: dict = {}
    for seed in order:
        summary = stored[seed]
        resumed = summary is not None
        if summary is None:
            if seed not in fresh:
                fresh.update(run(chunks[seed]))
                for s in chunks[seed]:
                    fresh[s]["sweep_config"] = fingerprint
                    if paths[s] is not None:
                        write_json_atomic(paths[s], fresh[s])
            summary = fresh[seed]
        success = bool(summary.get("success"))
        row = {
            "seed": seed,
            "success": success,
            "failure_module": None if success else summary.get("failure_module", "other"),
            "reason": summary.get("failure") or summary.get("success_reason"),
            "success_metrics": summary.get("success_metrics"),
            "final_c_pos_m": summary.get("final_c_pos_m"),
            "final_c_ori_deg": summary.get("final_c_ori_deg"),
            "gradient_health": summary.get("gradient_health"),
            "skipped_gradient_steps": summary.get("skipped_gradient_steps"),
            "transfer_method": summary.get("transfer_method"),
            "transfer_keypoint_error_mean_m": summary.get("transfer_keypoint_error_mean_m"),
            "tracking_keypoint_error_mean_m": summary.get("tracking_keypoint_error_mean_m"),
            "rigid_keypoint_error_final_m": summary.get("rigid_keypoint_error_final_m"),
            "physics_mismatch": summary.get("physics_mismatch"),
            "initial_deformation": (summary.get("initial_deformation") or {}).get("kind"),
            "wall_time_s": summary.get("wall_time_s"),
            "resumed": resumed,
        }
        rows.append(row)
        if out is not None:
            write_json_atomic(out / "summary.json", summarise())
        if progress is not None:
            progress(row, resumed)
    return summarise()
