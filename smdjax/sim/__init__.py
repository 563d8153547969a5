"""Simulation backends behind one protocol (:mod:`smdjax.sim.base`).

``get_backend("newton")`` (default, soft bodies, Warp) or ``get_backend("mjx")`` (pure JAX).
Backends are imported lazily so that importing :mod:`smdjax` never loads Warp or MuJoCo.
"""

from __future__ import annotations

import importlib

from .base import (
    Backend,
    BatchedBackend,
    BatchedRollout,
    BatchLayout,
    ClothSpec,
    RigidSpec,
    Rollout,
    SceneSpec,
    SimState,
    SimulationError,
)

_BACKENDS = {"newton": "smdjax.sim.newton", "mjx": "smdjax.sim.mjx"}


def available_backends() -> tuple[str, ...]:
    return tuple(sorted(_BACKENDS))


def get_backend(name: str, **options) -> Backend:
    """Instantiate a backend by name; ``options`` go to its constructor."""
    if name not in _BACKENDS:
        raise ValueError(f"unknown simulation backend {name!r}; choose one of {available_backends()}")
    module = importlib.import_module(_BACKENDS[name])
    return module.make_backend(**options)


__all__ = [
    "Backend",
    "BatchLayout",
    "BatchedBackend",
    "BatchedRollout",
    "ClothSpec",
    "RigidSpec",
    "Rollout",
    "SceneSpec",
    "SimState",
    "SimulationError",
    "available_backends",
    "get_backend",
]
