"""Episodes of an evaluation: one spec per (method, task, seed), one JSON per finished episode, Ray fan-out.

* :class:`EpisodeSpec`: the full episode config of one method on one instance, with a fingerprint.
* :class:`EpisodeStore`: ``<out>/episodes/<task>/<method>/seed-<seed>.json``, written atomically
  (:func:`smdjax.io.write_json_atomic`) the moment an episode finishes; on a rerun, stored episodes are
  loaded, an unreadable file is named and its episode run again, and a file made with another
  config raises (use another output directory, or ``rerun_stale``).
* :func:`run_episodes`: the episodes not stored yet, in-process (``workers=0``) or one Ray task each
  (``ray.init()`` on ``workers`` local cores, or joining the cluster at ``address``). An exception
  inside an episode is a failure with its module and cause; a worker that dies or is killed loses
  only its episode, recorded as a failure (module ``other``) with Ray's reason, and a rerun runs
  such a lost episode again (:func:`is_lost`: a lost worker is no outcome of the method). A tqdm bar counts
  episodes. With ``batch > 1`` (``eval.batch``) the episodes of one method on one task run ``batch``
  at a time as one batched episode (:func:`smdjax.batched.run_batched_episodes`: one Ray task per
  batch; a lost worker loses its batch's episodes).

An episode function maps the episode config (a plain dict, as Hydra gives it) to an
``EpisodeRecord`` (:func:`smdjax.pipeline.run_episode` behind
:func:`smdjax.runner.validated_episode_config` by default).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import socket
import time
import traceback
from collections.abc import Callable, Iterable
from pathlib import Path

from ..io import ResultFileError, read_json, write_json_atomic
from .methods import Method, switch_report_problem

#: Exception classes whose module of the paper's error breakdown is known (by class name, so the
#: harness imports none of them), for errors that do not carry ``failure_module`` (smdjax.errors).
FAILURE_MODULES = {
    "DegenerateKeypointsError": "sparse",
    "TransferError": "dense",
    "OptimizationError": "optimization",
    "PlanningError": "plan",
    "PlanParseError": "plan",
    "StageDataError": "plan",
    "StageResolutionError": "plan",
}

#: Local Ray's object store [bytes]: episode results are small (a rollout is a few MB at most).
LOCAL_OBJECT_STORE_BYTES = 256 * 1024**2


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """One episode: ``method`` on ``task`` instance ``seed`` with the full episode ``config``.

    ``switches``: the method's switches (checked against the episode's report afterwards).
    """

    method: str
    task: str
    seed: int
    config: dict
    switches: dict

    @property
    def id(self) -> str:
        return f"{self.task}/{self.method}/seed-{self.seed}"

    @property
    def fingerprint(self) -> str:
        text = json.dumps(self.config, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def make_specs(methods: dict[str, Method], task_configs: dict[str, dict], seeds: Iterable[int]) -> list[EpisodeSpec]:
    """Specs of ``methods x tasks x seeds``; ``task_configs[task]`` is that task's base episode config."""
    from .methods import merge

    specs = []
    for task, base in task_configs.items():
        for method in methods.values():
            config = merge(base, method.overrides)
            for seed in seeds:
                specs.append(EpisodeSpec(method.name, task, int(seed), dict(config, seed=int(seed)), method.switches))
    return specs


def _failure_module(err: BaseException) -> str:
    from ..errors import FAILURE_MODULES as KNOWN

    module = getattr(err, "failure_module", None)
    if module in KNOWN:
        return str(module)
    for cls in type(err).__mro__:
        if cls.__name__ in FAILURE_MODULES:
            return FAILURE_MODULES[cls.__name__]
    return "other"


def default_episode(config: dict):
    """The main job's episode: ``run_episode(validated_episode_config(config))``."""
    from ..pipeline import run_episode
    from ..runner import validated_episode_config

    return run_episode(validated_episode_config(config))


def default_batch(configs: list[dict]) -> list:
    """The main job's episodes of ``configs`` as one batch: per config its record or its exception."""
    from ..batched import run_batched_episodes
    from ..runner import validated_episode_config

    return run_batched_episodes([validated_episode_config(c) for c in configs])


def rollout_arrays(record) -> dict | None:
    """What a rollout GIF needs from an episode record (numpy arrays), or ``None``."""
    import numpy as np

    try:
        return {
            "executed_trajectory": np.asarray(record.executed_trajectory, np.float32),
            "executed_poses": np.asarray(record.executed_poses, np.float32),
            "rigid_surface_points": np.asarray(record.instance.scene.rigid.surface_points, np.float32),
        }
    except AttributeError:
        return None


def execute(spec: EpisodeSpec, episode_fn: Callable | None = None) -> dict:
    """Run one episode; never raises for a failure inside it. Returns the episode's result:
    ``{"summary": ..., "rollout": arrays or None, "completed": the episode returned, "worker": {...}}``."""
    t0 = time.perf_counter()
    try:
        outcome = (episode_fn or default_episode)(spec.config)
    except Exception as err:  # a crash is the episode's failure, with its module and cause
        outcome = err
    return _episode_result(spec, outcome, t0)


def execute_batch(specs: list[EpisodeSpec], batch_fn: Callable | None = None) -> list[dict]:
    """Run ``specs`` (one method on one task) as one batched episode; per spec :func:`execute`'s result.
    ``batch_fn(configs) -> [record or exception]`` (default: :func:`default_batch`)."""
    t0 = time.perf_counter()
    try:
        outcomes = list((batch_fn or default_batch)([s.config for s in specs]))
        if len(outcomes) != len(specs):
            raise RuntimeError(f"the batch returned {len(outcomes)} outcomes for {len(specs)} episodes")
    except Exception as err:  # the batch could not run (e.g. a rejected config): each episode fails with it
        outcomes = [err] * len(specs)
    return [_episode_result(spec, outcome, t0) for spec, outcome in zip(specs, outcomes)]


def _episode_result(spec: EpisodeSpec, outcome, t0: float) -> dict:
    """An episode's result from its record, or from the exception it raised."""
    rollout, completed = None, False
    if not isinstance(outcome, BaseException):
        try:
            summary = dict(outcome.summary)
            rollout = rollout_arrays(outcome)
            completed = True
        except Exception as err:  # a record without a summary is the episode's failure too
            outcome = err
    if isinstance(outcome, BaseException):
        err = outcome
        # the pipeline attaches the summary so far to its EpisodeError (smdjax.errors)
        summary = dict(getattr(err, "summary", None) or {"task": spec.task, "seed": spec.seed})
        summary.update(
            success=False,
            failure_module=_failure_module(err),
            failure=f"{type(err).__name__}: {err}",
            traceback="".join(traceback.format_exception(err, limit=20)),
            wall_time_s=summary.get("wall_time_s", time.perf_counter() - t0),
        )
    worker = {"host": socket.gethostname(), "pid": os.getpid()}
    return {"summary": summary, "rollout": rollout, "completed": completed, "worker": worker}


#: The failure text of an episode whose worker was lost (killed, out of memory, ...).
LOST_PREFIX = "worker lost: "


def is_lost(record: dict) -> bool:
    """Whether a stored episode is a lost worker's (:func:`lost_episode`): it never ran to an outcome."""
    return record.get("worker") is None and str(record["summary"].get("failure", "")).startswith(LOST_PREFIX)


def lost_episode(spec: EpisodeSpec, err: BaseException) -> dict:
    """The result of an episode whose worker died, was killed or could not run it."""
    return {
        "summary": {
            "task": spec.task,
            "seed": spec.seed,
            "success": False,
            "failure_module": "other",
            "failure": f"{LOST_PREFIX}{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}",
        },
        "rollout": None,
        "completed": False,
        "worker": None,
    }


class EpisodeStore:
    """Episode files under ``<root>/episodes`` (see module docstring)."""

    def __init__(self, root: str | Path, rerun_stale: bool = False, say: Callable[[str], None] = print):
        self.root = Path(root)
        self.rerun_stale = rerun_stale
        self.say = say

    def path(self, spec: EpisodeSpec) -> Path:
        return self.root / "episodes" / spec.task / spec.method / f"seed-{spec.seed}.json"

    def load(self, spec: EpisodeSpec) -> dict | None:
        """The stored episode of ``spec``, or ``None`` to run it (missing, unreadable, stale + rerun_stale)."""
        path = self.path(spec)
        if not path.is_file():
            return None
        try:
            stored = read_json(path)
            stored["summary"]["success"]  # noqa: B018 -- a file without a summary is unreadable too
        except ResultFileError as err:
            self.say(f"unreadable episode file {err}; running it again")
            return None
        except (KeyError, TypeError) as err:
            self.say(f"unreadable episode file {path}: no summary ({type(err).__name__}: {err}); running it again")
            return None
        if stored.get("fingerprint") != spec.fingerprint:
            if self.rerun_stale:
                self.say(f"{path} was made with another config; running it again (rerun_stale)")
                return None
            raise ValueError(
                f"{path} was made with another episode config than this run's; use another output_dir, "
                "remove the file, or pass eval.rerun_stale=true"
            )
        return stored

    def write(self, spec: EpisodeSpec, result: dict, method: Method) -> dict:
        """Write the episode's JSON atomically; returns the stored record."""
        summary = result["summary"]
        # an episode that ran to its end must have run the method's switches; one that raised or
        # whose worker was lost is the method's failure either way
        problem = switch_report_problem(method, summary) if result.get("completed") else None
        record = {
            "id": spec.id,
            "method": spec.method,
            "task": spec.task,
            "seed": spec.seed,
            "fingerprint": spec.fingerprint,
            "config": spec.config,
            "switches": spec.switches,
            "valid": problem is None,
            "invalid_reason": problem,
            "worker": result.get("worker"),
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "summary": summary,
        }
        write_json_atomic(self.path(spec), record, indent=1)
        return read_json(self.path(spec))  # as a rerun will load it (JSON types)


def _start_ray(workers: int, address: str | None):
    import ray

    if ray.is_initialized():
        return ray, False
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(
            num_cpus=workers,
            include_dashboard=False,
            object_store_memory=LOCAL_OBJECT_STORE_BYTES,
            log_to_driver=False,
        )
    return ray, True


def run_episodes(
    specs: list[EpisodeSpec],
    methods: dict[str, Method],
    store: EpisodeStore,
    workers: int = 0,
    address: str | None = None,
    episode_fn: Callable | None = None,
    on_result: Callable[[dict, dict | None], None] | None = None,
    progress: bool = True,
    batch: int = 1,
    batch_fn: Callable | None = None,
) -> list[dict]:
    """Run every spec not in ``store``; returns all records (stored and new) in ``specs`` order.

    ``on_result(record, rollout_arrays)`` is called in this process as each new episode is stored.
    ``workers=0`` and no ``address``: in-process, one after another. Otherwise one Ray task per
    episode (``num_cpus=1``, no retries). ``batch > 1``: the episodes of each (task, method) run up to
    ``batch`` at a time as one batched episode (``batch_fn``, default :func:`default_batch`), one
    Ray task per batch.
    """
    from tqdm import tqdm

    if workers < 0:
        raise ValueError(f"eval.workers must be >= 0, got {workers}")
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"eval.batch must be an integer >= 1, got {batch!r}")
    if batch > 1 and batch_fn is None:
        check_batchable(specs)
    records: dict[str, dict] = {}
    todo = []
    for spec in specs:
        stored = store.load(spec)
        if stored is not None and is_lost(stored):
            # a lost worker (e.g. killed by the host running out of memory) is no outcome of the
            # method: run it again; if it is lost again, that run's record counts as a failure
            store.say(f"{store.path(spec)}: its worker was lost ({stored['summary']['failure']}); running it again")
            stored = None
        if stored is None:
            todo.append(spec)
        else:
            records[spec.id] = stored
    bar = tqdm(total=len(specs), initial=len(records), desc="episodes", disable=not progress)
    successes = sum(bool(r["summary"].get("success")) for r in records.values())

    def finish(spec: EpisodeSpec, result: dict) -> None:
        nonlocal successes
        record = store.write(spec, result, methods[spec.method])
        records[spec.id] = record
        successes += bool(record["summary"].get("success"))
        if on_result is not None:
            on_result(record, result.get("rollout"))
        bar.update(1)
        bar.set_postfix_str(f"{successes} ok; last {spec.id}: {'ok' if record['summary'].get('success') else 'FAIL'}")

    units = batches(todo, batch) if batch > 1 else [[spec] for spec in todo]

    def run_unit(unit: list[EpisodeSpec]) -> list[dict]:
        return execute_batch(unit, batch_fn) if batch > 1 else [execute(unit[0], episode_fn)]

    if units and workers == 0 and not address:
        for unit in units:
            for spec, result in zip(unit, run_unit(unit)):
                finish(spec, result)
    elif units:
        ray, started = _start_ray(workers, address)
        try:
            # one worker process per task (max_calls=1): a reused worker keeps every episode's compiled
            # programs (one Ray worker held 10 GB after 8 episodes, on a 23 GB machine)
            options = dict(num_cpus=1, max_retries=0, max_calls=1)
            if batch > 1:
                remote = ray.remote(**options)(execute_batch)
                pending = {remote.remote(unit, batch_fn): unit for unit in units}
            else:
                remote = ray.remote(**options)(execute)
                pending = {remote.remote(unit[0], episode_fn): unit for unit in units}
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    unit = pending.pop(ref)
                    try:
                        results = ray.get(ref)
                        results = results if batch > 1 else [results]
                    except Exception as err:  # worker died, killed, out of memory, or unpicklable
                        results = [lost_episode(spec, err) for spec in unit]
                    for spec, result in zip(unit, results):
                        finish(spec, result)
        finally:
            if started:
                ray.shutdown()
    bar.close()
    return [records[spec.id] for spec in specs]


def replay_for_gifs(
    specs: list[EpisodeSpec],
    records: list[dict],
    methods: dict[str, Method],
    root: str | Path,
    gifs,
    **run_options,
) -> list[dict]:
    """Replay stored episodes to draw the GIFs their cells lack (cells run with ``eval.gifs=false``).

    For every cell (task, method) of ``specs`` and each kind (success, failure) that ``gifs``
    (:class:`smdjax.evaluation.report.GifKeeper`) has no GIF of, the first stored valid episode of
    that kind runs again with its stored config (episodes are deterministic on one machine and
    install; another may flip a close one). The replays are stored under ``<root>/replays``
    (:class:`EpisodeStore`, so a rerun resumes them) and are never counted in any table. A GIF is
    drawn only when the replay ends as the stored episode did.

    Args:
      specs: the evaluation's episode specs. records: their stored records (``run_episodes``' output
        or the store's), matched by ``id``. run_options: ``run_episodes``' workers, address,
        episode_fn and progress.

    Returns:
      One entry per replayed episode: ``{"id", "stored_success", "replay_success",
      "stored_final_c_pos_m", "replay_final_c_pos_m", "gif"}`` (``gif``: drawn or already there).
    """
    stored = {r["id"]: r for r in records if r.get("valid", True) and not is_lost(r)}
    wanted = []
    for kind in ("success", "failure"):
        seen: set[tuple[str, str]] = set()
        for spec in specs:
            cell = (spec.task, spec.method)
            record = stored.get(spec.id)
            if cell in seen or record is None or bool(record["summary"].get("success")) != (kind == "success"):
                continue
            seen.add(cell)
            if not gifs.has(spec.task, spec.method, kind):
                wanted.append(spec)

    def draw_if_same(replay: dict, rollout: dict | None) -> None:
        if bool(replay["summary"].get("success")) == bool(stored[replay["id"]]["summary"].get("success")):
            gifs(replay, rollout)

    replays = run_episodes(wanted, methods, EpisodeStore(Path(root) / "replays"), on_result=draw_if_same, **run_options)
    report = []
    for replay in replays:
        original = stored[replay["id"]]["summary"]
        kind = "success" if original.get("success") else "failure"
        report.append(
            {
                "id": replay["id"],
                "stored_success": bool(original.get("success")),
                "replay_success": bool(replay["summary"].get("success")),
                "stored_final_c_pos_m": original.get("final_c_pos_m"),
                "replay_final_c_pos_m": replay["summary"].get("final_c_pos_m"),
                "gif": gifs.has(replay["task"], replay["method"], kind),
            }
        )
    return report


def check_batchable(specs: list[EpisodeSpec]) -> None:
    """Before any simulation: the default batch function needs every episode on ``sim.backend=newton``
    (the backend with batched rollouts)."""
    other = sorted({(s.method, s.task, (s.config.get("sim") or {}).get("backend", "newton")) for s in specs})
    other = [f"{m} on {t}: {b!r}" for m, t, b in other if b != "newton"]
    if other:
        raise ValueError(f"eval.batch > 1 needs sim.backend=newton (batched rollouts); these use another: {other}")


def batches(specs: list[EpisodeSpec], size: int) -> list[list[EpisodeSpec]]:
    """``specs`` in runs of at most ``size`` episodes of the same method on the same task (their
    configs differ only in the seed), ordered by their first spec's place in ``specs`` (seed-major specs
    give seed-major batches: a run cut short has covered every cell alike)."""
    cells: dict = {}
    for place, spec in enumerate(specs):
        cells.setdefault((spec.task, spec.method), []).append((place, spec))
    runs = [cell[i : i + size] for cell in cells.values() for i in range(0, len(cell), size)]
    return [[spec for _, spec in run] for run in sorted(runs, key=lambda run: run[0][0])]
