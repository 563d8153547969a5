"""Offline planner: each task's stage data (``scenes/stages/<task>.json``) resolved against the
annotated keypoints of today's scene. It is the default when no VLM endpoint is configured and
it never touches the network.

Stage data refers to keypoints by meaning, not by id (ids change with every scene):

* an auxiliary stage names a region of one object and how to pick a keypoint in it,
  ``{"object": "deformable", "region": "opening_top", "select": "center"}``; ``select`` is
  ``"center"`` (the region keypoint nearest the region's centroid), ``"first"``, ``"last"`` or an
  integer index into the region's ordered ids (negative counts from the end);
* an interaction stage uses the sparse correspondences computed at run time, ``"pairs": "C_sparse"``,
  or a subset of them, ``{"source": "C_sparse", "deformable_region": "left_side"}`` (pairs whose
  deformable keypoint lies in that region) or ``{"source": "C_sparse", "rigid_region": "..."}``.

The full schema is in ``docs/planning.md``; :func:`parse_stage_data` enforces it.
"""

from __future__ import annotations

import dataclasses
import json
import types
from collections.abc import Mapping, Sequence

import numpy as np

from .keypoints import AnnotatedKeypoints
from .parser import plan_problems, read_operation_params
from .stages import (
    AUXILIARY_OPERATIONS,
    AUXILIARY_TYPE,
    INTERACTION_TYPE,
    OBJECTS,
    ROBOTS,
    AuxiliaryStage,
    InteractionStage,
    PlanningError,
    PlanResult,
    Stage,
)

STAGE_DATA_SCHEMA = "smdjax.stages/1"
STAGE_DATA_DIR = "stages"
SPARSE_SOURCE = "C_sparse"
SELECT_WORDS = ("center", "first", "last")
OFFLINE_PLANNER_NAME = "offline"

_TOP_LEVEL_KEYS = {"schema": True, "task": True, "description": True, "stages": True, "notes": False}
_COMMON_STAGE_KEYS = {"name", "type", "robot", "description"}
_AUXILIARY_KEYS = _COMMON_STAGE_KEYS | {"operation", "keypoint", "params"}
_INTERACTION_KEYS = _COMMON_STAGE_KEYS | {"pairs"}
_KEYPOINT_KEYS = {"object", "region", "select"}
_PAIRS_KEYS = {"source", "deformable_region", "rigid_region"}


class StageDataError(PlanningError, ValueError):
    """A stage data file is malformed (the message names the file, the stage and the field)."""


class StageResolutionError(PlanningError, ValueError):
    """Stage data cannot be resolved against today's annotated keypoints (missing region, empty
    C_sparse subset, impossible sequence)."""


@dataclasses.dataclass(frozen=True)
class KeypointReference:
    """A keypoint named by meaning: ``select`` (``"center"``/``"first"``/``"last"``/int) in ``region``."""

    object: str
    region: str
    select: str | int = "center"


@dataclasses.dataclass(frozen=True)
class PairsReference:
    """C_sparse, optionally restricted to pairs whose deformable (or rigid) keypoint is in a region."""

    source: str = SPARSE_SOURCE
    deformable_region: str | None = None
    rigid_region: str | None = None


@dataclasses.dataclass(frozen=True)
class StageSpec:
    """One stage of the stage data, before resolution to ids (``keypoint`` for auxiliary stages,
    ``pairs`` for interaction stages; ``params`` in metres)."""

    name: str
    type: str
    robot: str
    description: str = ""
    operation: str | None = None
    keypoint: KeypointReference | None = None
    params: Mapping[str, float] = dataclasses.field(default_factory=dict, hash=False)
    pairs: PairsReference | None = None

    def __post_init__(self):
        object.__setattr__(self, "params", types.MappingProxyType(dict(self.params)))


@dataclasses.dataclass(frozen=True)
class StageData:
    """A task's validated stage data."""

    task: str
    description: str
    stages: tuple[StageSpec, ...]
    source: str = "<dict>"

    @property
    def required_regions(self) -> dict[str, tuple[str, ...]]:
        """``{"deformable": (...), "rigid": (...)}``: region names the annotated keypoints must provide."""
        needed: dict[str, list[str]] = {"deformable": [], "rigid": []}
        for stage in self.stages:
            if stage.keypoint is not None:
                needed[stage.keypoint.object].append(stage.keypoint.region)
            if stage.pairs is not None:
                if stage.pairs.deformable_region:
                    needed["deformable"].append(stage.pairs.deformable_region)
                if stage.pairs.rigid_region:
                    needed["rigid"].append(stage.pairs.rigid_region)
        return {kind: tuple(dict.fromkeys(names)) for kind, names in needed.items()}


# --------------------------------------------------------------------------------------------
# Loading and schema validation
# --------------------------------------------------------------------------------------------
def _check_keys(where: str, value: Mapping, allowed: set, required: set) -> None:
    unknown = sorted(set(value) - allowed)
    if unknown:
        raise StageDataError(f"{where}: unknown field(s) {unknown} (allowed: {sorted(allowed)})")
    missing = sorted(required - set(value))
    if missing:
        raise StageDataError(f"{where}: missing field(s) {missing}")


def _non_empty_string(where: str, field: str, value) -> str:
    if not isinstance(value, str) or not value.strip():
        raise StageDataError(f"{where}: {field!r} must be a non-empty string, got {value!r}")
    return value.strip()


def _parse_keypoint_reference(where: str, raw) -> KeypointReference:
    if not isinstance(raw, dict):
        raise StageDataError(f"{where}: 'keypoint' must be an object {{object, region, select}}, got {raw!r}")
    _check_keys(f"{where}.keypoint", raw, _KEYPOINT_KEYS, {"object", "region"})
    if raw["object"] not in OBJECTS:
        raise StageDataError(f"{where}.keypoint: 'object' must be one of {OBJECTS}, got {raw['object']!r}")
    select = raw.get("select", "center")
    if isinstance(select, bool) or not (isinstance(select, int) or select in SELECT_WORDS):
        raise StageDataError(
            f"{where}.keypoint: 'select' must be one of {SELECT_WORDS} or an integer index, got {select!r}"
        )
    return KeypointReference(raw["object"], _non_empty_string(f"{where}.keypoint", "region", raw["region"]), select)


def _parse_pairs_reference(where: str, raw) -> PairsReference:
    if raw == SPARSE_SOURCE:
        return PairsReference()
    if not isinstance(raw, dict):
        raise StageDataError(
            f"{where}: 'pairs' must be {SPARSE_SOURCE!r} or an object "
            f'{{"source": "{SPARSE_SOURCE}", "deformable_region" | "rigid_region": name}}, got {raw!r}'
        )
    _check_keys(f"{where}.pairs", raw, _PAIRS_KEYS, {"source"})
    if raw["source"] != SPARSE_SOURCE:
        raise StageDataError(f"{where}.pairs: 'source' must be {SPARSE_SOURCE!r}, got {raw['source']!r}")
    if "deformable_region" in raw and "rigid_region" in raw:
        raise StageDataError(f"{where}.pairs: give either 'deformable_region' or 'rigid_region', not both")
    regions = {
        key: _non_empty_string(f"{where}.pairs", key, raw[key])
        for key in ("deformable_region", "rigid_region")
        if key in raw
    }
    return PairsReference(**regions)


def _parse_stage(where: str, raw) -> StageSpec:
    if not isinstance(raw, dict):
        raise StageDataError(f"{where}: must be an object, got {raw!r}")
    stage_type = raw.get("type")
    if stage_type not in (AUXILIARY_TYPE, INTERACTION_TYPE):
        raise StageDataError(f"{where}: 'type' must be 'auxiliary' or 'interaction', got {stage_type!r}")
    if stage_type == AUXILIARY_TYPE:
        _check_keys(where, raw, _AUXILIARY_KEYS, {"name", "type", "robot", "operation", "keypoint"})
    else:
        _check_keys(where, raw, _INTERACTION_KEYS, {"name", "type", "robot", "pairs"})
    name = _non_empty_string(where, "name", raw["name"])
    where = f"{where} ({name!r})"
    if raw["robot"] not in ROBOTS:
        raise StageDataError(f"{where}: 'robot' must be one of {ROBOTS}, got {raw['robot']!r}")
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise StageDataError(f"{where}: 'description' must be a string")
    if stage_type == INTERACTION_TYPE:
        return StageSpec(name, stage_type, raw["robot"], description, pairs=_parse_pairs_reference(where, raw["pairs"]))
    operation = raw["operation"]
    if operation not in AUXILIARY_OPERATIONS:
        raise StageDataError(f"{where}: unknown operation {operation!r} (allowed: {', '.join(AUXILIARY_OPERATIONS)})")
    params, problems = read_operation_params(raw, operation)
    if problems:
        raise StageDataError(f"{where}: " + "; ".join(problems))
    keypoint = _parse_keypoint_reference(where, raw["keypoint"])
    return StageSpec(name, stage_type, raw["robot"], description, operation, keypoint, params)


def parse_stage_data(value, source: str = "<dict>") -> StageData:
    """Validate decoded stage data (see ``docs/planning.md``) -> :class:`StageData`.

    Raises:
      StageDataError: naming ``source``, the stage and the field that is wrong.
    """
    if not isinstance(value, dict):
        raise StageDataError(f"{source}: stage data must be a JSON object, got {type(value).__name__}")
    _check_keys(source, value, set(_TOP_LEVEL_KEYS), {k for k, req in _TOP_LEVEL_KEYS.items() if req})
    if value["schema"] != STAGE_DATA_SCHEMA:
        raise StageDataError(f"{source}: 'schema' must be {STAGE_DATA_SCHEMA!r}, got {value['schema']!r}")
    task = _non_empty_string(source, "task", value["task"])
    description = _non_empty_string(source, "description", value["description"])
    raw_stages = value["stages"]
    if not isinstance(raw_stages, list) or not raw_stages:
        raise StageDataError(f"{source}: 'stages' must be a non-empty list")
    stages = tuple(_parse_stage(f"{source} stage {i}", raw) for i, raw in enumerate(raw_stages, start=1))
    names = [s.name for s in stages]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise StageDataError(f"{source}: stage names must be unique, repeated: {duplicates}")
    if not any(s.type == INTERACTION_TYPE for s in stages):
        raise StageDataError(f"{source}: no interaction stage; a plan needs at least one")
    return StageData(task=task, description=description, stages=stages, source=source)


def stage_data_tasks() -> tuple[str, ...]:
    """Names of the tasks that ship stage data (``scenes/stages/*.json``)."""
    from smdjax.scenes import data_path

    folder = data_path(STAGE_DATA_DIR)
    return tuple(sorted(p.name[: -len(".json")] for p in folder.iterdir() if p.name.endswith(".json")))


def load_stage_data(task: str) -> StageData:
    """Load and validate ``scenes/stages/<task>.json`` (found relative to the installed package).

    Raises:
      StageDataError: unknown task, invalid JSON, or a schema violation.
    """
    from smdjax.scenes import data_path

    resource = data_path(STAGE_DATA_DIR, f"{task}.json")
    source = f"scenes/{STAGE_DATA_DIR}/{task}.json"
    if not resource.is_file():
        raise StageDataError(f"no stage data for task {task!r} ({source}); tasks with stage data: {stage_data_tasks()}")
    try:
        value = json.loads(resource.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise StageDataError(
            f"{source}: invalid JSON at line {error.lineno} column {error.colno}: {error.msg}"
        ) from None
    data = parse_stage_data(value, source=source)
    if data.task != task:
        raise StageDataError(f"{source}: 'task' is {data.task!r} but the file is named for {task!r}")
    return data


# --------------------------------------------------------------------------------------------
# Resolution against the annotated keypoints
# --------------------------------------------------------------------------------------------
def _region_ids(keypoints: AnnotatedKeypoints, kind: str, region: str, stage_name: str) -> tuple[int, ...]:
    regions = keypoints.deformable_regions if kind == "deformable" else keypoints.rigid_regions
    ids = regions.get(region)
    if not ids:
        available = sorted(name for name, members in regions.items() if members)
        raise StageResolutionError(
            f"stage {stage_name!r} refers to {kind} region {region!r}, but the annotated keypoints have "
            f"no keypoint in it (non-empty {kind} regions: {available})"
        )
    return ids


def select_keypoint(keypoints: AnnotatedKeypoints, reference: KeypointReference, stage_name: str = "?") -> int:
    """Global id of the keypoint a :class:`KeypointReference` names."""
    ids = _region_ids(keypoints, reference.object, reference.region, stage_name)
    select = reference.select
    if select == "first":
        return ids[0]
    if select == "last":
        return ids[-1]
    if select == "center":
        points = np.stack([keypoints.point(i) for i in ids])
        centroid = points.mean(axis=0)
        return ids[int(np.argmin(np.linalg.norm(points - centroid, axis=-1)))]
    if not -len(ids) <= select < len(ids):
        raise StageResolutionError(
            f"stage {stage_name!r}: select index {select} is out of range for {reference.object} region "
            f"{reference.region!r} with {len(ids)} keypoints"
        )
    return ids[select]


def select_pairs(
    keypoints: AnnotatedKeypoints, reference: PairsReference, stage_name: str = "?"
) -> tuple[tuple[int, int], ...]:
    """The C_sparse pairs a :class:`PairsReference` names (global ids)."""
    pairs = keypoints.sparse_pairs
    if not pairs:
        raise StageResolutionError(
            f"stage {stage_name!r} uses C_sparse, but the annotated keypoints have no sparse pairs"
        )
    for kind, region, side in (
        ("deformable", reference.deformable_region, 1),
        ("rigid", reference.rigid_region, 0),
    ):
        if region:
            members = set(_region_ids(keypoints, kind, region, stage_name))
            pairs = tuple(p for p in pairs if p[side] in members)
            if not pairs:
                raise StageResolutionError(
                    f"stage {stage_name!r}: no C_sparse pair has its {kind} keypoint in {kind} region {region!r}"
                )
    return pairs


def resolve_stage_data(stage_data: StageData, keypoints: AnnotatedKeypoints) -> tuple[Stage, ...]:
    """Stage data -> typed stages with today's global keypoint ids (pure).

    Raises:
      StageResolutionError: a region is missing or empty, C_sparse (or its subset) is empty, or the
        resolved sequence is impossible (:func:`smdjax.planning.parser.plan_problems`).
    """
    stages: list[Stage] = []
    for spec in stage_data.stages:
        if spec.type == INTERACTION_TYPE:
            pairs = select_pairs(keypoints, spec.pairs, spec.name)
            stages.append(InteractionStage(spec.name, spec.robot, pairs, spec.description))
        else:
            keypoint_id = select_keypoint(keypoints, spec.keypoint, spec.name)
            stages.append(
                AuxiliaryStage(
                    spec.name,
                    spec.robot,
                    spec.operation,
                    spec.keypoint.object,
                    keypoint_id,
                    dict(spec.params),
                    spec.description,
                )
            )
    problems = plan_problems(stages)
    if problems:
        raise StageResolutionError(f"{stage_data.source}: the resolved plan is impossible: " + "; ".join(problems))
    return tuple(stages)


@dataclasses.dataclass(frozen=True)
class OfflinePlanner:
    """Planner that resolves a task's stage data; never touches the network."""

    stage_data: StageData
    name: str = OFFLINE_PLANNER_NAME

    @classmethod
    def for_task(cls, task: str) -> OfflinePlanner:
        return cls(load_stage_data(task))

    def plan(self, task_description: str, keypoints: AnnotatedKeypoints, images: Sequence[bytes] = ()) -> PlanResult:
        """Resolve the stage data against ``keypoints`` (``task_description`` and ``images`` are unused)."""
        del task_description, images
        return PlanResult(stages=resolve_stage_data(self.stage_data, keypoints), planner_name=self.name)
