"""Methods of the evaluation: named sets of episode-config overrides, and the switches they turn.

A method is ``{"label", "group", "overrides"}`` (one file per method in experiments/conf/method/);
``overrides`` is a nested dict merged into the episode config (the main job's, see
experiments/conf/config.yaml), so every method runs on the same instances, observations and
execution and differs only where it says. The episode-side switches the methods rely on are listed
once, in :data:`SWITCHES`:

* ``optim.method``: gradient | cem | rekep, the optimiser of the interaction stages
  (:func:`smdjax.optim.get_optimizer`);
* ``sparse.selection``: c_sparse | generic | dense_all, which keypoint pairs constrain a stage
  (:mod:`smdjax.evaluation.baselines`);
* ``observation.tracker.keypoints``: dense | generic, which keypoint tracker anchors the belief
  (C_dense's, or :class:`smdjax.features.GenericKeypointTracker`);
* ``sparse.directional_target``, ``sparse.positional_target``: parallel | demonstration and
  zero | demonstration, the targets of c_ori and c_pos (:mod:`smdjax.costs`);
* ``optim.w_pos``, ``optim.w_ori``: cost weights (0 removes a term);
* ``optim.through_simulation``: true | false, the gradient through the simulated keypoints.

The first value is the full method's ("ours").

Two checks keep a method from silently running as another one: before any simulation,
:func:`preflight` verifies that the episode's config mapping (``smdjax.runner.episode_config``)
reads every switch a method turns (an ignored or rejected key names the method and the switch);
after each episode, a switch marked ``reported`` must come back in ``summary["switches"][key]``
with the value asked for, or the episode is *invalid* (kept out of every rate and named).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Mapping


class MethodError(ValueError):
    """A method cannot be run as configured (unknown key, bad value, switch not wired)."""


@dataclasses.dataclass(frozen=True)
class Switch:
    """An episode-config key a method may turn.

    Attributes:
      key: dotted key in the episode config. values: the allowed values (``None``: any number).
      default: the value of the full method ("ours"). reported: the episode must echo the value it
        used in ``summary["switches"][key]`` (switches the pipeline could otherwise ignore).
      meaning: one line for the docs and error messages.
    """

    key: str
    values: tuple | None
    default: object
    reported: bool
    meaning: str


SWITCHES: dict[str, Switch] = {
    s.key: s
    for s in (
        Switch(
            "optim.method",
            ("gradient", "cem", "rekep"),
            "gradient",
            True,
            "optimiser of the interaction stages (smdjax.optim.get_optimizer)",
        ),
        Switch(
            "sparse.selection",
            ("c_sparse", "generic", "dense_all"),
            "c_sparse",
            True,
            "keypoint pairs: C_sparse, generic-feature pairs or all confident dense pairs (evaluation.baselines)",
        ),
        Switch(
            "observation.tracker.keypoints",
            ("dense", "generic"),
            "dense",
            True,
            "keypoint tracker anchoring the belief: C_dense or FPFH frame-to-frame (smdjax.features)",
        ),
        Switch(
            "sparse.directional_target",
            ("parallel", "demonstration"),
            "parallel",
            True,
            "target of c_ori: parallel keypoint planes (paper) or their demonstrated relative orientation",
        ),
        Switch(
            "sparse.positional_target",
            ("zero", "demonstration"),
            "zero",
            True,
            "target of c_pos: coinciding keypoints (paper) or each pair's demonstrated offset",
        ),
        Switch("optim.w_pos", None, 1.0, False, "weight of the positional cost c_pos"),
        Switch("optim.w_ori", None, 0.1, False, "weight of the directional cost c_ori"),
        Switch(
            "optim.through_simulation",
            (True, False),
            True,
            False,
            "gradient through the simulated deformable keypoints (false: rigid path only)",
        ),
    )
}

#: Method groups: the paper's baseline table and its ablation table.
GROUPS = ("baseline", "ablation")


@dataclasses.dataclass(frozen=True)
class Method:
    """A named method: label (as in tables), group (:data:`GROUPS`), overrides (nested dict)."""

    name: str
    label: str
    group: str
    overrides: dict

    @property
    def switches(self) -> dict:
        """``{switch key: value}`` of the switches this method sets."""
        flat = flatten(self.overrides)
        return {k: v for k, v in flat.items() if k in SWITCHES}


def flatten(tree: Mapping, prefix: str = "") -> dict:
    """``{"a": {"b": 1}} -> {"a.b": 1}`` (dicts only; lists are values)."""
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def merge(base: Mapping, overrides: Mapping) -> dict:
    """A deep copy of ``base`` with ``overrides`` merged in (nested dicts merge, other values replace)."""
    out = copy.deepcopy(dict(base))
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def set_key(tree: Mapping, dotted: str, value) -> dict:
    """A copy of ``tree`` with the dotted key set (intermediate dicts created)."""
    head, _, rest = dotted.partition(".")
    out = copy.deepcopy(dict(tree))
    out[head] = set_key(out.get(head) or {}, rest, value) if rest else value
    return out


def parse_methods(raw: Mapping) -> dict[str, Method]:
    """Methods from the config's ``methods`` mapping (name -> {label, group, overrides}); checks
    every switch value against :data:`SWITCHES`."""
    methods = {}
    for name, spec in raw.items():
        spec = dict(spec or {})
        unknown = set(spec) - {"label", "group", "overrides"}
        if unknown:
            raise MethodError(f"method {name!r}: unknown fields {sorted(unknown)} (known: label, group, overrides)")
        group = spec.get("group", "baseline")
        if group not in GROUPS:
            raise MethodError(f"method {name!r}: group must be one of {GROUPS}, got {group!r}")
        method = Method(str(name), str(spec.get("label", name)), group, dict(spec.get("overrides") or {}))
        for key, value in method.switches.items():
            allowed = SWITCHES[key].values
            if allowed is None and not isinstance(value, int | float):
                raise MethodError(f"method {name!r}: {key} must be a number, got {value!r}")
            if allowed is not None and value not in allowed:
                raise MethodError(f"method {name!r}: {key} must be one of {list(allowed)}, got {value!r}")
        methods[method.name] = method
    return methods


def select(methods: Mapping[str, Method], names) -> dict[str, Method]:
    """The methods named in ``names`` (all when ``None``), in that order."""
    if names is None:
        return dict(methods)
    unknown = [n for n in names if n not in methods]
    if unknown:
        raise MethodError(f"eval.methods: unknown methods {unknown}; known: {sorted(methods)}")
    return {n: methods[n] for n in names}


def preflight(methods: Mapping[str, Method], base_config: Mapping, mapper: Callable | None = None) -> None:
    """Before any simulation: every switch a method turns away from its default must change what
    the episode mapping (``smdjax.runner.validated_episode_config`` unless ``mapper``) builds from
    ``base_config``, compared with the switch at its default.

    Raises:
      MethodError: naming each method and switch the mapping rejects or ignores.
    """
    if mapper is None:
        from ..runner import validated_episode_config as mapper
    problems = []
    for method in methods.values():
        unwired = False
        for key, value in method.switches.items():
            default = SWITCHES[key].default
            if value == default:
                continue
            try:  # each switch alone, so that one unwired switch does not hide the state of another
                turned = mapper(set_key(base_config, key, value))
                untouched = mapper(set_key(base_config, key, default))
            except (ValueError, TypeError, KeyError) as err:  # ConfigError is a ValueError
                problems.append(f"{method.name}: {key}={value!r} is rejected by the episode config ({err})")
                unwired = True
                continue
            if turned == untouched:
                problems.append(f"{method.name}: {key}={value!r} is ignored by the episode config")
                unwired = True
        if not unwired:  # the method's whole config, validated as an episode validates it
            try:
                mapper(merge(base_config, method.overrides))
            except (ValueError, TypeError, KeyError) as err:
                problems.append(f"{method.name}: its episode config is invalid ({err})")
    if problems:
        raise MethodError(
            "these methods cannot run (a switch the pipeline does not wire yet, or a bad option):\n  "
            + "\n  ".join(problems)
            + "\nrun the others with eval.methods=[...] (see smdjax.evaluation.methods.SWITCHES)"
        )


def switch_report_problem(method: Method, summary: Mapping) -> str | None:
    """``None`` if the episode reported every ``reported`` switch the method sets with its value,
    else why the episode does not count for the method."""
    reported = summary.get("switches") or {}
    for key, value in method.switches.items():
        switch = SWITCHES[key]
        if switch.reported and value != switch.default and reported.get(key) != value:
            return (
                f"the episode did not run {key}={value!r} (summary['switches'] has {reported.get(key)!r}): "
                "the pipeline must report the switches it used"
            )
    return None
