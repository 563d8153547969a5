"""The world/agent boundary as code: which side is running, and a guard on the world's truth.

The episode (:mod:`smdjax.pipeline`) alternates between the two sides of the boundary:

* the **world** (:mod:`smdjax.world`) owns the truth: the simulator state, the instance's meshes and
  particle ids, its drawn physical parameters, the success check;
* the **agent** (:mod:`smdjax.agent`) owns every decision and sees only percepts (observed clouds,
  camera poses, its robots' own poses and grasp states) and its demonstration record.

Every call into the agent runs inside :func:`agent_side`. Functions that read the truth are
decorated with :func:`world_only`; the world's truth lives in a :class:`Truth` container whose
attributes can be read only while a world method runs (:func:`world_side`). Both raise
:class:`TruthAccessError` otherwise, so an agent that reaches for the truth, directly or through a
task hook, fails loudly instead of silently planning from it. The guard costs one flag check per
access; it is always on.
"""

from __future__ import annotations

import contextlib
import functools
import threading

_state = threading.local()


class TruthAccessError(RuntimeError):
    """Agent-side code read the world's truth (see the module docstring)."""


def _depth(name: str) -> int:
    return getattr(_state, name, 0)


@contextlib.contextmanager
def _enter(name: str):
    setattr(_state, name, _depth(name) + 1)
    try:
        yield
    finally:
        setattr(_state, name, _depth(name) - 1)


def agent_side():
    """Context manager: the code inside runs as the agent (truth reads raise)."""
    return _enter("agent")


def world_side():
    """Context manager: the code inside runs as the world (truth reads are allowed, even when the
    world is called from an agent-side context, e.g. the agent's own simulator is not the world)."""
    return _enter("world")


def in_agent() -> bool:
    """True inside :func:`agent_side` and not inside a nested :func:`world_side`."""
    return _depth("agent") > 0 and _depth("world") == 0


def world_only(fn):
    """Decorator: ``fn`` reads the truth; calling it from agent-side code raises :class:`TruthAccessError`.
    The call itself runs on the world side (so it may read :class:`Truth` containers)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if in_agent():
            raise TruthAccessError(f"{fn.__qualname__} reads the world's truth and was called by the agent")
        with world_side():
            return fn(*args, **kwargs)

    return wrapper


class Truth:
    """A container of the world's truth: attributes are readable only on the world side.

    ``Truth(instance=..., scene=...)``; ``truth.instance`` inside a :func:`world_only` function or a
    :func:`world_side` block, :class:`TruthAccessError` anywhere else.
    """

    def __init__(self, **values):
        object.__setattr__(self, "_values", dict(values))

    def __getattr__(self, name):
        values = object.__getattribute__(self, "_values")
        if name not in values:
            raise AttributeError(name)
        if _depth("world") == 0:
            raise TruthAccessError(f"the world's truth ({name!r}) was read outside the world")
        return values[name]

    def __setattr__(self, name, value):
        if _depth("world") == 0:
            raise TruthAccessError(f"the world's truth ({name!r}) was written outside the world")
        object.__getattribute__(self, "_values")[name] = value
