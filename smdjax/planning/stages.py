"""Typed stages of a manipulation plan (paper section 4.A, "Stage Decomposition").

A plan is an ordered tuple of stages. Each stage is one of

* :class:`AuxiliaryStage`: a preparatory primitive of one robot on ONE keypoint of one object
  (grasp it, lift it by a height, hold it, release it, grasp-and-lift it, or scoop with the rigid
  tool). No rigid-deformable constraint is optimised.
* :class:`InteractionStage`: a contact-rich rigid-deformable stage. The robot moving the rigid
  object is driven by the constraint optimiser so that every ``(rigid_keypoint_id,
  deformable_keypoint_id)`` pair comes together.

Keypoint ids are *global annotation ids* (see :mod:`smdjax.planning.keypoints`): rigid keypoints
are ``0 .. N_r - 1`` and deformable keypoints ``N_r .. N_r + N_d - 1``, exactly the numbers drawn
next to the dots of the annotated image.

Everything here is immutable: stages are frozen dataclasses, ``params`` is a read-only mapping.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping
from typing import Literal

ROBOTS = ("A", "B")
"""The two arms of the dual-arm setup."""

OBJECTS = ("rigid", "deformable")

AUXILIARY_OPERATIONS = ("grasp", "lift", "hold", "release", "grasp_lift", "scoop", "carry", "pour")
"""Primitives of auxiliary stages.

* ``grasp``: close the gripper on the keypoint.
* ``lift``: move an already grasped keypoint up by ``height_m``.
* ``hold``: keep the grasped keypoint where it is during the following stages.
* ``release``: open the gripper on a held keypoint.
* ``grasp_lift``: ``grasp`` then ``lift`` in one stage.
* ``scoop``: with a held rigid tool, sweep through the loose particles (peanuts) and raise the tool
  by ``height_m``. (Not named in the paper; the peanuts task needs it.)
* ``carry``: move a held rigid tool, keeping its tilt, to where the task pours from (the peanuts
  scoop, lip up, over the bag opening).
* ``pour``: tip a held rigid tool forward by ``angle_deg`` about its width axis and hold it while
  its contents fall out (the peanuts task's pour into the bag).
"""

INTERACTION_TYPE = "interaction"
AUXILIARY_TYPE = "auxiliary"
STAGE_TYPES = (AUXILIARY_TYPE, INTERACTION_TYPE)

# Parameters every operation takes: name -> (required, (low, high) bounds). Heights in metres.
OPERATION_PARAMS: Mapping[str, Mapping[str, tuple[bool, tuple[float, float]]]] = types.MappingProxyType(
    {
        "grasp": {},
        "lift": {"height_m": (True, (0.005, 0.5))},
        "hold": {},
        "release": {},
        "grasp_lift": {"height_m": (True, (0.005, 0.5))},
        "scoop": {"height_m": (False, (0.005, 0.5))},
        "carry": {},
        "pour": {"angle_deg": (False, (1.0, 120.0))},
    }
)

# Operations after which the robot holds the keypoint; after ``release`` it holds nothing.
GRASPING_OPERATIONS = ("grasp", "grasp_lift")
OPERATIONS_NEEDING_HELD_KEYPOINT = ("lift", "hold", "release")
OPERATIONS_NEEDING_HELD_RIGID = ("scoop", "carry", "pour")

Robot = Literal["A", "B"]
ObjectKind = Literal["rigid", "deformable"]


def _frozen_params(params: Mapping[str, float] | None) -> Mapping[str, float]:
    return types.MappingProxyType({str(k): float(v) for k, v in dict(params or {}).items()})


@dataclasses.dataclass(frozen=True)
class AuxiliaryStage:
    """A preparatory single-keypoint primitive.

    Attributes:
      name: short identifier, e.g. ``"lift_bag_opening"``.
      robot: ``"A"`` or ``"B"``.
      operation: one of :data:`AUXILIARY_OPERATIONS`.
      object: ``"rigid"`` or ``"deformable"``: the object the keypoint lies on.
      keypoint_id: global annotation id of the operated keypoint.
      params: read-only mapping of numeric parameters (``height_m`` [m] for lifts).
      description: what the stage does and why (free text, for logs).
    """

    name: str
    robot: Robot
    operation: str
    object: ObjectKind
    keypoint_id: int
    params: Mapping[str, float] = dataclasses.field(default_factory=dict, hash=False)
    description: str = ""

    def __post_init__(self):
        object.__setattr__(self, "params", _frozen_params(self.params))
        object.__setattr__(self, "keypoint_id", int(self.keypoint_id))

    @property
    def type(self) -> str:
        return AUXILIARY_TYPE

    def to_dict(self) -> dict:
        """Plain JSON-serialisable form (for logs and the run record)."""
        return {
            "name": self.name,
            "type": AUXILIARY_TYPE,
            "robot": self.robot,
            "operation": self.operation,
            "object": self.object,
            "keypoint": self.keypoint_id,
            "params": dict(self.params),
            "description": self.description,
        }


@dataclasses.dataclass(frozen=True)
class InteractionStage:
    """A rigid-deformable interaction solved by constraint optimisation.

    Attributes:
      name: short identifier, e.g. ``"insert_racket"``.
      robot: the robot that moves the rigid object.
      pairs: ``((rigid_keypoint_id, deformable_keypoint_id), ...)`` global annotation ids; each pair
        should come together (the positional cost of the paper is built from them).
      description: what the stage does and why (free text, for logs).
    """

    name: str
    robot: Robot
    pairs: tuple[tuple[int, int], ...]
    description: str = ""

    def __post_init__(self):
        object.__setattr__(self, "pairs", tuple((int(r), int(d)) for r, d in self.pairs))

    @property
    def type(self) -> str:
        return INTERACTION_TYPE

    @property
    def rigid_keypoint_ids(self) -> tuple[int, ...]:
        return tuple(r for r, _ in self.pairs)

    @property
    def deformable_keypoint_ids(self) -> tuple[int, ...]:
        return tuple(d for _, d in self.pairs)

    def to_dict(self) -> dict:
        """Plain JSON-serialisable form (for logs and the run record)."""
        return {
            "name": self.name,
            "type": INTERACTION_TYPE,
            "robot": self.robot,
            "pairs": [list(p) for p in self.pairs],
            "description": self.description,
        }


Stage = AuxiliaryStage | InteractionStage


class PlanningError(Exception):
    """Base of every planning failure (the run files these under the "VLM/plan" module)."""


@dataclasses.dataclass(frozen=True)
class PlanResult:
    """What a planner returns.

    Attributes:
      stages: the validated plan, in execution order.
      planner_name: ``"offline"`` or ``"vlm:<model>"``: which planner produced it (the run prints it).
      raw_reply: the model's final reply text (``None`` for the offline planner).
      attempts: how many replies were requested (2 when the first one was rejected by the parser).
    """

    stages: tuple[Stage, ...]
    planner_name: str
    raw_reply: str | None = None
    attempts: int = 1

    @property
    def interaction_stages(self) -> tuple[InteractionStage, ...]:
        return tuple(s for s in self.stages if isinstance(s, InteractionStage))

    def to_dict(self) -> dict:
        return {
            "planner": self.planner_name,
            "attempts": self.attempts,
            "stages": [s.to_dict() for s in self.stages],
        }
