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
    "get_task",
    "register",
    "registered_tasks",
]


def build_instance(name: str, task_config: dict | None, seed: int, backend):
    """``task.build`` followed by the seeded random initial deformation of ``task_config``
    (see :mod:`smdjax.tasks.initial_state`): the instance an episode starts from."""
    from .initial_state import apply_initial_deformation

    return apply_initial_deformation(get_task(name).build(task_config, seed), backend, task_config)


def demonstration_sweep(name: str, seeds, backend, task_config: dict | None = None, progress=None) -> list[dict]:
    """Run the scripted demonstration of task ``name`` on each seed; one record per seed:
    ``{"seed", "success", "reason", "metrics", "initial_deformation"}`` (exceptions are recorded
    as failures with their message, never swallowed silently)."""
    task = get_task(name)
    rows = []
    for seed in seeds:
        try:
            inst = build_instance(name, task_config, int(seed), backend)
            report = task.demonstrate(inst, backend).success
            row = {"seed": int(seed), "success": bool(report.success), "reason": report.reason}
            row["metrics"] = report.metrics
            row["initial_deformation"] = inst.extras.get("initial_deformation")
        except Exception as err:  # recorded with its type: a crash is a failure with a cause
            row = {"seed": int(seed), "success": False, "reason": f"{type(err).__name__}: {err}"}
        rows.append(row)
        if progress is not None:
            progress(row)
    return rows
