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
    "get_task",
    "register",
    "registered_tasks",
]
