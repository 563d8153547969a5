"""Hanger family: two arms and a hook as capsules (rigid, kinematic).

Body frame: the hanger lies in its x-y plane with the neck (where arms meet the hook stem) at the
origin, the hook along +x, the arms sloping down to the tips at ``x = -drop``,
``y = -width/2`` (left) and ``y = +width/2`` (right); z is the thickness axis. "Left" is -y
everywhere in smdjax (shirt included).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .primitives import rigid_from_primitives, sample_uniform

# Ranges of the family (task config may override): [low, high] or a fixed value.
DEFAULT_RANGES = {
    "width": [0.30, 0.40],  # tip to tip [m]
    "drop": [0.04, 0.07],  # shoulder slope: tip below the neck along -x [m]
    "radius": [0.004, 0.007],  # arm and hook radius [m]
    "stem": [0.03, 0.045],  # straight part of the hook [m]
    "hook_radius": [0.018, 0.026],  # radius of the hook's curl [m]
    "bend": [0.0, 0.015],  # outward bow of each arm at its middle [m]
}
HOOK_SEGMENTS = 4
# Surface points within this distance of an arm's tip [m] form the "tip_*" regions.
TIP_REGION_RADIUS = 0.03


@dataclasses.dataclass(frozen=True)
class HangerParams:
    """Shape of one hanger (all [m]); see :data:`DEFAULT_RANGES`."""

    width: float = 0.36
    drop: float = 0.055
    radius: float = 0.005
    stem: float = 0.035
    hook_radius: float = 0.022
    bend: float = 0.008


def sample_hanger_params(rng: np.random.Generator, ranges: dict | None = None) -> HangerParams:
    """Draw a hanger from the family (``ranges`` overrides :data:`DEFAULT_RANGES` per key)."""
    r = {**DEFAULT_RANGES, **(ranges or {})}
    return HangerParams(**sample_uniform(rng, r, [f.name for f in dataclasses.fields(HangerParams)]))


def hanger_capsules(p: HangerParams) -> np.ndarray:
    """Capsules ``(C, 7)`` of the hanger: 2 per arm, the stem and the hook's curl."""
    r = p.radius
    caps = []
    for side in (-1.0, 1.0):
        neck = np.array([0.0, 0.0, 0.0])
        mid = np.array([-0.5 * p.drop - p.bend, side * 0.25 * p.width, 0.0])
        tip = np.array([-p.drop, side * 0.5 * p.width, 0.0])
        caps += [np.concatenate([neck, mid, [r]]), np.concatenate([mid, tip, [r]])]
    caps.append(np.array([0.0, 0.0, 0.0, p.stem, 0.0, 0.0, r]))
    # Curl: continues the stem upwards (+x), bends over towards +y and ends pointing back down.
    centre = np.array([p.stem, p.hook_radius, 0.0])
    angles = np.linspace(0.0, 1.25 * np.pi, HOOK_SEGMENTS + 1)
    pts = [centre + p.hook_radius * np.array([np.sin(a), -np.cos(a), 0.0]) for a in angles]
    for a, b in zip(pts[:-1], pts[1:]):
        caps.append(np.concatenate([a, b, [r]]))
    return np.asarray(caps)


def make_hanger(p: HangerParams, num_surface_points: int = 512, seed: int = 0):
    """The hanger as a :class:`~smdjax.sim.base.RigidSpec` (capsules, surface points, mesh)."""
    return rigid_from_primitives(hanger_capsules(p), np.zeros((0, 10)), num_surface_points, seed)


def hanger_regions(p: HangerParams, surface_points: np.ndarray) -> dict:
    """Named index sets of ``surface_points (N, 3)`` (body frame).

    ``grasp``: on the stem (the part a gripper holds), ordered by distance to the neck;
    ``hook``: above the stem; ``arm_left`` / ``arm_right``: arms (y < 0 / y > 0, below the neck);
    ``tip_left`` / ``tip_right``: within :data:`TIP_REGION_RADIUS` of a tip.
    """
    x, y = surface_points[:, 0], surface_points[:, 1]
    stem = np.flatnonzero((x >= 0.0) & (x <= p.stem) & (np.abs(y) <= p.radius + 1e-6))
    stem = stem[np.argsort(np.abs(x[stem] - 0.5 * p.stem))]
    hook = np.flatnonzero(x > p.stem)
    below = x < -p.radius
    regions = {
        "grasp": stem,
        "hook": hook,
        "arm_left": np.flatnonzero(below & (y < 0)),
        "arm_right": np.flatnonzero(below & (y > 0)),
    }
    for name, side in (("tip_left", -1.0), ("tip_right", 1.0)):
        tip = np.array([-p.drop, side * 0.5 * p.width, 0.0])
        regions[name] = np.flatnonzero(np.linalg.norm(surface_points - tip, axis=1) < TIP_REGION_RADIUS)
    return {k: v.astype(np.int32) for k, v in regions.items()}
