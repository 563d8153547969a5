"""Training and evaluation data for the dense model: deformed objects seen as partial noisy clouds.

Objects come from the procedural families (``bag`` = :func:`smdjax.scenes.cloth.make_pocket`,
``shirt``, ``backpack``). Each object is deformed procedurally (:func:`deform`: smooth random
displacement fields, folds along random lines, rolls around a cylinder, lifts of a region with
drape, an opened mouth, random rigid rotations in 3D) and observed with depth cameras from random
directions by :func:`smdjax.observe.observe` (ray-cast, occluded, depth noise). Every observed point
carries its triangle and barycentric weights, from which its template coordinates (shared
family-wide parametrisation in ``[0, 1]^3``) and noise-free position are interpolated. Ground truth
follows: two points correspond when their template coordinates agree (same object in two
deformations: vertex identity; two objects of one family: the shared template), and the
family's ordered skeleton vertices give the cross-object pairs of L_CO.

Task families (:data:`TASK_FAMILIES`: the racket bag, the peanuts bag, the hanger task's shirt and
the book task's backpack) use the tasks' own objects (``task.build(config, seed)``), seen by the
task cameras with the task's rigid tool and loose particles in the way, in procedural task-like
states and, with ``sim_views``, in states simulated by the project's simulator
(:mod:`smdjax.dense.sim_states`). Every sample records the camera centres (``viewpoints``).

Splits (see :class:`DataConfig`):

* ``flat``: near-flat canonical states of the training objects seen from above (planar teacher);
* ``mild``: mildly deformed, roughly upright states of the training objects (distillation);
* ``train``: full 3D deformations in arbitrary poses of the training objects (fine-tuning);
* ``test_seen``: held-out deformations of the training objects;
* ``test_novel``: deformations of held-out objects of each family.

A dataset is cached on disk (default ``~/.cache/smdjax/dense/<key>``, override with
``SMDJAX_DENSE_CACHE`` or an explicit directory) as one ``.npz`` per split plus ``manifest.json``
(generator version, config, seed, counts, SHA-256 of every file). Loading checks all of it: a
stale or corrupt cache raises :class:`CacheError` or, with ``rebuild=True``, is regenerated;
it is never half-read. Writes go to a temporary folder renamed into place.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from smdjax import observe as obs_lib
from smdjax.geometry_np import voxel_representatives
from smdjax.scenes import backpack as backpack_lib
from smdjax.scenes import shirt as shirt_lib
from smdjax.scenes.cloth import ClothMesh, make_pocket
from smdjax.scoring import surface_positions, template_surface_points

GENERATOR_VERSION = "smdjax.dense.data/5"
SPLITS = ("flat", "mild", "train", "test_seen", "test_novel")
FAMILIES = ("bag", "shirt", "backpack")
# Families whose objects are a task's own deformable (``task.build(config, seed)``), with its rigid
# tool and loose particles as occluders; see :mod:`smdjax.dense.sim_states`.
TASK_FAMILIES = ("racket", "peanuts", "hanger", "book")
# First task seed of the held-out ("novel") objects of a task family (development seeds < 1000).
NOVEL_TASK_SEED = 900
# The task seed whose skeleton defines a task family's skeleton coordinates (the demonstration's).
REFERENCE_TASK_SEED = 0
# Padded length of the skeleton arrays (largest family skeleton: the bag's 2 x 8 x 5 = 80).
MAX_SKELETON = 80
# An observed point stands for a skeleton vertex when its noise-free position is this close [m].
SKELETON_VISIBLE_TOL = 0.02
# ... and its template coordinates this close (template units; layers differ by 1 in w).
SKELETON_TEMPLATE_TOL = 0.08
# Bag family sizes [m] (length from the closed end to the opening, width across).
BAG_RANGES = {"length": (0.55, 0.80), "width": (0.25, 0.38)}
# DataConfig.task_views: the cameras of task and simulated states.
TASK_VIEWS = ("default", "episode")


class CacheError(RuntimeError):
    """A dataset cache is missing, stale (other generator version or config) or corrupt."""


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """What to generate (hashable; part of the cache key).

    Attributes:
      families: shape families to draw objects from.
      train_objects: training ("seen") objects per family.
      novel_objects: held-out objects per family.
      flat_per_object, mild_per_object, train_per_object, test_per_object: observations per
        object in each split (``test_per_object`` for both test splits).
      num_points: points per cloud N (padded with mask False when fewer were seen).
      image_width, image_height: depth image size [pixels] of each camera.
      views: cameras fused per observation (1 or 2).
      depth_noise_std: depth noise [m].
      mesh_spacing: grid spacing of the shirt/backpack meshes [m] (bags: about the same).
      seed: master seed.
      train_level, test_level: deformation level of the ``train`` split and of the two test
        splits: ``"full"`` (free 3D deformations in arbitrary poses, random cameras) or ``"task"``
        (what the tasks produce: the object lying on the table, yawed within
        ``task_yaw_range_deg``, lifted at the opening, pushed, bulged by an inserted object,
        partly occluded, seen by the task cameras :func:`smdjax.observe.default_cameras`; see
        :func:`deform_task`).
      yaw_range_deg: half-range of the random rotation about z of the ``flat`` / ``mild`` states.
      task_yaw_range_deg: half-range of the yaw of ``task`` states.
      bag_puff_range: range of the rest gap between a bag's layers [m] (racket bag: 0.05).
      camera_jitter: task cameras moved by up to this much [m] per axis in the training splits
        (the test splits use the exact task cameras).
      occluder_prob: chance of a random box (a stand-in for the rigid object / gripper) between
        the cameras and a ``task`` state.
      sim_views: task families only: observations of every simulated state
        (:mod:`smdjax.dense.sim_states`, cached for the training seeds) added to the ``train``
        split (0: procedural states only), for the training seeds below ``sim_seeds``.
      sim_seeds: task seeds ``0..sim_seeds-1`` have simulated states (missing ones raise
        :class:`CacheError` naming the command that simulates them).
      task_views: the cameras of ``task`` states and simulated states: ``"default"`` (the two
        default views) or ``"episode"`` (those of an episode of the family's task, the default views
        plus the task's own: :func:`smdjax.pipeline.task_cameras`, what the agent sees).
      voxel: edge [m] of a voxel filter of every observed cloud before the ``num_points`` subsample
        (one point per occupied voxel, the one nearest its centroid:
        :func:`smdjax.geometry_np.voxel_representatives`; 0: none).
    """

    families: tuple[str, ...] = FAMILIES
    train_objects: int = 6
    novel_objects: int = 2
    flat_per_object: int = 12
    mild_per_object: int = 12
    train_per_object: int = 40
    test_per_object: int = 4
    num_points: int = 1024
    image_width: int = 64
    image_height: int = 64
    views: int = 2
    depth_noise_std: float = 0.002
    mesh_spacing: float = 0.035
    seed: int = 0
    train_level: str = "full"
    test_level: str = "full"
    yaw_range_deg: float = 180.0
    task_yaw_range_deg: float = 15.0
    bag_puff_range: tuple[float, float] = (0.004, 0.004)
    camera_jitter: float = 0.05
    occluder_prob: float = 0.5
    sim_views: int = 0
    sim_seeds: int = 3
    task_views: str = "default"
    voxel: float = 0.0

    def __post_init__(self):
        if self.task_views not in TASK_VIEWS:
            raise ValueError(f"data.task_views must be one of {TASK_VIEWS}, got {self.task_views!r}")
        if not self.voxel >= 0:
            raise ValueError(f"data.voxel must be >= 0 [m] (0: no voxel filter), got {self.voxel!r}")

    @functools.cache  # noqa: B019 - a frozen, hashable config; asked once per sample
    def viewpoint_rows(self) -> int:
        """Rows of every sample's ``viewpoints``: the most cameras any of its observations uses."""
        rows = self.views
        if self.task_views == "episode":
            tasks = [f for f in self.families if f in TASK_FAMILIES]
            rows = max([rows, *(len(task_cameras(None, 0.0, f, "episode")) for f in tasks)])
        return max(rows, len(obs_lib.default_cameras()))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DataConfig:
        d = dict(d)
        if "families" in d:
            d["families"] = tuple(d["families"])
        if "bag_puff_range" in d:
            d["bag_puff_range"] = tuple(float(x) for x in d["bag_puff_range"])
        return cls(**d)

    def key(self) -> str:
        blob = json.dumps({"version": GENERATOR_VERSION, **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


# --------------------------------------------------------------------------------------------
# Objects
# --------------------------------------------------------------------------------------------
def make_object(
    family: str, rng: np.random.Generator, spacing: float = 0.035, bag_puff: tuple[float, float] = (0.004, 0.004)
) -> ClothMesh:
    """Draw one object of ``family`` with random size parameters (canonical flat pose).

    Bags get a rest gap between their layers drawn from ``bag_puff`` [m] (a padded racket bag
    keeps its top layer ~5 cm up).
    """
    if family == "bag":
        length = rng.uniform(*BAG_RANGES["length"])
        width = rng.uniform(*BAG_RANGES["width"])
        gap = float(rng.uniform(*bag_puff)) if bag_puff[1] > bag_puff[0] else float(bag_puff[0])
        return make_pocket(
            length, width, max(2, round(length / spacing)), max(2, round(width / spacing)), layer_gap=gap
        )
    if family == "shirt":
        return shirt_lib.make_shirt(shirt_lib.sample_shirt_params(rng), spacing=spacing)
    if family == "backpack":
        return backpack_lib.make_backpack(backpack_lib.sample_backpack_params(rng), spacing=spacing)
    raise ValueError(f"unknown family {family!r}; known: {FAMILIES}")


# --------------------------------------------------------------------------------------------
# Procedural deformations (numpy, vertices (V, 3) [m] -> (V, 3) [m])
# --------------------------------------------------------------------------------------------
def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation matrix ``(3, 3)`` (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))[None, :]
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` of ``angle`` [rad] about unit ``axis (3,)`` (Rodrigues)."""
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def smooth_displacement(v: np.ndarray, rng: np.random.Generator, amplitude: float, waves: int = 4):
    """Add a smooth random field ``sum_k a_k sin(w_k . x + phi_k)``; ``amplitude`` [m] per wave."""
    size = np.ptp(v, axis=0).max()
    out = v.copy()
    for _ in range(waves):
        freq = rng.normal(size=3) * (2 * np.pi / size) * rng.uniform(0.5, 1.5)
        amp = rng.normal(size=3) * amplitude
        out += amp[None, :] * np.sin(v @ freq + rng.uniform(0, 2 * np.pi))[:, None]
    return out


def fold(v: np.ndarray, rng: np.random.Generator, max_angle: float = np.pi * 0.95) -> np.ndarray:
    """Fold along a random line through the object (in its current mean plane), smooth hinge."""
    centre = v.mean(axis=0)
    size = np.ptp(v, axis=0).max()
    theta = rng.uniform(0, np.pi)
    direction = np.array([np.cos(theta), np.sin(theta), 0.0])
    normal = np.array([-np.sin(theta), np.cos(theta), 0.0])
    point = centre + normal * rng.uniform(-0.3, 0.3) * size
    s = (v - point) @ normal
    angle = rng.uniform(0.3, 1.0) * max_angle * rng.choice([-1.0, 1.0])
    band = 0.04 * size
    phi = angle * np.clip(s / band, 0.0, 1.0)  # 0 on one side, full angle past the hinge band
    axis_point = point + np.array([0.0, 0.0, 0.01 * np.sign(angle)])
    out = v.copy()
    for i in np.flatnonzero(s > 0):
        r = rotation_about(direction, phi[i])
        out[i] = axis_point + r @ (v[i] - axis_point)
    return out


def roll(v: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Bend the object around a cylinder whose axis lies in the XY plane (curvature 1/R)."""
    size = np.ptp(v, axis=0).max()
    theta = rng.uniform(0, np.pi)
    along = np.array([np.cos(theta), np.sin(theta), 0.0])
    across = np.array([-np.sin(theta), np.cos(theta), 0.0])
    radius = size * rng.uniform(0.25, 1.0)
    c = v.mean(axis=0)
    a = (v - c) @ across
    z = v[:, 2] - c[2]
    ang = a / radius * rng.choice([-1.0, 1.0])
    r = radius + z
    new_a = r * np.sin(ang)
    new_z = radius - r * np.cos(ang)
    return c + ((v - c) @ along)[:, None] * along + new_a[:, None] * across + new_z[:, None] * np.array([0, 0, 1.0])


def lift(v: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Lift a random vertex and let the cloth around it drape (Gaussian falloff, inward pull)."""
    size = np.ptp(v, axis=0).max()
    g = v[rng.integers(v.shape[0])]
    d = np.linalg.norm(v - g, axis=1)
    sigma = size * rng.uniform(0.2, 0.5)
    w = np.exp(-((d / sigma) ** 2))
    height = size * rng.uniform(0.1, 0.5)
    out = v.copy()
    out[:, 2] += height * w
    out[:, :2] += (g[:2] - v[:, :2]) * (0.3 * w * (1 - w))[:, None]
    return out


def open_mouth(v: np.ndarray, mesh: ClothMesh, rng: np.random.Generator) -> np.ndarray:
    """Lift the upper layer near the opening (``template u`` close to 1, ``w`` = 1)."""
    u, w = mesh.template[:, 0], mesh.template[:, 2]
    size = np.ptp(mesh.vertices, axis=0).max()
    gap = size * rng.uniform(0.05, 0.25)
    bump = np.sin(np.pi * np.clip(mesh.template[:, 1], 0, 1))
    out = v.copy()
    out[:, 2] += gap * (w > 0.5) * np.clip(u, 0, 1) ** 3 * bump
    return out


def deform(mesh: ClothMesh, rng: np.random.Generator, level: str, yaw_range_deg: float = 180.0) -> np.ndarray:
    """A random deformed state ``(V, 3)`` [m] of ``mesh`` (object centred at the origin).

    ``level``: ``"flat"`` (near-flat canonical state, random rotation about z within
    ``yaw_range_deg``), ``"mild"`` (small folds and bumps, tilt below ~25 deg), ``"full"``
    (composition of folds, rolls, lifts, smooth fields and an opened mouth, then a uniformly random
    3D rotation in 80% of the cases) or ``"task"`` (:func:`deform_task`, in the object's own frame,
    not centred).
    """
    v = mesh.vertices - mesh.vertices.mean(axis=0)
    size = np.ptp(v, axis=0).max()
    if level == "flat":
        v = smooth_displacement(v, rng, 0.004 * size, waves=3)
        return v @ rotation_about(np.array([0, 0, 1.0]), _yaw(rng, yaw_range_deg)).T
    if level == "mild":
        if rng.random() < 0.5:
            v = open_mouth(v, mesh, rng)
        if rng.random() < 0.3:
            v = lift(v, rng)
        v = smooth_displacement(v, rng, 0.02 * size, waves=4)
        tilt = rotation_about(np.append(rng.normal(size=2), 0.0), rng.uniform(0, 0.4))
        return v @ (tilt @ rotation_about(np.array([0, 0, 1.0]), _yaw(rng, yaw_range_deg))).T
    if level == "task":
        return deform_task(mesh, rng)
    if level != "full":
        raise ValueError(f"unknown deformation level {level!r}")
    if rng.random() < 0.5:
        v = open_mouth(v, mesh, rng)
    for _ in range(rng.integers(0, 3)):
        v = fold(v, rng)
    if rng.random() < 0.4:
        v = roll(v, rng)
    if rng.random() < 0.5:
        v = lift(v, rng)
    v = smooth_displacement(v, rng, rng.uniform(0.01, 0.05) * size, waves=5)
    v = v - v.mean(axis=0)
    if rng.random() < 0.8:
        return v @ random_rotation(rng).T
    return v @ rotation_about(np.array([0, 0, 1.0]), rng.uniform(0, 2 * np.pi)).T


def _yaw(rng: np.random.Generator, half_range_deg: float) -> float:
    return float(rng.uniform(-1.0, 1.0) * np.deg2rad(half_range_deg))


def _top_layer(mesh: ClothMesh) -> np.ndarray:
    """``(V,)`` weight of the upper layer (template ``w`` = 1; stitched seams count half)."""
    return np.clip(mesh.template[:, 2], 0.0, 1.0)


def deform_task(mesh: ClothMesh, rng: np.random.Generator) -> np.ndarray:
    """A state the tasks produce, ``(V, 3)`` [m] in the object's own frame (lying on the table).

    The object lies as built (closed end at x = 0, opening towards +x, bottom layer at z = 0).
    Composed at random, each with the given probability:

    * lift of the opening (0.7): a grasp point on the upper layer near the opening (template
      ``u`` > 0.8) raised by 0-18 cm with a Gaussian drape (sigma 10-35% of the object size) and
      a pull of the lifted cloth towards the grasp point (robot A in racket / peanuts / book);
    * bulge (0.4): the upper layer raised by 1-6 cm along a band from the opening inwards, as an
      inserted racket / book / scoop does;
    * push (0.4): a horizontal displacement of 2-8 cm with Gaussian falloff from a contact point,
      cloth heaped up in front of it (a rigid object pushing the cloth);
    * corner fold (0.15): a corner folded over by up to 120 deg;
    * always: smooth bumps of 0.5-1.5% of the object size, then the whole object is kept on the
      table (lowest point at z = 0).
    """
    v = mesh.vertices.astype(np.float64).copy()
    rest = mesh.vertices
    size = np.ptp(rest, axis=0).max()
    top = _top_layer(mesh)
    u = mesh.template[:, 0]
    if rng.random() < 0.4:  # bulge of the upper layer (inserted object)
        depth = rng.uniform(0.3, 1.0)
        lateral = rng.uniform(-0.25, 0.25)
        band = np.exp(-(((mesh.template[:, 1] - 0.5 - lateral) / rng.uniform(0.15, 0.35)) ** 2))
        along = np.clip((u - (1.0 - depth)) / 0.15, 0.0, 1.0)
        v[:, 2] += rng.uniform(0.01, 0.06) * top * band * along
    if rng.random() < 0.15:  # corner fold
        corner = rest[np.argmax(rest[:, :2] @ rng.normal(size=2))]
        d = rng.normal(size=2)
        d = d / np.linalg.norm(d)
        direction = np.array([-d[1], d[0], 0.0])
        normal = np.array([d[0], d[1], 0.0])
        point = corner - normal * np.abs((corner - rest.mean(0)) @ normal) * rng.uniform(0.2, 0.5)
        s = (v - point) @ normal * np.sign((corner - point) @ normal)
        phi = rng.uniform(0.5, 2.1) * np.clip(s / (0.04 * size), 0.0, 1.0)
        for i in np.flatnonzero(s > 0):
            r = rotation_about(direction * np.sign((corner - point) @ normal), phi[i])
            v[i] = point + r @ (v[i] - point)
    if rng.random() < 0.4:  # push
        c = rest[rng.integers(rest.shape[0])]
        ang = rng.uniform(0, 2 * np.pi)
        direction = np.array([np.cos(ang), np.sin(ang), 0.0])
        w = np.exp(-((np.linalg.norm(rest[:, :2] - c[:2], axis=1) / (size * rng.uniform(0.15, 0.4))) ** 2))
        amount = rng.uniform(0.02, 0.08)
        v += amount * w[:, None] * direction
        ahead = np.clip(((rest - c) @ direction) / (0.2 * size), 0.0, 1.0)
        v[:, 2] += amount * 0.6 * w * ahead * np.abs(np.sin((rest - c) @ direction / (0.06 * size)))
    if rng.random() < 0.7:  # lift at the opening
        cand = np.flatnonzero((u > 0.8) & (top > 0.5))
        cand = cand if cand.size else np.arange(rest.shape[0])
        g = rest[cand[rng.integers(cand.size)]]
        d = np.linalg.norm(rest - g, axis=1)
        sigma = size * rng.uniform(0.1, 0.35)
        w = np.exp(-((d / sigma) ** 2)) * np.where(top > 0.5, 1.0, rng.uniform(0.0, 0.5))
        height = rng.uniform(0.0, 0.18)
        v[:, 2] += height * w
        v[:, :2] += (g[:2] - rest[:, :2]) * (0.3 * w * (1 - w))[:, None] * min(1.0, height / 0.06)
    v = smooth_displacement(v, rng, rng.uniform(0.005, 0.015) * size, waves=4)
    v[:, 2] -= v[:, 2].min()
    return v


def task_placement(rng: np.random.Generator, yaw_range_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotation ``(3, 3)`` about z and offset ``(3,)`` [m] of an object's frame on the task table.

    The tasks put the object's closed end at x in [-0.48, 0.03] (peanuts -0.45, racket / book /
    hanger 0) with +-3 cm jitter and a yaw of +-8 deg; we draw x in [-0.5, 0.05], y in
    [-0.05, 0.05] and the yaw within ``yaw_range_deg``.
    """
    rot = rotation_about(np.array([0, 0, 1.0]), _yaw(rng, yaw_range_deg))
    offset = np.array([rng.uniform(-0.5, 0.05), rng.uniform(-0.05, 0.05), 0.0])
    return rot, offset


def task_cameras(rng: np.random.Generator | None, jitter: float, family: str | None = None,
                 views: str = "default") -> list:  # fmt: skip
    """The task cameras, positions jittered by ``jitter`` [m]: :func:`smdjax.observe.default_cameras`,
    or with ``views="episode"`` and a task ``family`` those of an episode of that task
    (:func:`smdjax.pipeline.task_cameras`)."""
    if views == "episode" and family in TASK_FAMILIES:
        from smdjax.pipeline import task_cameras as episode_cameras

        cams = list(episode_cameras(family))
    else:
        cams = list(obs_lib.default_cameras())
    if rng is None or jitter <= 0:
        return cams
    return [
        dataclasses.replace(c, position=tuple(np.asarray(c.position) + rng.uniform(-jitter, jitter, 3))) for c in cams
    ]


def random_occluder(vertices: np.ndarray, rng: np.random.Generator):
    """A box mesh (a stand-in for the rigid object or a gripper) hovering above the object."""
    lo, hi = vertices.min(0), vertices.max(0)
    centre = np.array([rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1]), hi[2] + rng.uniform(0.02, 0.2)])
    half = rng.uniform([0.01, 0.01, 0.005], [0.12, 0.06, 0.03])
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    rot = rotation_about(np.array([0, 0, 1.0]), rng.uniform(0, np.pi))
    verts = centre + (corners * half) @ rot.T
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    )  # fmt: skip
    return obs_lib.SceneMesh(verts, faces, obs_lib.RIGID_ID, "occluder")


# --------------------------------------------------------------------------------------------
# Observation
# --------------------------------------------------------------------------------------------
def random_cameras(vertices: np.ndarray, rng, config: DataConfig, top_down: bool) -> list:
    """Cameras looking at the object's centre from random directions (upper hemisphere if ``top_down``)."""
    centre = 0.5 * (vertices.min(0) + vertices.max(0))
    radius = np.linalg.norm(vertices - centre, axis=1).max()
    fov = 50.0
    dist = 1.15 * radius / np.sin(np.deg2rad(0.5 * fov))
    cams = []
    for k in range(config.views):
        if top_down:
            d = np.array([*(rng.normal(size=2) * 0.25), 1.0])
        else:
            d = rng.normal(size=3)
        d = d / np.linalg.norm(d)
        up = np.cross(d, rng.normal(size=3))
        up = up / np.linalg.norm(up)
        cams.append(
            obs_lib.Camera.from_fov(
                f"v{k}",
                centre + dist * d,
                centre,
                config.image_width,
                config.image_height,
                fov,
                up=tuple(up),
                near=0.01,
                far=10.0,
                depth_noise_std=config.depth_noise_std,
            )
        )
    return cams


def observe_state(
    mesh: ClothMesh,
    vertices: np.ndarray,
    rng,
    config: DataConfig,
    top_down: bool,
    cameras: list | None = None,
    occluders: tuple = (),
) -> dict:
    """Observe ``mesh`` at ``vertices (V, 3)`` and label every point.

    ``cameras``: the views (default: :func:`random_cameras`); ``occluders``: extra
    :class:`smdjax.observe.SceneMesh` objects that hide parts of the object (only the object's
    own points are kept).

    Returns a dict of one sample: ``points (N, 3) [m]``, ``mask (N,)``, ``template (N, 3)``,
    ``true_points (N, 3) [m]`` (noise-free), ``layer_offset (N, 3) [m]`` (from each point to the
    other layer's surface at its ``(u, v)``: :func:`other_layer_offsets`), ``skeleton_index (MAX_SKELETON,)``,
    ``skeleton_valid (MAX_SKELETON,)``, ``diag () [m]`` (bounding-box diagonal of the deformed mesh).
    """
    scene = [obs_lib.SceneMesh(vertices, mesh.faces, obs_lib.DEFORMABLE_ID, mesh.family), *occluders]
    if cameras is None:
        cameras = random_cameras(vertices, rng, config, top_down)
    ob = obs_lib.observe(cameras, scene, rng)
    ob = ob.select(ob.mesh_index == 0)
    if config.voxel > 0:
        keep = np.zeros(ob.num_points, bool)
        keep[voxel_representatives(ob.points, config.voxel)] = True
        ob = ob.select(keep)
    n = config.num_points
    count = ob.num_points
    idx = rng.permutation(count)[:n]
    faces, tri, bary = mesh.faces, ob.triangle_id[idx], ob.barycentric[idx]
    out = {
        "points": np.zeros((n, 3), np.float32),
        "mask": np.zeros((n,), bool),
        "template": np.zeros((n, 3), np.float32),
        "true_points": np.zeros((n, 3), np.float32),
        "layer_offset": np.zeros((n, 3), np.float32),
    }
    m = idx.size
    out["points"][:m] = ob.points[idx]
    out["mask"][:m] = True
    out["template"][:m] = obs_lib.interpolate_vertex_attribute(faces, tri, bary, mesh.template)
    out["true_points"][:m] = obs_lib.interpolate_vertex_attribute(faces, tri, bary, vertices)
    offsets = other_layer_offsets(mesh, vertices)
    out["layer_offset"][:m] = obs_lib.interpolate_vertex_attribute(faces, tri, bary, offsets)
    skel = np.zeros(MAX_SKELETON, np.int32)
    valid = np.zeros(MAX_SKELETON, bool)
    if m:
        # Nearest in template space to the family's skeleton coordinates (keeps the two layers
        # apart and the k-th point the same point on every object), then checked in metres.
        coords, tris, barys = _skeleton_surface(mesh)
        s = coords.shape[0]
        dt = np.linalg.norm(coords[:, None, :] - out["template"][None, :m, :], axis=-1)
        nearest = np.argmin(dt, axis=1)
        dx = np.linalg.norm(surface_positions(vertices, faces, tris, barys) - out["true_points"][nearest], axis=-1)
        skel[:s] = nearest
        valid[:s] = (dx < SKELETON_VISIBLE_TOL) & (dt[np.arange(s), nearest] < SKELETON_TEMPLATE_TOL)
    out["skeleton_index"] = skel
    out["skeleton_valid"] = valid
    out["diag"] = np.float32(np.linalg.norm(np.ptp(vertices, axis=0)))
    centres = np.asarray([c.position for c in cameras], np.float32)
    rows = config.viewpoint_rows()
    # a fixed row count stacks samples of families with different camera counts; the repeated last
    # centre counts twice in the mean view direction of a normal-feature network
    out["viewpoints"] = np.concatenate([centres, np.repeat(centres[-1:], max(rows - len(cameras), 0), 0)])
    return out


_SKELETON_SURFACE: dict[int, tuple] = {}
_OTHER_LAYER: dict[int, tuple] = {}


def other_layer_points(mesh: ClothMesh) -> tuple[np.ndarray, np.ndarray]:
    """``(triangle (V,), barycentric (V, 3))``: for each vertex, the surface point of the other layer
    at its template ``(u, v)`` (template ``w`` -> ``1 - w``; the two layers need not share vertices).
    Looked up once per mesh."""
    hit = _OTHER_LAYER.get(id(mesh))
    if hit is None or hit[0] is not mesh:
        if len(_OTHER_LAYER) > 512:
            _OTHER_LAYER.clear()
        t = np.asarray(mesh.template, np.float64)
        wanted = np.concatenate([t[:, :2], 1.0 - t[:, 2:3]], axis=1)
        tris, barys = template_surface_points(mesh.template, mesh.faces, wanted, wanted[:, 2])
        hit = _OTHER_LAYER[id(mesh)] = (mesh, tris, barys)
    return hit[1], hit[2]


def other_layer_offsets(mesh: ClothMesh, vertices: np.ndarray) -> np.ndarray:
    """``(V, 3)`` [m]: from each vertex at ``vertices (V, 3)`` [m] to its other-layer surface
    point (:func:`other_layer_points`): where the layer a camera does not see lies under the one it sees,
    the label of the dense model's layer-offset head (:class:`~smdjax.dense.network.NetworkConfig`
    ``layer_offset``)."""
    v = np.asarray(vertices, np.float64)
    tris, barys = other_layer_points(mesh)
    return (surface_positions(v, mesh.faces, tris, barys) - v).astype(np.float32)


def other_layer_offsets_at(mesh: ClothMesh, vertices: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(M, 3)`` [m]: the true layer offset (:func:`other_layer_offsets`) at ``points (M, 3)`` [m]
    observed on ``mesh`` at ``vertices (V, 3)`` [m], interpolated at each point's nearest surface
    point: the head's label for a cloud whose triangles are not known (a privileged diagnosis,
    ``experiments/dense_match_oracle.py``)."""
    from smdjax.scoring import closest_surface_points

    v = np.asarray(vertices, np.float64)
    tri, bary, _ = closest_surface_points(v, mesh.faces, points)
    return obs_lib.interpolate_vertex_attribute(mesh.faces, tri, bary, other_layer_offsets(mesh, v)).astype(np.float32)


def _skeleton_surface(mesh: ClothMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(coords (S, 3), triangle (S,), barycentric (S, 3))``: the family skeleton coordinates of
    ``mesh`` and the surface points carrying them, looked up once per mesh (the lookup costs about
    as much as observing a sample, and every sample of an object repeats it)."""
    hit = _SKELETON_SURFACE.get(id(mesh))
    if hit is None or hit[0] is not mesh:
        if len(_SKELETON_SURFACE) > 512:
            _SKELETON_SURFACE.clear()
        coords = mesh.skeleton_coordinates()[:MAX_SKELETON]
        tris, barys = template_surface_points(mesh.template, mesh.faces, coords, coords[:, 2])
        hit = _SKELETON_SURFACE[id(mesh)] = (mesh, coords, tris, barys)
    return hit[1], hit[2], hit[3]


# --------------------------------------------------------------------------------------------
# Dataset generation and cache
# --------------------------------------------------------------------------------------------
def task_object(task: str, seed: int):
    """``(ClothMesh, instance)`` of a task's deformable at rest (world frame) and its instance."""
    from smdjax.tasks import get_task

    inst = get_task(task).build({}, int(seed))
    cloth = inst.scene.cloth
    mesh = ClothMesh(
        vertices=np.asarray(cloth.vertices, np.float64),
        faces=np.asarray(cloth.faces, np.int32),
        template=np.asarray(inst.deformable_template, np.float64),
        skeleton=np.asarray(inst.deformable_skeleton, np.int32),
        regions=dict(inst.regions),
        family=task,
        skeleton_template=reference_skeleton_coordinates(task),
    )
    return mesh, inst


@functools.cache
def reference_skeleton_coordinates(task: str) -> np.ndarray:
    """``(S, 3)`` a task family's skeleton in template coordinates: those of task seed
    :data:`REFERENCE_TASK_SEED`'s skeleton vertices (the evaluation's demonstration object), so the
    k-th skeleton point of every object of the family is the same point whatever its mesh resolution."""
    from smdjax.tasks import get_task

    inst = get_task(task).build({}, REFERENCE_TASK_SEED)
    coords = np.asarray(inst.deformable_template, np.float64)[np.asarray(inst.deformable_skeleton)]
    coords.setflags(write=False)
    return coords


def _object_list(config: DataConfig):
    """``[(family_index, object_index_in_family, is_novel, mesh, instance or None)]`` for every object.

    Task families use task seeds ``0..train_objects-1`` (training) and ``NOVEL_TASK_SEED + k``
    (held out); the others draw random sizes from the family generator.
    """
    objects = []
    for fi, family in enumerate(config.families):
        rng = np.random.default_rng([config.seed, 1000 + fi])
        for k in range(config.train_objects + config.novel_objects):
            novel = k >= config.train_objects
            if family in TASK_FAMILIES:
                seed = NOVEL_TASK_SEED + k - config.train_objects if novel else k
                mesh, inst = task_object(family, seed)
                objects.append((fi, k, novel, mesh, inst))
            else:
                mesh = make_object(family, rng, config.mesh_spacing, config.bag_puff_range)
                objects.append((fi, k, novel, mesh, None))
    return objects


def _split_plan(config: DataConfig, split: str):
    level = {"flat": "flat", "mild": "mild", "train": config.train_level}.get(split, config.test_level)
    per = {
        "flat": config.flat_per_object,
        "mild": config.mild_per_object,
        "train": config.train_per_object,
        "test_seen": config.test_per_object,
        "test_novel": config.test_per_object,
    }[split]
    return level, per, split == "test_novel"


def sample_state(mesh: ClothMesh, rng: np.random.Generator, config: DataConfig, level: str, test: bool) -> dict:
    """Deform ``mesh`` at ``level`` and observe it (one sample of :func:`observe_state`).

    ``task`` states are placed on the task table (:func:`task_placement`), partly hidden by a
    random box with probability ``config.occluder_prob`` and seen by the task cameras (jittered
    unless ``test``); the other levels are centred and seen by :func:`random_cameras`.
    """
    if level != "task":
        verts = deform(mesh, rng, level, config.yaw_range_deg)
        return observe_state(mesh, verts, rng, config, top_down=level == "flat")
    rot, offset = task_placement(rng, config.task_yaw_range_deg)
    verts = deform_task(mesh, rng) @ rot.T + offset
    occluders = (random_occluder(verts, rng),) if rng.random() < config.occluder_prob else ()
    cams = task_cameras(None if test else rng, config.camera_jitter, mesh.family, config.task_views)
    return observe_state(mesh, verts, rng, config, top_down=False, cameras=cams, occluders=occluders)


def _scene_occluders(instance, particle_q: np.ndarray, rigid_pose: np.ndarray) -> tuple:
    """The rigid tool and the loose particles of a task scene as occluders (all but the cloth)."""
    meshes = obs_lib.scene_meshes(instance.scene, particle_q, rigid_pose)
    return tuple(m for m in meshes if m.object_id != obs_lib.DEFORMABLE_ID)


def sample_task_state(mesh, instance, rng, config: DataConfig, level: str, test: bool) -> dict:
    """A state of a task's own object (:func:`deform_task` on its rest shape in the task's placement,
    a yaw of up to ``task_yaw_range_deg`` / 2 about its centre) seen by the task cameras, hidden
    in part by the task's rigid tool and loose particles (and a random box)."""
    if level != "task":
        return sample_state(mesh, rng, config, level, test)
    rest = mesh.vertices
    centre = rest.mean(0) * np.array([1.0, 1.0, 0.0])
    local = dataclasses.replace(mesh, vertices=rest - centre)
    rot = rotation_about(np.array([0, 0, 1.0]), _yaw(rng, 0.5 * config.task_yaw_range_deg))
    verts = deform_task(local, rng) @ rot.T + centre + np.append(rng.uniform(-0.03, 0.03, 2), 0.0)
    q = instance.scene.initial_positions().astype(np.float64)
    q[: verts.shape[0]] = verts
    return observe_sim_state(mesh, instance, q, np.asarray(instance.rigid_initial_pose), rng, config, test)


def observe_sim_state(mesh, instance, particle_q, rigid_pose, rng, config: DataConfig, test: bool) -> dict:
    """Observe a task scene at ``particle_q (P, 3)`` [m] / ``rigid_pose (7,)``: the cloth's points,
    labelled as in :func:`observe_state`, with the rigid tool, loose particles and (with probability
    ``occluder_prob`` / 2) a random box in the way; ``viewpoints (2, 3)`` are the camera centres."""
    verts = np.asarray(particle_q, np.float64)[: mesh.num_vertices]
    occluders = _scene_occluders(instance, particle_q, rigid_pose)
    if rng.random() < 0.5 * config.occluder_prob:
        occluders = (*occluders, random_occluder(verts, rng))
    cams = task_cameras(None if test else rng, config.camera_jitter, mesh.family, config.task_views)
    return observe_state(mesh, verts, rng, config, top_down=False, cameras=cams, occluders=occluders)


def _sim_state_count(config: DataConfig, family: str, seed: int) -> int:
    from smdjax.dense import sim_states

    path = sim_states.state_file(sim_states.default_cache_dir(), sim_states.SimStatesConfig(), family, seed)
    if seed >= config.sim_seeds:
        return 0
    if not path.is_file():
        raise CacheError(
            f"dense data: sim_views={config.sim_views} needs the simulated states of {family} seed {seed} "
            f"({path}); run: python -m smdjax.dense.sim_states --tasks {family} --seeds 0 {config.sim_seeds}"
        )
    return int(np.load(path)["q"].shape[0])


def _generate_one(args) -> dict:
    config, split, gid, j = args
    level, per, _ = _split_plan(config, split)
    fi, k, _, mesh, inst = _object_list_cached(config)[gid]
    rng = np.random.default_rng([config.seed, SPLITS.index(split), gid, j])
    test = split.startswith("test")
    if inst is None:
        s = sample_state(mesh, rng, config, level, test)
    elif j < per:
        s = sample_task_state(mesh, inst, rng, config, level, test)
    else:
        from smdjax.dense import sim_states

        path = sim_states.state_file(sim_states.default_cache_dir(), sim_states.SimStatesConfig(), mesh.family, k)
        states = sim_states.load_states(path)
        i = (j - per) // max(config.sim_views, 1)
        s = observe_sim_state(mesh, inst, states["q"][i], states["rigid_pose"][i], rng, config, test)
    s.update(object_id=np.int32(gid), family_id=np.int32(fi), deformation_id=np.int32(j))
    return s


_OBJECTS: dict = {}


def _object_list_cached(config: DataConfig):
    key = config.key()
    if key not in _OBJECTS:
        _OBJECTS.clear()
        _OBJECTS[key] = _object_list(config)
    return _OBJECTS[key]


def default_workers() -> int:
    """``$SMDJAX_DENSE_WORKERS`` (default 1): processes generating samples in parallel."""
    return max(1, int(os.environ.get("SMDJAX_DENSE_WORKERS", "1")))


def generate_split(config: DataConfig, split: str, progress: bool = True, workers: int | None = None) -> dict:
    """Generate one split: a dict of stacked arrays (leading axis = sample).

    Keys: those of :func:`observe_state` plus ``object_id`` (global object index),
    ``family_id`` and ``deformation_id``. Deterministic for ``(config, split)`` whatever the
    number of ``workers`` (every sample has its own seed).
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; known: {SPLITS}")
    _, per, novel = _split_plan(config, split)
    object_list = _object_list_cached(config)
    objects = [i for i, o in enumerate(object_list) if o[2] == novel]
    jobs = []
    for gid in objects:
        extra = 0
        if split == "train" and config.sim_views > 0 and object_list[gid][4] is not None:
            extra = config.sim_views * _sim_state_count(config, object_list[gid][3].family, object_list[gid][1])
        jobs += [(config, split, gid, j) for j in range(per + extra)]
    workers = default_workers() if workers is None else workers
    bar = dict(total=len(jobs), desc=f"dense data {split}", disable=not progress, leave=False)
    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            samples = list(tqdm(pool.imap(_generate_one, jobs, chunksize=8), **bar))
    else:
        samples = [_generate_one(job) for job in tqdm(jobs, **bar)]
    return {key: np.stack([s[key] for s in samples]) for key in samples[0]}


def default_cache_root() -> Path:
    """``$SMDJAX_DENSE_CACHE`` or ``~/.cache/smdjax/dense``."""
    env = os.environ.get("SMDJAX_DENSE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "smdjax" / "dense"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_dataset(config: DataConfig, directory: Path, progress: bool = True) -> Path:
    """Generate every split and write it with its manifest into ``directory`` (atomically)."""
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=directory.name + ".tmp", dir=directory.parent))
    try:
        files, counts = {}, {}
        for split in SPLITS:
            arrays = generate_split(config, split, progress)
            name = f"{split}.npz"
            np.savez(tmp / name, **arrays)
            files[name] = _sha256(tmp / name)
            counts[split] = int(arrays["points"].shape[0])
        manifest = {
            "generator_version": GENERATOR_VERSION,
            "seed": config.seed,
            "config": config.to_dict(),
            "counts": counts,
            "files": files,
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True))
        if directory.exists():
            shutil.rmtree(directory)
        os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def check_cache(config: DataConfig, directory: Path) -> dict:
    """Validate a cache folder against ``config``; returns its manifest or raises :class:`CacheError`."""
    directory = Path(directory)
    mpath = directory / "manifest.json"
    if not mpath.is_file():
        raise CacheError(f"dense data cache {directory}: no manifest.json (missing or half-written cache)")
    try:
        manifest = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CacheError(f"dense data cache {directory}: unreadable manifest.json ({e})") from e
    if manifest.get("generator_version") != GENERATOR_VERSION:
        raise CacheError(
            f"dense data cache {directory}: stale, generator version {manifest.get('generator_version')!r}"
            f" != {GENERATOR_VERSION!r}"
        )
    if manifest.get("config") != json.loads(json.dumps(config.to_dict())):
        raise CacheError(f"dense data cache {directory}: stale, written for another data config")
    for name, digest in manifest.get("files", {}).items():
        path = directory / name
        if not path.is_file():
            raise CacheError(f"dense data cache {directory}: file {name} is missing")
        if _sha256(path) != digest:
            raise CacheError(f"dense data cache {directory}: file {name} is corrupt (checksum mismatch)")
    if set(manifest.get("files", {})) != {f"{s}.npz" for s in SPLITS}:
        raise CacheError(f"dense data cache {directory}: manifest lists the wrong files")
    return manifest


def load_dataset(
    config: DataConfig,
    directory: str | Path | None = None,
    rebuild: bool = True,
    progress: bool = True,
) -> dict[str, dict[str, np.ndarray]]:
    """Load (generating or regenerating as needed) the dataset of ``config``.

    Args:
      config: what to generate. directory: cache folder (default
        ``default_cache_root() / config.key()``). rebuild: regenerate a missing, stale or corrupt
        cache; if False such a cache raises :class:`CacheError`. progress: tqdm bars.

    Returns:
      ``{split: {key: array}}`` for every split of :data:`SPLITS`.
    """
    directory = Path(directory) if directory is not None else default_cache_root() / config.key()
    try:
        manifest = check_cache(config, directory)
    except CacheError:
        if not rebuild:
            raise
        write_dataset(config, directory, progress)
        manifest = check_cache(config, directory)
    out = {}
    for split in SPLITS:
        try:
            with np.load(directory / f"{split}.npz") as z:
                out[split] = {k: z[k] for k in z.files}
        except Exception as e:  # checksum passed but the archive does not parse
            raise CacheError(f"dense data cache {directory}: cannot read {split}.npz ({e})") from e
        if out[split]["points"].shape[0] != manifest["counts"][split]:
            raise CacheError(f"dense data cache {directory}: {split} count differs from the manifest")
    return out


# --------------------------------------------------------------------------------------------
# Ground-truth correspondences
# --------------------------------------------------------------------------------------------
def template_correspondence(
    source_template: np.ndarray,
    source_mask: np.ndarray,
    target_template: np.ndarray,
    target_mask: np.ndarray,
    tol: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth match of every source point: the target point nearest in template space.

    Args:
      source_template: ``(N, 3)``; source_mask: ``(N,)``; target_template: ``(M, 3)``;
      target_mask: ``(M,)``; tol: largest template distance of a valid match.

    Returns:
      ``(index (N,) int32 into the target, valid (N,) bool)``; a source point whose counterpart
      is not visible in the target (no target point within ``tol``) is invalid.
    """
    d2 = np.sum((source_template[:, None, :] - target_template[None, :, :]) ** 2, axis=-1)
    d2 = np.where(target_mask[None, :], d2, np.inf)
    idx = np.argmin(d2, axis=1)
    valid = source_mask & (np.sqrt(d2[np.arange(d2.shape[0]), idx]) < tol)
    return idx.astype(np.int32), valid
