"""Turn a planner reply into typed stages, and check that a plan makes sense.

:func:`parse_plan` reads the JSON template of :mod:`smdjax.planning.prompt` (also when the model
wraps it in Markdown fences or adds prose around it) and validates it against the annotated
keypoints. Everything wrong is collected and raised at once as :class:`PlanParseError`, whose
message says exactly what was wrong (the VLM planner sends it back to the model for one retry):

* the reply holds no JSON object, or no ``"stages"`` list, or an empty one;
* a stage with a missing/unknown ``type``, ``robot`` or ``operation``, or a bad parameter;
* a keypoint id that is not among the annotated ids (hallucinated), or that lies on a different
  object than the stage says;
* an interaction stage without pairs, or a pair whose two keypoints lie on the same object;
* an impossible sequence (:func:`plan_problems`): releasing or lifting a keypoint the robot does
  not hold, grasping while the gripper is full, an interaction whose robot does not hold the rigid
  object, or a plan without any interaction stage.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence

from .keypoints import AnnotatedKeypoints
from .stages import (
    AUXILIARY_OPERATIONS,
    AUXILIARY_TYPE,
    GRASPING_OPERATIONS,
    INTERACTION_TYPE,
    OPERATION_PARAMS,
    OPERATIONS_NEEDING_HELD_KEYPOINT,
    OPERATIONS_NEEDING_HELD_RIGID,
    ROBOTS,
    AuxiliaryStage,
    InteractionStage,
    PlanningError,
    Stage,
)

_FENCE = re.compile(r"```[ \t]*([A-Za-z0-9_-]*)[ \t]*\n(.*?)```", re.DOTALL)
_MAX_QUOTED_CHARS = 200


class PlanParseError(PlanningError, ValueError):
    """A reply (or a plan) was rejected. ``problems`` lists each thing that was wrong."""

    def __init__(self, message: str, problems: Sequence[str] = ()):
        super().__init__(message)
        self.problems = tuple(problems) if problems else (message,)


def _shorten(text: str) -> str:
    text = text.strip()
    return text if len(text) <= _MAX_QUOTED_CHARS else text[:_MAX_QUOTED_CHARS] + "..."


def _looks_like_plan(value) -> bool:
    if isinstance(value, dict):
        return "stages" in value
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def extract_json(reply_text: str):
    """The plan's JSON value in ``reply_text``.

    Looks inside Markdown code fences first (```json ... ``` preferred), then in the raw text. The
    first decoded object with a ``"stages"`` key (or list of stage objects) wins; otherwise the first
    top-level JSON object is returned (the caller then reports what is missing).

    Raises:
      PlanParseError: no JSON object could be decoded (the message quotes the first JSON syntax
        error when the reply tried to hold one).
    """
    if not isinstance(reply_text, str) or not reply_text.strip():
        raise PlanParseError("the reply is empty; expected a JSON object with a 'stages' list")
    decoder = json.JSONDecoder()
    fenced = sorted(_FENCE.findall(reply_text), key=lambda m: m[0].lower() != "json")
    candidates = [body for _, body in fenced] + [reply_text]
    first_syntax_error: json.JSONDecodeError | None = None
    fallback = None
    for text in candidates:
        index = 0
        while True:
            starts = [i for i in (text.find("{", index), text.find("[", index)) if i >= 0]
            if not starts:
                break
            start = min(starts)
            try:
                value, end = decoder.raw_decode(text, start)
            except json.JSONDecodeError as error:
                if first_syntax_error is None and text[start] == "{":
                    first_syntax_error = error
                index = start + 1
                continue
            if _looks_like_plan(value):
                return value
            if fallback is None and first_syntax_error is None and isinstance(value, dict):
                fallback = value
            index = end
    if fallback is not None:
        return fallback
    if first_syntax_error is not None:
        error = first_syntax_error
        raise PlanParseError(
            f"the reply is not JSON: invalid JSON ({error.msg} at line {error.lineno} column {error.colno}); "
            "reply with one valid JSON object following the output template"
        )
    raise PlanParseError(
        f"the reply is not JSON: no JSON object could be decoded from {_shorten(reply_text)!r}; "
        "reply with one JSON object following the output template"
    )


# --------------------------------------------------------------------------------------------
# Field readers (each returns (value, problem-or-None))
# --------------------------------------------------------------------------------------------
def _as_int(value):
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, str) and re.fullmatch(r"\s*-?\d+\s*", value):
        return int(value)
    return None


def _normalise_word(value) -> str:
    return re.sub(r"[\s-]+", "_", str(value).strip().lower())


def _read_type(raw: dict):
    value = raw.get("type", raw.get("stage_type"))
    if value is None:
        return (
            None,
            f"missing 'type' (one of {', '.join(repr(t) for t in (AUXILIARY_TYPE, INTERACTION_TYPE))})",
        )
    word = _normalise_word(value).removesuffix("_stage")
    if word not in (AUXILIARY_TYPE, INTERACTION_TYPE):
        return None, f"unknown stage type {value!r} (expected 'auxiliary' or 'interaction')"
    return word, None


def _read_robot(raw: dict):
    value = raw.get("robot")
    if value is None:
        return None, "missing 'robot' ('A' or 'B')"
    word = str(value).strip().upper().removeprefix("ROBOT").strip().strip("_")
    if word not in ROBOTS:
        return None, f"unknown robot {value!r} (expected 'A' or 'B')"
    return word, None


def read_operation_params(raw: dict, operation: str) -> tuple[dict, list[str]]:
    """Validated ``raw["params"]`` for ``operation`` -> ``(params, problems)``; heights in metres."""
    params = raw.get("params", {}) or {}
    problems = []
    if not isinstance(params, dict):
        return {}, [f"'params' must be an object, got {_shorten(json.dumps(params))}"]
    allowed = OPERATION_PARAMS[operation]
    out = {}
    for key, value in params.items():
        if key not in allowed:
            known = ", ".join(allowed) or "none"
            problems.append(f"unknown parameter {key!r} for operation {operation!r} (allowed: {known})")
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            problems.append(f"parameter {key!r} must be a number, got {value!r}")
            continue
        low, high = allowed[key][1]
        if not low <= float(value) <= high:
            problems.append(f"parameter {key!r} = {value} is outside [{low}, {high}] (metres)")
            continue
        out[key] = float(value)
    for key, (required, _) in allowed.items():
        if required and key not in params:
            problems.append(f"operation {operation!r} needs parameter {key!r} (metres)")
    return out, problems


def _read_auxiliary(raw: dict, name: str, robot: str, description: str, keypoints: AnnotatedKeypoints):
    problems = []
    operation_raw = raw.get("operation")
    operation = None if operation_raw is None else _normalise_word(operation_raw)
    if operation is None:
        problems.append(f"missing 'operation' (one of {', '.join(AUXILIARY_OPERATIONS)})")
    elif operation not in AUXILIARY_OPERATIONS:
        problems.append(
            f"unknown operation {operation_raw!r} for an auxiliary stage (allowed: {', '.join(AUXILIARY_OPERATIONS)})"
        )
        operation = None
    raw_keypoint = raw.get("keypoint", raw.get("keypoint_id"))
    if isinstance(raw_keypoint, list) and len(raw_keypoint) == 1:
        raw_keypoint = raw_keypoint[0]
    keypoint_id = _as_int(raw_keypoint)
    kind = None
    if raw_keypoint is None:
        problems.append("missing 'keypoint' (an auxiliary stage operates exactly one keypoint id)")
    elif keypoint_id is None:
        problems.append(f"'keypoint' must be ONE integer keypoint id, got {_shorten(json.dumps(raw_keypoint))}")
    else:
        kind = keypoints.object_of(keypoint_id)
        if kind is None:
            problems.append(f"keypoint {keypoint_id} is not among the annotated keypoints ({keypoints.describe_ids()})")
    stated_object = raw.get("object")
    if stated_object is not None and kind is not None:
        stated = _normalise_word(stated_object)
        stated = {"soft": "deformable", "cloth": "deformable"}.get(stated, stated)
        if stated != kind:
            problems.append(f"keypoint {keypoint_id} lies on the {kind} object, not on the {stated_object!r} object")
    params = {}
    if operation is not None:
        params, param_problems = read_operation_params(raw, operation)
        problems += param_problems
    if problems:
        return None, problems
    return (
        AuxiliaryStage(
            name=name,
            robot=robot,
            operation=operation,
            object=kind,
            keypoint_id=keypoint_id,
            params=params,
            description=description,
        ),
        [],
    )


def _read_interaction(raw: dict, name: str, robot: str, description: str, keypoints: AnnotatedKeypoints):
    problems = []
    raw_pairs = raw.get("pairs", raw.get("constraints"))
    if raw_pairs is None or (isinstance(raw_pairs, list) and not raw_pairs):
        return None, ["interaction stage has no keypoint pairs ('pairs': [[rigid_id, deformable_id], ...])"]
    if not isinstance(raw_pairs, list):
        return None, [f"'pairs' must be a list of [rigid_id, deformable_id], got {_shorten(json.dumps(raw_pairs))}"]
    pairs = []
    for raw_pair in raw_pairs:
        ids = [_as_int(v) for v in raw_pair] if isinstance(raw_pair, (list, tuple)) else []
        if len(ids) != 2 or None in ids:
            problems.append(f"pair {_shorten(json.dumps(raw_pair))} is not two integer keypoint ids")
            continue
        kinds = [keypoints.object_of(i) for i in ids]
        unknown = [i for i, k in zip(ids, kinds) if k is None]
        if unknown:
            problems.append(
                f"pair {ids}: keypoint(s) {unknown} not among the annotated keypoints ({keypoints.describe_ids()})"
            )
            continue
        if kinds[0] == kinds[1]:
            problems.append(
                f"pair {ids}: both keypoints lie on the {kinds[0]} object; a pair needs one rigid and one "
                "deformable keypoint"
            )
            continue
        pair = tuple(ids) if kinds[0] == "rigid" else (ids[1], ids[0])
        if pair not in pairs:
            pairs.append(pair)
    if problems:
        return None, problems
    return InteractionStage(name=name, robot=robot, pairs=tuple(pairs), description=description), []


def _read_stage(raw, index: int, keypoints: AnnotatedKeypoints):
    """One stage object -> (stage or None, problems prefixed with the stage's position)."""
    if not isinstance(raw, dict):
        return None, [f"stage {index}: must be an object, got {_shorten(json.dumps(raw))}"]
    name = str(raw.get("name") or f"stage_{index}").strip()
    label = f"stage {index} ({name!r})"
    description = " ".join(
        str(raw[k]).strip() for k in ("description", "purpose", "action") if isinstance(raw.get(k), str)
    )
    stage_type, type_problem = _read_type(raw)
    robot, robot_problem = _read_robot(raw)
    problems = [p for p in (type_problem, robot_problem) if p]
    stage = None
    if stage_type == AUXILIARY_TYPE:
        stage, more = _read_auxiliary(raw, name, robot, description, keypoints)
        problems += more
    elif stage_type == INTERACTION_TYPE:
        stage, more = _read_interaction(raw, name, robot, description, keypoints)
        problems += more
    if problems:
        return None, [f"{label}: {p}" for p in problems]
    return stage, []


def stages_from_json(value, keypoints: AnnotatedKeypoints) -> tuple[Stage, ...]:
    """Typed, validated stages from a decoded reply (``{"stages": [...]}`` or a bare list).

    Raises:
      PlanParseError: listing every problem found.
    """
    if isinstance(value, dict):
        if "stages" not in value:
            keys = ", ".join(sorted(map(str, value))) or "none"
            raise PlanParseError(f"the reply JSON has no 'stages' list (top-level keys: {keys})")
        raw_stages = value["stages"]
    else:
        raw_stages = value
    if not isinstance(raw_stages, list):
        raise PlanParseError(f"'stages' must be a list of stage objects, got {type(raw_stages).__name__}")
    if not raw_stages:
        raise PlanParseError("the plan has no stages; 'stages' is empty")
    stages, problems = [], []
    for index, raw in enumerate(raw_stages, start=1):
        stage, stage_problems = _read_stage(raw, index, keypoints)
        problems += stage_problems
        if stage is not None:
            stages.append(stage)
    if not problems:
        problems = plan_problems(stages)
    if problems:
        raise PlanParseError("the plan was rejected:\n" + "\n".join(f"- {p}" for p in problems), problems)
    return tuple(stages)


def parse_plan(reply_text: str, keypoints: AnnotatedKeypoints) -> tuple[Stage, ...]:
    """Reply text -> validated stages (see the module docstring for what is rejected)."""
    return stages_from_json(extract_json(reply_text), keypoints)


def plan_problems(stages: Sequence[Stage]) -> list[str]:
    """Sequence-level problems of an otherwise well-formed plan (empty list = fine).

    Tracks what each robot holds: ``grasp``/``grasp_lift`` take a keypoint into an empty gripper
    (or re-grasp the one held), ``lift``/``hold``/``release`` need that keypoint held, ``scoop``
    and interaction stages need the robot to hold the rigid object. A plan needs at least one
    interaction stage.
    """
    problems = []
    if not stages:
        return ["the plan has no stages"]
    held: dict[str, tuple[str, int] | None] = {robot: None for robot in ROBOTS}
    for index, stage in enumerate(stages, start=1):
        label = f"stage {index} ({stage.name!r})"
        holding = held[stage.robot]
        if isinstance(stage, InteractionStage):
            if holding is None or holding[0] != "rigid":
                what = "nothing" if holding is None else f"{holding[0]} keypoint {holding[1]}"
                problems.append(
                    f"{label}: robot {stage.robot} must hold the rigid object to perform the interaction "
                    f"but holds {what}; add a grasp stage on a rigid keypoint first"
                )
            continue
        target = (stage.object, stage.keypoint_id)
        if stage.operation in GRASPING_OPERATIONS:
            if holding is not None and holding != target:
                problems.append(
                    f"{label}: robot {stage.robot} already holds {holding[0]} keypoint {holding[1]} and "
                    f"cannot grasp keypoint {stage.keypoint_id} without releasing it first"
                )
            held[stage.robot] = target
        elif stage.operation in OPERATIONS_NEEDING_HELD_KEYPOINT:
            if holding != target:
                what = "nothing" if holding is None else f"{holding[0]} keypoint {holding[1]}"
                problems.append(
                    f"{label}: robot {stage.robot} cannot {stage.operation} keypoint {stage.keypoint_id}: "
                    f"it holds {what}"
                )
            if stage.operation == "release":
                held[stage.robot] = None
        elif stage.operation in OPERATIONS_NEEDING_HELD_RIGID:
            if stage.object != "rigid":
                problems.append(f"{label}: {stage.operation} needs a rigid keypoint (the tool), got a deformable one")
            if holding is None or holding[0] != "rigid":
                problems.append(
                    f"{label}: robot {stage.robot} must hold the rigid tool to {stage.operation}; "
                    "grasp a rigid keypoint first"
                )
    if not any(isinstance(s, InteractionStage) for s in stages):
        problems.append("the plan has no interaction stage (rigid-deformable contact); at least one is required")
    return problems
