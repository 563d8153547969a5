"""What a task is: a scene generator, a scripted demonstration, stage data and a success check.

A task module registers a :class:`Task` under its name (``@register("racket")``). Everything is
plain data in and out so the pipeline, the tests and the notebooks drive every task the same way:

    task = get_task("racket")
    instance = task.build(config, seed)        # TaskInstance: SceneSpec + keypoint metadata
    demo = task.demonstrate(instance, backend) # Demonstration: trajectories + final relative pose
    report = task.success(instance, particle_q, rigid_pose)  # SuccessReport
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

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


class Task(Protocol):
    name: str

    def default_config(self) -> dict: ...

    def build(self, config: dict, seed: int) -> TaskInstance: ...

    def demonstrate(self, instance: TaskInstance, backend) -> Demonstration: ...

    def deformable_frame(self, particle_q: np.ndarray, instance: TaskInstance) -> np.ndarray: ...

    def success(self, instance: TaskInstance, particle_q: np.ndarray, rigid_pose: np.ndarray) -> SuccessReport: ...
