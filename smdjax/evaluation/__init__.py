"""The paper's experiments: methods x tasks x instances, with intervals, tables and figures.

``python experiments/evaluate.py`` calls :func:`evaluate_from_config`, which

1. builds the methods (:mod:`.methods`: named episode-config overrides, checked against the
   episode switches before any simulation) and the cells of the suite (``single``: the chosen
   methods on one task; ``paper``: the baseline table on every task and the ablation table on
   racket and hanger);
2. runs every (method, task, seed) not stored yet (:mod:`.harness`: one JSON per episode, written
   atomically as it finishes; Ray fan-out; a lost worker loses only its episode; with ``eval.batch``
   > 1, each cell's episodes run that many at a time as one batched episode, :mod:`smdjax.batched`);
3. aggregates (:mod:`.report`): ``results.json`` (``methods -> name -> {episodes, successes, ci95,
   ..., tasks -> task -> cell}``), ``tables.md``, ``success_rates.png``, and one success and one
   failure GIF per cell (``eval.replay_gifs``: drawn for the cells that ran without GIFs by
   replaying one stored episode of each kind, :func:`.harness.replay_for_gifs`); with
   ``suite=paper`` it rewrites the generated section of docs/results.md,
   which it refuses unless every episode used a held-out seed.

Seeds: ``first_seed .. first_seed + episodes - 1`` for every cell (the same instances for every
method); the demonstration is the config's ``demo.seed``. Episodes run seed by seed (every cell of a seed
before the next seed), so a run cut short has covered every cell alike.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ..io import write_json_atomic
from .baselines import dense_all_correspondences, generic_sparse_correspondences
from .harness import EpisodeSpec, EpisodeStore, execute, make_specs, replay_for_gifs, run_episodes
from .methods import SWITCHES, Method, MethodError, merge, parse_methods, preflight, select
from .report import (
    HELD_OUT_SEEDS_FROM,
    PAPER_ABLATION,
    PAPER_BASELINE,
    ProtocolError,
    aggregate,
    write_docs_section,
)
from .stats import wilson_interval

#: Keys of the evaluation config that are not episode options.
EVALUATION_KEYS = (
    "methods",
    "suite",
    "episodes",
    "first_seed",
    "quick",
    "eval",
    "quick_overrides",
    "quick_task_config",
    "paper",
    "output_dir",
    "hydra",
)
SUITES = ("single", "paper")


class EvaluationError(RuntimeError):
    """The evaluation ran, but some episodes do not count for their method (see results.json)."""


def episode_base(task_config: dict) -> dict:
    """The episode config of one task from its evaluation config: evaluation keys dropped, the
    ``quick`` overrides applied when ``quick`` is set."""
    base = {k: v for k, v in task_config.items() if k not in EVALUATION_KEYS}
    if task_config.get("quick"):
        base = merge(base, task_config.get("quick_overrides") or {})
        tiny = (task_config.get("quick_task_config") or {}).get(base["task"], {})
        base = merge(base, {"task_config": tiny})
    return base


def suite_cells(cfg: dict, methods: dict[str, Method]) -> dict[str, list[str]]:
    """``task -> [method names]`` of the suite (see module docstring)."""
    suite = cfg.get("suite", "single")
    if suite not in SUITES:
        raise ValueError(f"suite must be one of {SUITES}, got {suite!r}")
    ev = cfg.get("eval") or {}
    if suite == "single":
        names = list(select(methods, ev.get("methods")))
        return {task: names for task in (ev.get("tasks") or [cfg["task"]])}
    cells: dict[str, list[str]] = {}
    for table in ("baseline", "ablation"):
        spec = cfg["paper"][table]
        names = list(select(methods, spec["methods"]))
        for task in spec["tasks"]:
            cells.setdefault(task, [])
            cells[task] += [n for n in names if n not in cells[task]]
    return cells


def tables_markdown(results: dict, cfg: dict, methods: dict[str, Method], cells: dict[str, list[str]]) -> str:
    """The markdown tables of an evaluation (baselines, ablations, generalisation, gradient vs sampling)."""
    from . import report

    labels = {n: m.label for n, m in methods.items()}
    ran = {m for names in cells.values() for m in names}
    order = [n for n in methods if n in ran]
    baseline = [n for n in order if methods[n].group == "baseline"]
    ablation = [n for n in order if methods[n].group == "ablation" or n == "ours"]
    tasks = list(cells)
    ablation_tasks = [t for t in tasks if any(methods[n].group == "ablation" for n in cells[t])]
    command = "python experiments/evaluate.py " + (
        "suite=paper" if cfg.get("suite") == "paper" else f"task={cfg['task']}"
    )
    counts = sorted({c["episodes"] for m in results["methods"].values() for c in m.get("tasks", {}).values()})
    stored = (
        "-".join(str(n) for n in (counts[0], counts[-1]) if counts)
        if len(counts) > 1
        else str(counts[0] if counts else 0)
    )
    parts = [
        f"_Generated by `{command}`: {stored} episode(s) per cell stored of {cfg['episodes']} asked, "
        f"first seed {cfg['first_seed']}._"
    ]
    parts.append(report.caption(results))
    if baseline:
        parts += ["### Baselines", report.baseline_table(results, baseline, tasks, labels)]
    if ablation_tasks and len(ablation) > 1:
        parts += ["### Ablations", report.ablation_table(results, ablation, ablation_tasks, labels)]
    if "ours" in ran:
        parts += ["### Generalisation to novel instances (ours)", report.generalisation_table(results, tasks)]
    work = [n for n in ("ours", "sampling") if n in ran]
    if work:
        parts += ["### Gradient vs sampling: work per episode", report.work_table(results, work, tasks, labels)]
    return "\n\n".join(parts) + "\n"


def _episode_specs(cfg: dict, methods: dict[str, Method], cells: dict, task_configs: dict, seeds) -> list:
    """Specs of every cell, each method checked against the episode switches first."""
    missing = [t for t in cells if t not in task_configs]
    if missing:
        raise ValueError(f"no task config composed for tasks {missing}")
    specs = []
    for task, names in cells.items():
        chosen = {n: methods[n] for n in names}
        base = episode_base(task_configs[task])
        preflight(chosen, base)
        specs += make_specs(chosen, {task: base}, seeds)
    # seed-major (stable: cells keep their order within a seed), so a run cut short covers every cell
    return sorted(specs, key=lambda spec: spec.seed)


def _write_outputs(out: Path, results: dict, cfg: dict, methods: dict[str, Method], cells: dict) -> str:
    """results.json, tables.md and success_rates.png; returns the tables' markdown."""
    from . import report

    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "results.json", results)
    markdown = tables_markdown(results, cfg, methods, cells)
    (out / "tables.md").write_text(markdown)
    ran = [n for n in methods if any(n in names for names in cells.values())]
    report.bar_chart(results, ran, list(cells), {n: m.label for n, m in methods.items()}, out / "success_rates.png")
    return markdown


def evaluate_from_config(
    cfg: dict,
    task_configs: dict[str, dict],
    episode_fn: Callable | None = None,
    progress: bool = True,
    batch_fn: Callable | None = None,
) -> dict:
    """Run (or resume) an evaluation and write its outputs; see the module docstring.

    Args:
      cfg: the evaluation config (experiments/conf/evaluate.yaml, resolved to a dict).
      task_configs: ``task -> that task's evaluation config`` (the same config composed with
        ``task=<task>``, so each task has its own defaults); must cover the suite's tasks.
      episode_fn: episode function of :mod:`.harness` (default: the main job's episode).
      batch_fn: with ``eval.batch > 1``, the batch function of :mod:`.harness` (default: the main
        job's episodes as one batched episode, :func:`smdjax.batched.run_batched_episodes`).

    Returns:
      The aggregate (``results.json``).

    Raises:
      MethodError: before any simulation, a method needs a switch the episode config ignores.
      ProtocolError: ``suite=paper`` asked to write docs from seeds that are not held out.
      EvaluationError: after writing the outputs, when some episodes did not run their method.
    """
    from . import report

    methods = parse_methods(cfg["methods"])
    cells = suite_cells(cfg, methods)
    ev = cfg.get("eval") or {}
    seeds = range(int(cfg["first_seed"]), int(cfg["first_seed"]) + int(cfg["episodes"]))
    write_docs = cfg.get("suite") == "paper" if ev.get("write_docs") is None else bool(ev["write_docs"])
    if write_docs and report.seed_set(seeds) != "held_out":
        raise ProtocolError(
            f"refusing to write {ev.get('docs')}: reported tables come from held-out seeds (>= "
            f"{HELD_OUT_SEEDS_FROM}), this run uses {seeds.start}-{seeds.stop - 1}"
        )
    specs = _episode_specs(cfg, methods, cells, task_configs, seeds)
    out = Path(cfg["output_dir"])
    store = EpisodeStore(out, rerun_stale=bool(ev.get("rerun_stale", False)))
    if ev.get("run", True):
        gifs = report.GifKeeper(out) if ev.get("gifs", True) else None
        workers, address = int(ev.get("workers", 0)), ev.get("address")
        batch = {"batch": ev.get("batch", 1), "batch_fn": batch_fn}
        records = run_episodes(specs, methods, store, workers, address, episode_fn, gifs, progress, **batch)
    else:
        records = [r for r in (store.load(s) for s in specs) if r is not None]
    replays = None
    if ev.get("replay_gifs", False):
        run_options = {"workers": int(ev.get("workers", 0)), "address": ev.get("address"), "progress": progress}
        gifs = report.GifKeeper(out)
        replays = replay_for_gifs(specs, records, methods, out, gifs, episode_fn=episode_fn, **run_options)
    results = aggregate(records, {n: m.label for n, m in methods.items()})
    if replays is not None:
        results["gif_replays"] = replays
    results["run"] = {
        "suite": cfg.get("suite", "single"),
        "episodes_per_cell": int(cfg["episodes"]),
        "first_seed": seeds.start,
        "quick": bool(cfg.get("quick")),
        "cells": cells,
        "stored_episodes": len(records),
        "planned_episodes": len(specs),
    }
    markdown = _write_outputs(out, results, cfg, methods, cells)
    if write_docs:
        write_docs_section(ev["docs"], markdown, results)
    if results["invalid_episodes"]:
        first = results["invalid_episodes"][0]
        raise EvaluationError(
            f"{len(results['invalid_episodes'])} episodes did not run their method and are not counted "
            f"(first: {first['id']}: {first['reason']}); see {out / 'results.json'}"
        )
    return results


__all__ = [
    "SWITCHES",
    "EpisodeSpec",
    "EpisodeStore",
    "EvaluationError",
    "Method",
    "MethodError",
    "PAPER_ABLATION",
    "PAPER_BASELINE",
    "ProtocolError",
    "aggregate",
    "dense_all_correspondences",
    "episode_base",
    "evaluate_from_config",
    "execute",
    "generic_sparse_correspondences",
    "make_specs",
    "parse_methods",
    "preflight",
    "replay_for_gifs",
    "run_episodes",
    "suite_cells",
    "tables_markdown",
    "wilson_interval",
    "write_docs_section",
]
