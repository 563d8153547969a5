"""One validation step for a whole run config, before any simulation or compilation.

:func:`validate_episode_config` checks an :class:`~smdjax.pipeline.EpisodeConfig` against the
rule table :data:`EPISODE_RULES` (option path as the user writes it -> the config attribute ->
the check), the cross-option rules :data:`CROSS_RULES`, and the task config
(:func:`validate_task_config`: unknown keys, ranges, counts, mesh specs). The first violation
raises :class:`~smdjax.errors.ConfigError`, whose message names the option, the value and what
is allowed::

    optim.steps=0 is not allowed: optim.steps must be an integer >= 1

Adding an option: add a :class:`Rule` to the table in :func:`_episode_rules` (a rule between
options to :data:`CROSS_RULES`, a task option pattern to :data:`TASK_CONFIG_RULES`) with one of
the check factories below (:func:`integer`, :func:`number`, :func:`choice`, :func:`value_range`,
:func:`optional`, ...). A rule whose attribute the config does not have is skipped, so a rule may
name an option before :class:`~smdjax.pipeline.EpisodeConfig` has it.

The runner (``smdjax.runner``) calls this before the episode; notebooks may call it themselves.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math
import numbers
import os
from collections.abc import Callable, Mapping
from typing import Any

from .errors import ConfigError

# --------------------------------------------------------------------------------------------
# Checks: a test of one value and the words that say what is allowed
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Check:
    """``test(value) -> bool`` and ``allowed``, the allowed values in words (for the error)."""

    test: Callable[[Any], bool]
    allowed: str

    def __call__(self, value) -> bool:
        try:
            return bool(self.test(value))
        except (TypeError, ValueError):
            return False


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(float(value))


def _bounds_text(lo, hi, lo_open: bool = False, hi_open: bool = False) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi}"
    return ""


def _within(value, lo, hi, lo_open: bool, hi_open: bool) -> bool:
    if lo is not None and (value <= lo if lo_open else value < lo):
        return False
    return not (hi is not None and (value >= hi if hi_open else value > hi))


def integer(lo: int | None = None, hi: int | None = None) -> Check:
    """An integer in ``[lo, hi]`` (either bound may be None)."""
    text = "an integer" + (" " + _bounds_text(lo, hi) if lo is not None or hi is not None else "")
    return Check(lambda v: _is_int(v) and _within(v, lo, hi, False, False), text)


def number(lo: float | None = None, hi: float | None = None, lo_open: bool = False, hi_open: bool = False) -> Check:
    """A finite real number within the bounds (``lo_open``: strictly above ``lo``)."""
    bounds = _bounds_text(lo, hi, lo_open, hi_open)
    text = "a finite number" + (" " + bounds if bounds else "")
    return Check(lambda v: _is_real(v) and _within(float(v), lo, hi, lo_open, hi_open), text)


def positive() -> Check:
    """A finite number > 0."""
    return number(0.0, lo_open=True)


def choice(*values) -> Check:
    """One of ``values``."""
    return Check(lambda v: v in values, "one of " + ", ".join(repr(v) for v in values))


def boolean() -> Check:
    return Check(lambda v: isinstance(v, bool), "true or false")


def optional(check: Check) -> Check:
    """None (null) or a value passing ``check``."""
    return Check(lambda v: v is None or check(v), f"null or {check.allowed}")


def number_list(length: int, item: Check | None = None) -> Check:
    """A list of ``length`` values, each passing ``item`` (default: a finite number)."""
    item = item or number()
    return Check(
        lambda v: isinstance(v, (list, tuple)) and len(v) == length and all(item(x) for x in v),
        f"a list of {length} values, each {item.allowed}",
    )


def value_range(lo: float | None = None, hi: float | None = None, integral: bool = False) -> Check:
    """A range ``[low, high]`` with ``low <= high``, both within ``[lo, hi]`` (a fixed number is
    also accepted where the sampler takes one, see :func:`smdjax.tasks.common.sample_ranges`)."""
    item = integer(lo, hi) if integral else number(lo, hi)

    def test(v) -> bool:
        if item(v):
            return True
        return isinstance(v, (list, tuple)) and len(v) == 2 and item(v[0]) and item(v[1]) and v[0] <= v[1]

    return Check(test, f"a range [low, high] with low <= high, each {item.allowed}")


def existing_file() -> Check:
    return Check(lambda v: isinstance(v, (str, os.PathLike)) and os.path.isfile(v), "the path of an existing file")


# --------------------------------------------------------------------------------------------
# Episode options
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Rule:
    """``option``: the user's dotted path (``"optim.steps"``); ``attribute``: the dotted path in
    :class:`~smdjax.pipeline.EpisodeConfig` (``"optim.steps"``, ``"tau"``); ``check``."""

    option: str
    attribute: str
    check: Check


def _sparse_ranges():
    from . import sparse

    return sparse.RIGID_KEYPOINT_RANGE, sparse.SPARSE_PAIR_RANGE


def _episode_rules() -> tuple[Rule, ...]:
    from .agent import DIRECTIONAL_TARGETS, POSITIONAL_TARGETS
    from .planning import PLANNER_CHOICES
    from .sim import available_backends
    from .tasks import registered_tasks

    (r_lo, r_hi), (s_lo, s_hi) = _sparse_ranges()
    return (
        Rule("task", "task", choice(*registered_tasks())),
        Rule("seed", "seed", integer(0)),
        Rule("demo.seed", "demo_seed", integer(0)),
        Rule("demo.transfer", "transfer", choice("template", "dense")),
        Rule("sim.backend", "backend", choice(*available_backends())),
        Rule("planner", "planner", choice(*PLANNER_CHOICES)),
        Rule("observation.seed", "observation_seed", integer(0)),
        Rule("sparse.num_rigid_keypoints", "num_rigid_keypoints", integer(r_lo, r_hi)),
        Rule("sparse.tau", "tau", positive()),
        Rule("sparse.num_pairs", "num_pairs", integer(s_lo, s_hi)),
        Rule("sparse.selection", "sparse_selection", choice("c_sparse", "generic", "dense_all")),
        Rule("sparse.directional_target", "directional_target", choice(*DIRECTIONAL_TARGETS)),
        Rule("sparse.positional_target", "positional_target", choice(*POSITIONAL_TARGETS)),
        Rule("closed_loop.horizon_frames", "horizon_frames", integer(1)),
        Rule("closed_loop.chunk_frames", "chunk_frames", integer(1)),
        Rule("closed_loop.lift_frames", "lift_frames", integer(1)),
        Rule("grasp_count", "grasp_count", integer(1)),
        Rule("optim.steps", "optim.steps", integer(1)),
        Rule("optim.replan_steps", "optim.replan_steps", integer(1)),
        Rule("optim.learning_rate", "optim.learning_rate", positive()),
        Rule("optim.final_learning_rate", "optim.final_learning_rate", positive()),
        Rule("optim.num_waypoints", "optim.num_waypoints", integer(1)),
        Rule("optim.restarts", "optim.restarts", integer(1)),
        Rule("optim.smoothing_std", "optim.smoothing_std", number(0.0)),
        Rule("optim.clip_norm", "optim.clip_norm", positive()),
        Rule("optim.w_pos", "optim.w_pos", number(0.0)),
        Rule("optim.w_ori", "optim.w_ori", number(0.0)),
        Rule("optim.w_smooth", "optim.w_smooth", number(0.0)),
        Rule("optim.w_table", "optim.w_table", number(0.0)),
        Rule("optim.w_reach", "optim.w_reach", number(0.0)),
        Rule("optim.table_clearance", "optim.table_clearance", number()),
        Rule("optim.seed", "optim.seed", integer(0)),
        Rule("optim.max_nonfinite", "optim.max_nonfinite", integer(0)),
        Rule("optim.through_simulation", "optim.through_simulation", boolean()),
        Rule("optim.reachability", "optim.reachability", boolean()),
        Rule("optim.initial_guess", "optim.initial_guess", choice("stay", "kabsch")),
        Rule("optim.arm_base_pose", "optim.arm_base_pose", optional(number_list(7))),
        Rule("optim.method", "optim.method", choice("gradient", "cem", "rekep")),
        Rule("optim.cem_elite_fraction", "optim.cem_elite_fraction", number(0.0, 0.5, lo_open=True)),
        Rule("optim.cem_momentum", "optim.cem_momentum", number(0.0, 1.0, hi_open=True)),
        Rule("optim.cem_std_position", "optim.cem_std_position", positive()),
        Rule("optim.cem_std_rotation", "optim.cem_std_rotation", positive()),
        Rule("optim.cem_min_std", "optim.cem_min_std", positive()),
        Rule("optim.rekep_maxfun", "optim.rekep_maxfun", integer(1)),
        Rule("optim.rekep_maxiter", "optim.rekep_maxiter", integer(1)),
        Rule("optim.rekep_position_margin", "optim.rekep_position_margin", number(0.0)),
        Rule("observation.tracker.iterations", "tracker.iterations", integer(1)),
        Rule("observation.tracker.learning_rate", "tracker.learning_rate", positive()),
        Rule("observation.tracker.max_points", "tracker.max_points", integer(1)),
        Rule("observation.tracker.min_points", "tracker.min_points", integer(1)),
        Rule("observation.tracker.outlier_distance", "tracker.outlier_distance", positive()),
        Rule("observation.tracker.innovation_gate", "tracker.innovation_gate", number(0.0)),
        Rule("observation.tracker.dense", "tracker.dense", choice("off", "report", "anchor")),
        Rule("observation.tracker.keypoints", "tracker.keypoints", choice("dense", "generic")),
        *(
            Rule(f"observation.tracker.{w}", f"tracker.{w}", number(0.0))
            for w in ("w_data", "w_model", "w_edge", "w_prior", "w_anchor", "w_dense", "tangential_weight")
        ),
        Rule("dense.checkpoint", "dense_checkpoint", optional(Check(lambda v: isinstance(v, str), "a path"))),
    )


EPISODE_RULES: tuple[Rule, ...] = ()
"""The rule table (filled on first use: building it imports the task and backend registries)."""


def episode_rules() -> tuple[Rule, ...]:
    """:data:`EPISODE_RULES`, built on first use."""
    global EPISODE_RULES
    if not EPISODE_RULES:
        EPISODE_RULES = _episode_rules()
    return EPISODE_RULES


_MISSING = object()


def _get(config, attribute: str):
    value = config
    for part in attribute.split("."):
        value = value.get(part, _MISSING) if isinstance(value, Mapping) else getattr(value, part, _MISSING)
        if value is _MISSING:
            return _MISSING
    return value


def validate_option(option: str, value) -> None:
    """Check one option by its user path (``"sparse.tau"``) against its rule in :data:`EPISODE_RULES`."""
    for rule in episode_rules():
        if rule.option == option:
            if not rule.check(value):
                raise ConfigError(option, value, rule.check.allowed)
            return
    raise KeyError(f"no validation rule for option {option!r}")


def _chunk_within_horizon(config):
    if config.chunk_frames > config.horizon_frames:
        return (
            "closed_loop.chunk_frames",
            config.chunk_frames,
            f"<= closed_loop.horizon_frames ({config.horizon_frames})",
        )
    return None


def _tracker_points(config):
    t = config.tracker
    if t.min_points > t.max_points:
        return "observation.tracker.min_points", t.min_points, f"<= observation.tracker.max_points ({t.max_points})"
    return None


def _final_rate_below_start(config):
    o = config.optim
    if o.final_learning_rate > o.learning_rate:
        return "optim.final_learning_rate", o.final_learning_rate, f"<= optim.learning_rate ({o.learning_rate})"
    return None


def _vlm_endpoint_configured(config):
    if config.planner != "vlm":
        return None
    from .planning import VLMConfigError, resolve_vlm_config

    try:
        resolve_vlm_config({})
    except VLMConfigError as err:
        return "planner", config.planner, f"used with a configured endpoint ({err})"
    return None


CROSS_RULES: tuple[Callable, ...] = (
    _chunk_within_horizon,
    _tracker_points,
    _final_rate_below_start,
    _vlm_endpoint_configured,
)
"""Rules between options: ``rule(config) -> (option, value, allowed) | None``."""


def validate_episode_config(config, check_files: bool = True) -> None:
    """Check every option of ``config`` (an :class:`~smdjax.pipeline.EpisodeConfig`) and its task
    config; raise :class:`~smdjax.errors.ConfigError` at the first violation.

    Args:
      config: the episode's options.
      check_files: also check that the files the config names exist (user meshes) and, when the
        episode uses the dense model, that its checkpoint loads and matches its checksum
        (:func:`check_dense_checkpoint`).
    """
    for rule in episode_rules():
        value = _get(config, rule.attribute)
        if value is not _MISSING and not rule.check(value):
            raise ConfigError(rule.option, value, rule.check.allowed)
    for rule in CROSS_RULES:
        problem = rule(config)
        if problem is not None:
            raise ConfigError(*problem)
    _validate_cameras(config.cameras)
    validate_task_config(config.task, config.task_config, check_files=check_files)
    if check_files and uses_dense_model(config):
        check_dense_checkpoint(getattr(config, "dense_checkpoint", None))


def _validate_cameras(cameras: Mapping) -> None:
    from . import observe

    try:
        observe.cameras_from_config(dict(cameras or {}))
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError("observation.cameras", dict(cameras or {}), f"a valid camera config ({err})") from None


def uses_dense_model(config) -> bool:
    """Whether the episode loads the dense model: the agent's dense tracking, or the dense transfer
    of keypoints to a novel instance."""
    tracked = config.tracker.dense != "off"
    transferred = config.transfer == "dense" and config.seed != config.demo_seed
    return tracked or transferred


def check_dense_checkpoint(path: str | os.PathLike | None, option: str = "dense.checkpoint") -> None:
    """Load and verify the dense checkpoint at ``path`` (None: the committed one). A missing,
    corrupt (checksum) or mismatched checkpoint raises :class:`ConfigError`. A checkpoint folder
    whose files are unchanged since it was verified (same sizes and modification times) is not
    loaded again (an episode validated by the runner and again by the pipeline loads it once)."""
    from .dense import CheckpointError, load_model
    from .dense.checkpoint import DEFAULT_CHECKPOINT

    folder = os.fspath(DEFAULT_CHECKPOINT if path is None else path)
    try:
        stamp = tuple((e.name, e.stat().st_size, e.stat().st_mtime_ns) for e in sorted(os.scandir(folder), key=str))
    except OSError:
        stamp = None
    if stamp is not None and _VERIFIED_CHECKPOINTS.get(folder) == stamp:
        return
    try:
        load_model(path)
    except CheckpointError as err:
        shown = None if path is None else os.fspath(path)
        raise ConfigError(option, shown, f"a readable, verified checkpoint: {err}") from None
    if stamp is not None:
        _VERIFIED_CHECKPOINTS[folder] = stamp


_VERIFIED_CHECKPOINTS: dict[str, tuple] = {}


# --------------------------------------------------------------------------------------------
# Task configs
# --------------------------------------------------------------------------------------------

TASK_CONFIG_RULES: tuple[tuple[str, Check], ...] = (
    ("seed", integer(0)),
    ("cell_size", positive()),
    ("grasp_count", integer(1)),
    ("initial_deformation.settle_frames", integer(0)),
    ("*_frames", integer(1)),
    ("frames.*", integer(1)),
    ("peanut_count", value_range(1, integral=True)),
    ("peanut_radius", positive()),
    ("peanut_mass", positive()),
    ("scale_range", value_range(0.0)),
    ("*_ranges.*", value_range()),
    ("physics.substeps", integer(1)),
    ("physics.frame_dt", positive()),
    ("physics.particle_mass", positive()),
    ("physics.particle_radius", positive()),
    ("physics.*stiffness", number(0.0)),
    ("physics.contact_damping", number(0.0)),
    ("physics.friction", number(0.0)),
    ("success.*fraction", number(0.0, 1.0)),
    ("success.*_deg", number(0.0, 180.0)),
    ("success.tolerance", number(0.0)),
    ("success.*", number(0.0)),
)
"""Task-config rules: ``(pattern over the dotted key, check)``; the first matching pattern
applies. Keys no pattern matches are checked by the type of their default (a number stays a
number, a ``[low, high]`` default takes a range, a string a string)."""

MESH_KEYS = ("rigid_mesh", "deformable_mesh")


def _default_check(default) -> Check | None:
    if isinstance(default, bool):
        return boolean()
    if isinstance(default, numbers.Integral):
        return integer()
    if isinstance(default, numbers.Real):
        return number()
    if isinstance(default, str):
        return Check(lambda v: isinstance(v, str), "a string")
    if isinstance(default, (list, tuple)) and len(default) == 2 and all(_is_real(v) for v in default):
        return value_range()
    if isinstance(default, (list, tuple)) and default and all(_is_real(v) for v in default):
        return number_list(len(default))
    return None


def _rule_for(path: str, default) -> Check | None:
    for pattern, check in TASK_CONFIG_RULES:
        if fnmatch.fnmatchcase(path, pattern):
            return check
    return _default_check(default)


def _check_tree(prefix: str, value: Mapping, defaults: Mapping) -> None:
    if not isinstance(value, Mapping):
        raise ConfigError(prefix.rstrip("."), value, f"a mapping with keys {sorted(defaults)}")
    for key, item in value.items():
        path = f"{prefix}{key}"
        if key not in defaults:
            raise ConfigError(path, item, f"a known option: unknown key {key!r}; known: {sorted(defaults)}")
        default = defaults[key]
        if isinstance(default, Mapping) and default:
            _check_tree(f"{path}.", item, default)
            continue
        check = _rule_for(path[len("task_config.") :], default)
        if check is not None and not check(item):
            raise ConfigError(path, item, check.allowed)


def _subtype_check(task_name: str) -> Check | None:
    if task_name != "racket":
        return None
    from .scenes.racket import SUBTYPES

    return choice(*sorted(SUBTYPES))


def validate_task_config(task_name: str, task_config: Mapping | None, check_files: bool = True) -> None:
    """Check ``task_config`` (overrides of the task's ``DEFAULT_CONFIG``) before the task is built.

    Unknown keys are rejected at any depth (by name, with the known ones); values follow
    :data:`TASK_CONFIG_RULES` or the type of their default; ``initial_deformation`` follows
    :data:`smdjax.tasks.initial_state.DEFAULT_DEFORMATION`; ``rigid_mesh`` / ``deformable_mesh``
    follow :func:`smdjax.meshes.check_mesh_spec` (keys, units, axes, regions, the file exists).
    """
    from .meshes import MeshError, check_mesh_spec
    from .tasks import get_task
    from .tasks.initial_state import DEFAULT_DEFORMATION, KINDS

    defaults = dict(get_task(task_name).default_config())
    config = dict(task_config or {})
    deformation = config.pop("initial_deformation", None)
    mismatch = config.pop("physics_mismatch", None)
    meshes = {k: config.pop(k) for k in MESH_KEYS if k in config}
    subtype = _subtype_check(task_name)
    if subtype is not None and "subtype" in config and not subtype(config["subtype"]):
        raise ConfigError("task_config.subtype", config["subtype"], subtype.allowed)
    _check_tree("task_config.", config, {k: v for k, v in defaults.items() if k not in MESH_KEYS})
    if deformation is not None:
        if isinstance(deformation, Mapping) and "kind" in deformation and deformation["kind"] not in KINDS:
            raise ConfigError("task_config.initial_deformation.kind", deformation["kind"], choice(*KINDS).allowed)
        _check_tree("task_config.initial_deformation.", deformation, DEFAULT_DEFORMATION)
    if mismatch is not None:
        from .world import physics_options

        try:
            physics_options({"physics_mismatch": mismatch})
        except ValueError as err:
            raise ConfigError("task_config.physics_mismatch", mismatch, str(err).split(": ", 1)[-1]) from None
    for key, spec in meshes.items():
        try:
            kind = "rigid" if key == "rigid_mesh" else "deformable"
            check_mesh_spec(spec, kind, check_file=check_files)
        except MeshError as err:
            raise ConfigError(f"task_config.{key}", spec, f"a valid {kind} mesh spec ({err})") from None
