"""What a task is: a scene generator, a scripted demonstration, stage data and a success check.

A task module registers a :class:`Task` under its name (``@register("racket")``). Everything is
plain data in and out so the pipeline, the tests and the notebooks drive every task the same way:

    task = get_task("racket")
    instance = task.build(config, seed)        # TaskInstance: SceneSpec + keypoint metadata
    demo = task.demonstrate(instance, backend) # Demonstration: trajectories + final relative pose
    report = task.success(instance, particle_q, rigid_pose)  # SuccessReport
"""

from __future__ import annotations

import abc
import copy
import dataclasses
import functools
from typing import Any

import numpy as np

from ..sim.base import SceneSpec


@dataclasses.dataclass(frozen=True, eq=False)
class TaskInstance:
    """One randomised configuration of a task.

    Attributes:
      name: task name; seed: the seed it was drawn with; params: the sampled shape parameters.
      scene: the simulator-neutral scene (cloth, rigid body, grasped particles, physics).
      deformable_skeleton: ``(N_d,)`` int32 particle indices of the deformable's skeleton points K_d.
      deformable_template: ``(P, 3)`` template coordinates of every particle (family-wide).
      regions: named particle index sets of the deformable (``"opening_top"``, ...).
      rigid_initial_pose: ``(7,)`` pose of the rigid body at t = 0.
      stages: the task's stage list (see ``scenes/stages/<task>.json``), as loaded dicts.
      extras: task-specific data (for instance the racket sub-type).
    """

    name: str
    seed: int
    params: dict
    scene: SceneSpec
    deformable_skeleton: np.ndarray
    deformable_template: np.ndarray
    regions: dict
    rigid_initial_pose: np.ndarray
    stages: list
    extras: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True, eq=False)
class Demonstration:
    """The paper's single demonstration of a task.

    Attributes:
      rigid_poses: ``(F + 1, 7)`` rigid-body poses per frame.
      grasp_targets: ``(F + 1, G, 3)`` [m] targets of robot A's grasped particles.
      particle_trajectory: ``(F + 1, P, 3)`` [m] simulated particle positions.
      final_relative_pose: ``(7,)`` pose of the rigid body in the deformable's frame at the end
        (T_rd, the "annotated" relative pose of the paper).
      success: the task's success report of the final state.
    """

    rigid_poses: np.ndarray
    grasp_targets: np.ndarray
    particle_trajectory: np.ndarray
    final_relative_pose: np.ndarray
    success: Any


@dataclasses.dataclass(frozen=True)
class SuccessReport:
    """Outcome of a task's success check; ``metrics`` holds the measured quantities with units."""

    success: bool
    reason: str
    metrics: dict


@functools.cache
def _config_type(name: str, schema: tuple) -> type:
    fields = []
    for key, default in schema:
        if isinstance(default, tuple) and default and default[0] == "__section__":
            sub = _config_type(f"{name}_{key}", default[1])
            fields.append((key, sub))
        else:
            kind = Any if default is None else (tuple if isinstance(default, (list, tuple)) else type(default))
            fields.append((key, kind))
    return dataclasses.make_dataclass(name, fields, frozen=True)


def _schema(defaults: dict) -> tuple:
    """A hashable description of a default config: ``((key, default or ("__section__", schema)), ...)``."""
    out = []
    for key, value in defaults.items():
        if isinstance(value, dict) and value and all(isinstance(k, str) for k in value):
            out.append((key, ("__section__", _schema(value))))
        else:
            out.append((key, tuple(value) if isinstance(value, list) else (None if isinstance(value, dict) else value)))
    return tuple(out)


def config_dataclass(name: str, defaults: dict):
    """A constructor of typed, frozen configs from dicts shaped like ``defaults``: ``make(config_dict)``
    returns a dataclass instance whose fields are the keys (nested dicts become nested dataclasses,
    lists become tuples; a key whose default is ``None`` or an empty mapping takes any value)."""
    cls = _config_type(name, _schema(defaults))

    def make(values: dict, kind=cls):
        kwargs = {}
        for f in dataclasses.fields(kind):
            v = values[f.name]
            if dataclasses.is_dataclass(f.type) and isinstance(v, dict):
                v = make(v, f.type)
            elif isinstance(v, list):
                v = tuple(v)
            kwargs[f.name] = v
        return kind(**kwargs)

    return make


class Task(abc.ABC):
    """The contract between a task and the episode (:mod:`smdjax.pipeline`): every hook it calls.

    A task has two sides, like the episode (:mod:`smdjax.boundary`):

    * **world hooks** (truth; decorated :func:`~smdjax.boundary.world_only` where they read the
      instance): :meth:`build` draws an instance from a seed, :meth:`demonstrate` is the scripted
      expert, :meth:`success` the success check;
    * **agent hooks** (run on the agent's own model, never on the world's instance):
      :meth:`agent_model` builds the agent's model of the scene from a percept and the tool's observed
      cloud, and the motion primitives the plan's auxiliary stages use (:meth:`grasp_particles`,
      :meth:`lift_targets`, :meth:`rigid_primitive`) read only that model.

    :meth:`deformable_frame` serves both: the success check on the truth, the agent on its model.
    """

    name: str = ""
    #: robot B holds the tool from the start (its pose is then its own hand pose); otherwise the
    #: tool lies in the scene and the agent estimates its pose from the rigid cloud before grasping.
    tool_starts_in_hand: bool = False
    #: camera views added to the default ones (name -> {"position", "target"}, see smdjax.observe),
    #: for a scene whose tool starts outside the default views
    extra_camera_views: dict = {}

    def default_config(self) -> dict:
        """The task's full default config (a deep copy)."""
        return copy.deepcopy(self.DEFAULT_CONFIG)

    def typed_config(self, overrides: dict | None = None):
        """The task's config as a typed, frozen dataclass (nested sections are dataclasses too:
        ``cfg.physics.friction``), after the overrides are validated (:mod:`smdjax.validation`): the
        schema is ``DEFAULT_CONFIG``, its types those of the defaults."""
        from ..validation import validate_task_config
        from .common import merge_config

        validate_task_config(self.name, overrides, check_files=False)
        return config_dataclass(f"{type(self).__name__}Config", self.DEFAULT_CONFIG)(
            merge_config(self.DEFAULT_CONFIG, overrides)
        )

    # ------------------------------------------------------------------ world
    @abc.abstractmethod
    def build(self, config: dict | None, seed: int) -> TaskInstance:
        """Draw instance ``seed`` of the task (shape, placement) at rest."""

    @abc.abstractmethod
    def demonstrate(self, instance: TaskInstance, backend) -> Demonstration:
        """The scripted expert's demonstration on ``instance``."""

    @abc.abstractmethod
    def success(self, instance: TaskInstance, particle_q: np.ndarray, rigid_pose: np.ndarray) -> SuccessReport:
        """The task's success check of a final state ``particle_q (P, 3)`` [m], ``rigid_pose (7,)``."""

    @abc.abstractmethod
    def deformable_frame(self, particle_q: np.ndarray, instance: TaskInstance) -> np.ndarray:
        """``(7,)`` pose of the deformable's frame in the state ``particle_q (P, 3)`` [m]."""

    # ------------------------------------------------------------------ agent
    @abc.abstractmethod
    def agent_model(self, config: dict | None, percept, tool_cloud: np.ndarray, tool_pose: np.ndarray) -> TaskInstance:
        """The agent's model of the scene: the task's own generator at quantities estimated from
        ``percept`` (:class:`smdjax.world.Percept`) and ``tool_cloud (N, 3)`` [m] (the tool's observed
        points in its frame), at nominal physics, its cloth registered to the observed cloud
        (``scene.initial_particle_q``). ``tool_pose (7,)`` is where the agent believes the tool is."""

    def grasp_particles(self, model: TaskInstance, keypoint_particle: int, count: int) -> np.ndarray:
        """Particles ``(G,)`` of the agent's model robot A holds when it grasps at ``keypoint_particle``:
        by default the ``count`` particles of the keypoint's opening region nearest to it."""
        region = None
        for name, idx in model.regions.items():
            if name.startswith("opening") and keypoint_particle in set(np.asarray(idx).tolist()):
                region = np.asarray(idx)
                break
        if region is None:
            region = np.arange(model.scene.cloth.num_particles)
        x = model.scene.initial_positions()
        d = np.linalg.norm(x[region] - x[keypoint_particle], axis=1)
        return np.sort(region[np.argsort(d)[:count]]).astype(np.int32)

    def lift_offset(self, model: TaskInstance, height: float) -> np.ndarray:
        """``(3,)`` [m] where robot A's lift by ``height`` [m] moves the held particles (default: straight up)."""
        return np.array([0.0, 0.0, float(height)])

    def lift_targets(self, model: TaskInstance, start: np.ndarray, num_frames: int, height: float) -> np.ndarray:
        """Robot A's finger targets ``(num_frames + 1, G, 3)`` [m]: from ``start (G, 3)`` by
        :meth:`lift_offset`, smoothly."""
        s = np.linspace(0.0, 1.0, int(num_frames) + 1)
        s = 0.5 - 0.5 * np.cos(np.pi * s)
        offset = self.lift_offset(model, height)
        return (np.asarray(start, np.float64)[None] + s[:, None, None] * offset).astype(np.float32)

    def default_lift_height(self, model: TaskInstance) -> float:
        """[m] robot A's lift when the plan gives none: the demonstration's (the task's ``lift_height``)."""
        return float(model.extras["config"]["lift_height"])

    def rigid_primitive(
        self, model: TaskInstance, operation: str, start_pose: np.ndarray, params: dict | None = None
    ) -> np.ndarray:
        """A scripted tool motion ``(F + 1, 7)`` of an auxiliary stage, planned on the agent's model."""
        raise ValueError(f"task {self.name!r} has no rigid primitive {operation!r}")
