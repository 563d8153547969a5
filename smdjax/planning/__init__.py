"""Stage decomposition (paper section 4.A and appendix "Querying Vision-Language Model").

``make_planner(config)`` returns a planner with

    planner.plan(task_description, keypoints, images) -> PlanResult(stages, planner_name, raw_reply)

* ``"offline"``: resolves the task's stage data (``scenes/stages/<task>.json``) against the annotated
  keypoints. The default when no endpoint is configured; never touches the network.
* ``"vlm:<model>"``: asks an OpenAI-compatible vision-language endpoint (prompt in
  :mod:`~smdjax.planning.prompt`, reply checked by :mod:`~smdjax.planning.parser`, one retry with
  the rejection message).

Config (a mapping, e.g. the ``planner`` node of the run config)::

    planner: auto            # "auto" (VLM if an endpoint is configured, else offline) | "offline" | "vlm"
    task: racket             # which stage data the offline planner reads
    stage_data: {...}        # or the stage data itself (a dict in the scenes/stages schema, or its
                             # "stages" list alone, e.g. TaskInstance.stages)
    vlm: {base_url: ..., model: ..., api_key: ..., timeout_s: 60, max_retries: 2}

The ``vlm`` entries fall back to ``SMDJAX_VLM_BASE_URL``, ``SMDJAX_VLM_MODEL``,
``SMDJAX_VLM_API_KEY``. See ``docs/planning.md``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Protocol

from .client import (
    ENV_API_KEY,
    ENV_BASE_URL,
    ENV_MODEL,
    ChatClient,
    VLMConfig,
    VLMConfigError,
    VLMConnectionError,
    VLMError,
    VLMHTTPError,
    VLMPlanner,
    VLMResponseError,
    VLMTimeoutError,
    endpoint_configured,
    resolve_vlm_config,
)
from .keypoints import (
    AnnotatedKeypoints,
    add_region_anchors,
    build_annotated_keypoints,
    deformable_regions_from_particles,
    keypoint_regions_from_point_regions,
)
from .offline import (
    STAGE_DATA_SCHEMA,
    OfflinePlanner,
    StageData,
    StageDataError,
    StageResolutionError,
    load_stage_data,
    parse_stage_data,
    resolve_stage_data,
    stage_data_tasks,
)
from .parser import PlanParseError, parse_plan, plan_problems
from .prompt import build_prompt
from .stages import (
    AUXILIARY_OPERATIONS,
    AuxiliaryStage,
    InteractionStage,
    PlanningError,
    PlanResult,
    Stage,
)

PLANNER_CHOICES = ("auto", "offline", "vlm")
_CONFIG_KEYS = {"planner", "task", "stage_data", "vlm"}


class Planner(Protocol):
    name: str

    def plan(self, task_description: str, keypoints: AnnotatedKeypoints, images=()) -> PlanResult: ...


def _offline_planner(config: Mapping) -> OfflinePlanner:
    stage_data = config.get("stage_data")
    if isinstance(stage_data, StageData):
        return OfflinePlanner(stage_data)
    if isinstance(stage_data, (list, tuple)):  # a bare stage list, e.g. TaskInstance.stages
        task = str(config.get("task") or "config")
        stage_data = {
            "schema": STAGE_DATA_SCHEMA,
            "task": task,
            "description": task,
            "stages": list(stage_data),
        }
    if stage_data is not None:
        return OfflinePlanner(parse_stage_data(dict(stage_data), source="config stage_data"))
    task = config.get("task")
    if not task:
        raise PlanningError(
            "the offline planner needs the task name (config 'task', e.g. 'racket') or 'stage_data'; "
            f"tasks with stage data: {stage_data_tasks()}"
        )
    return OfflinePlanner.for_task(str(task))


def make_planner(config: Mapping | None = None, environ: Mapping[str, str] | None = None) -> Planner:
    """Build the planner the config asks for (see the module docstring).

    Args:
      config: planner config; ``None`` means ``{"planner": "auto"}`` (then an offline plan also
        needs ``task`` or ``stage_data``).
      environ: environment to read ``SMDJAX_VLM_*`` from (default ``os.environ``).

    Raises:
      PlanningError: unknown keys or choice, no task for the offline planner, or (``"vlm"``) an
        endpoint that is not configured (:class:`VLMConfigError`).
    """
    config = dict(config or {})
    environ = os.environ if environ is None else environ
    unknown = sorted(set(config) - _CONFIG_KEYS)
    if unknown:
        raise PlanningError(f"unknown planner config key(s) {unknown}; known keys: {sorted(_CONFIG_KEYS)}")
    choice = str(config.get("planner", "auto"))
    if choice not in PLANNER_CHOICES:
        raise PlanningError(f"planner must be one of {PLANNER_CHOICES}, got {choice!r}")
    vlm_config = dict(config.get("vlm") or {})
    if choice == "vlm" or (choice == "auto" and endpoint_configured(vlm_config, environ)):
        return VLMPlanner.from_config(vlm_config, environ)
    return _offline_planner(config)


__all__ = [
    "AUXILIARY_OPERATIONS",
    "ENV_API_KEY",
    "ENV_BASE_URL",
    "ENV_MODEL",
    "AnnotatedKeypoints",
    "AuxiliaryStage",
    "ChatClient",
    "InteractionStage",
    "OfflinePlanner",
    "PlanParseError",
    "PlanResult",
    "Planner",
    "PlanningError",
    "Stage",
    "StageData",
    "StageDataError",
    "StageResolutionError",
    "VLMConfig",
    "VLMConfigError",
    "VLMConnectionError",
    "VLMError",
    "VLMHTTPError",
    "VLMPlanner",
    "VLMResponseError",
    "VLMTimeoutError",
    "add_region_anchors",
    "build_annotated_keypoints",
    "build_prompt",
    "deformable_regions_from_particles",
    "endpoint_configured",
    "keypoint_regions_from_point_regions",
    "load_stage_data",
    "make_planner",
    "parse_plan",
    "parse_stage_data",
    "plan_problems",
    "resolve_stage_data",
    "resolve_vlm_config",
    "stage_data_tasks",
]
