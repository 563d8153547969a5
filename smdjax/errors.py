"""Errors that carry the module an episode failed in (the paper's error breakdown).

Every failure of an episode is recorded with one of :data:`FAILURE_MODULES`: the planner
(``plan``), the sparse correspondences (``sparse``), the dense model (``dense``), tracking the
rigid object (``rigid_tracking``), the optimiser (``optimization``), a rejected input (``config``)
or anything else (``other``). Code that knows which part failed raises :class:`EpisodeError`
(or a subclass); :func:`failure_module_of` reads the module back from any exception.
"""

from __future__ import annotations

FAILURE_MODULES = ("plan", "sparse", "dense", "rigid_tracking", "optimization", "config", "other")


class EpisodeError(RuntimeError):
    """An episode failed in ``failure_module`` (one of :data:`FAILURE_MODULES`) with ``message``."""

    def __init__(self, module: str, message: str):
        if module not in FAILURE_MODULES:
            raise ValueError(f"failure module must be one of {FAILURE_MODULES}, got {module!r}")
        super().__init__(message)
        self.failure_module = module
        self.message = message

    def __reduce__(self):  # picklable across processes (sweeps run episodes in workers)
        return (type(self), (self.failure_module, self.message))


class ConfigError(EpisodeError, ValueError):
    """A run option is out of its allowed range; raised before any simulation.

    Attributes:
      option: the option's dotted path as the user writes it (``"optim.steps"``).
      value: the rejected value.
      allowed: what is allowed, in words (``"an integer >= 1"``).
    """

    def __init__(self, option: str, value, allowed: str):
        self.option, self.value, self.allowed = option, value, allowed
        super().__init__("config", f"{option}={value!r} is not allowed: {option} must be {allowed}")

    def __reduce__(self):
        return (type(self), (self.option, self.value, self.allowed))


def failure_module_of(error: BaseException) -> str:
    """The failure module of ``error``: its ``failure_module`` attribute if it names one of
    :data:`FAILURE_MODULES`, else ``"other"``."""
    module = getattr(error, "failure_module", None)
    return module if module in FAILURE_MODULES else "other"
