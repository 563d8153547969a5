"""Batched episodes: ``B`` instances of one task in lockstep, one rollout call serving every instance.

``run_batched_episodes(configs)`` runs the episodes of ``configs`` (configs that differ only in the
execution ``seed``: a one-shot transfer sweep's instances) together and returns, per config, what
:func:`smdjax.pipeline.run_episode` returns for it alone: its :class:`~smdjax.pipeline.EpisodeRecord`,
or the :class:`~smdjax.errors.EpisodeError` it raised (with ``error.summary``). It reuses the
episode's phases (:mod:`smdjax.pipeline`) and batches the simulation:

    prepare      the demonstration's world once; every instance's execution world and agent
    demonstrate  once: the expert demonstrates, one agent learns; every agent adopts that lesson
    begin, plan  per instance (cheap)
    execute      stage by stage in lockstep; every command of a step runs in the B worlds as ONE
                 batched rollout (:class:`smdjax.world.WorldBatch`, world side of the boundary), the
                 B beliefs' predictions as one batched rollout (:func:`predict_together`), and each
                 re-plan of an interaction stage optimises every instance at once over one rollout of
                 B x restarts worlds (:func:`optimise_together`)
    score        per instance

The worlds are heterogeneous (meshes, particle counts, grasps and physics differ; arrays are padded,
:class:`smdjax.sim.base.BatchLayout`). Each instance keeps its own optimiser state and update (the
optax update under ``vmap``: global-norm clipping and ``apply_if_finite`` per instance), so on the
CPU, where a batched rollout is bit for bit the single-world one, each instance has the outcome it
has alone. Instances whose stages differ are aligned by stage index: at each index the instances
with an auxiliary stage act together and those with an interaction stage together; commands of
different lengths run as one batched call per length; an instance that failed or has no stage left
is masked out. The gradient optimiser is batched; ``optim.method`` ``cem`` and ``rekep`` optimise
each instance on its own (their world steps and beliefs are still batched).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import pipeline, validation
from .boundary import agent_side
from .errors import EpisodeError
from .optim import OptimizationError, gradient_work
from .optim.gradient import StageLog, arm_base, make_optimizer, smoothing_noise, stage_motion, trajectory_loss
from .planning import AuxiliaryStage, InteractionStage
from .sim import BatchedBackend, SimState, get_backend
from .world import WorldBatch

__all__ = [
    "OUTCOME_TOLERANCE",
    "check_batch",
    "compare_with_sequential",
    "optimise_together",
    "predict_together",
    "run_batched_episodes",
    "same_outcomes",
]

#: A batched episode has the outcome of the same episode run alone when success and failure module
#: are equal and the final keypoint costs (as the agent believes them) agree within these.
OUTCOME_TOLERANCE = {"final_c_pos_m": 1e-4, "final_c_ori_deg": 1e-2}  # [m], [deg]


def check_batch(configs: Sequence[pipeline.EpisodeConfig]) -> list[pipeline.EpisodeConfig]:
    """The configs of one batch, checked before any simulation: each valid, all equal but ``seed``,
    seeds distinct, a backend with batched rollouts."""
    configs = list(configs)
    if not configs:
        raise ValueError("a batch needs at least one episode config")
    for config in configs:
        validation.validate_episode_config(config)
    first = dataclasses.replace(configs[0], seed=0)
    for config in configs[1:]:
        if dataclasses.replace(config, seed=0) != first:
            differ = [
                f.name
                for f in dataclasses.fields(config)
                if f.name != "seed" and getattr(config, f.name) != getattr(configs[0], f.name)
            ]
            raise ValueError(f"the episodes of a batch may differ only in seed; these options differ: {differ}")
    seeds = [c.seed for c in configs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"the episodes of a batch need distinct seeds, got {seeds}")
    if not isinstance(get_backend(configs[0].backend), BatchedBackend):
        raise ValueError(
            f"batched episodes need a backend with batched rollouts (sim.backend=newton), got {configs[0].backend!r}"
        )
    return configs


@dataclasses.dataclass
class _Slot:
    """One instance of the batch: its config, its episode state, and its error once it failed."""

    config: pipeline.EpisodeConfig
    ep: pipeline.Episode | None = None
    error: EpisodeError | None = None

    @property
    def live(self) -> bool:
        return self.error is None


class _Batch:
    """The slots of a batch and the bookkeeping of their failures."""

    def __init__(self, configs, t_start: float):
        self.slots = [_Slot(c) for c in configs]
        self.t_start = t_start

    def live(self, slots=None) -> list[_Slot]:
        return [s for s in (self.slots if slots is None else slots) if s.live]

    def fail(self, slot: _Slot, err: Exception, phase: str) -> None:
        """``slot``'s episode ends with ``err`` in ``phase``, recorded as :func:`run_episode` records it."""
        own = copy.copy(err) if isinstance(err, EpisodeError) else err  # one error object per episode
        wrapped = pipeline.episode_error(own, slot.config, slot.ep, phase, self.t_start)
        if wrapped is not err:
            wrapped.__cause__ = err
        slot.error = wrapped

    def each(self, phase: str, fn: Callable[[_Slot], None], slots=None) -> None:
        """``fn(slot)`` for every live slot; an exception ends only that slot's episode."""
        for slot in self.live(slots):
            try:
                fn(slot)
            except Exception as err:  # the instance's failure, recorded with its module and cause
                self.fail(slot, err, phase)


def run_batched_episodes(
    configs: Sequence[pipeline.EpisodeConfig], progress: Callable[[str, float], None] | None = None
) -> list:
    """Run the episodes of ``configs`` as one batch (see the module docstring).

    Returns, per config in order, its :class:`~smdjax.pipeline.EpisodeRecord` or the
    :class:`~smdjax.errors.EpisodeError` of its failure (``error.summary`` as
    :func:`~smdjax.pipeline.run_episode` attaches it). Each summary gets ``batch: {"size", "index"}``;
    its ``wall_time_s`` is the batch's time until that episode was scored. ``progress(phase,
    fraction)`` reports the batch's progress."""
    t_start = time.perf_counter()
    configs = check_batch(configs)
    say = progress or (lambda *_: None)
    batch = _Batch(configs, t_start)
    say("prepare", 0.0)
    _prepare(batch)
    say("demonstrate", 0.02)
    _demonstrate_once(batch)
    say("perceive and transfer", 0.1)
    batch.each("begin", lambda s: pipeline.begin(s.ep))
    say("plan", 0.15)
    batch.each("plan", lambda s: pipeline.plan(s.ep))
    _execute(batch, say)
    out = []
    for b, slot in enumerate(batch.slots):
        outcome = None
        if slot.live:
            try:
                outcome = pipeline.score(slot.ep, t_start)
            except Exception as err:  # noqa: BLE001 -- recorded as the episode's failure
                batch.fail(slot, err, "score")
        outcome = outcome if slot.live else slot.error
        outcome.summary["batch"] = {"size": len(configs), "index": b}
        out.append(outcome)
    say("done", 1.0)
    return out


def _prepare(batch: _Batch) -> None:
    """The demonstration's world once (with the first instance), then every other instance's world."""
    first = batch.slots[0]
    try:
        first.ep = pipeline.prepare(first.config)
    except Exception as err:  # without the demonstration's world no instance can run
        for slot in batch.slots:
            batch.fail(slot, err, "prepare")
        return
    demo_world = first.ep.demo_world
    batch.each("prepare", lambda s: setattr(s, "ep", pipeline.prepare(s.config, demo_world)), batch.slots[1:])


def _demonstrate_once(batch: _Batch) -> None:
    """The expert demonstrates once and one agent learns; every other agent adopts the lesson."""
    live = batch.live()
    if not live:
        return
    teacher = live[0]
    try:
        pipeline.demonstrate_and_learn(teacher.ep)
    except Exception as err:  # the shared lesson failed: every episode fails as it would alone
        for slot in live:
            batch.fail(slot, err, "demonstrate")
        return

    def adopt(slot: _Slot) -> None:
        slot.ep.agent.adopt(teacher.ep.agent)
        pipeline.note_lesson(slot.ep, slot.ep.agent.lesson)

    batch.each("demonstrate", adopt, live[1:])


def _execute(batch: _Batch, say: Callable[[str, float], None]) -> None:
    """Every stage index in lockstep: auxiliary stages together, interaction stages together."""
    count = max((len(s.ep.plan.stages) for s in batch.live()), default=0)
    for i in range(count):
        here = [s for s in batch.live() if i < len(s.ep.plan.stages)]
        names = sorted({s.ep.plan.stages[i].name for s in here})
        say("+".join(names), 0.2 + 0.75 * i / max(count, 1))
        for slot in here:
            slot.ep.summary.setdefault("executed_stages", []).append(slot.ep.plan.stages[i].name)
        aux = [s for s in here if type(s.ep.plan.stages[i]) is AuxiliaryStage]
        inter = [s for s in here if type(s.ep.plan.stages[i]) is InteractionStage]
        _auxiliary_together(batch, aux, i)
        _interaction_together(batch, inter, i)
        others = [s for s in here if s not in aux and s not in inter]  # a stage type with its own executor
        batch.each("execute", functools.partial(_execute_alone, i=i), others)


def _execute_alone(slot: _Slot, i: int) -> None:
    """Stage ``i`` of ``slot`` by the pipeline's executor of its type, on its own."""
    stage = slot.ep.plan.stages[i]
    pipeline.EXECUTORS[type(stage)](slot.ep, stage)


def _auxiliary_together(batch: _Batch, slots: list[_Slot], i: int) -> None:
    """Stage ``i`` of each slot, an auxiliary one: each agent's command, executed together."""
    commands = {}

    def command(slot: _Slot) -> None:
        c = slot.ep.agent.auxiliary_command(slot.ep.plan.stages[i], slot.ep.num_rigid)
        if c is not None:
            commands[id(slot)] = c

    batch.each("execute", command, slots)
    _step_together(batch, [(s, commands[id(s)]) for s in batch.live(slots) if id(s) in commands])


def _interaction_together(batch: _Batch, slots: list[_Slot], i: int) -> None:
    """Stage ``i`` of each slot, an interaction one: the closed loop of :func:`pipeline.execute_interaction`
    with every re-plan optimised together and every chunk executed together."""
    remaining = {id(s): s.ep.config.horizon_frames for s in slots}
    warm: dict = {id(s): None for s in slots}
    while True:
        todo = [s for s in batch.live(slots) if remaining[id(s)] > 0]
        if not todo:
            return
        key = lambda s: (remaining[id(s)], warm[id(s)] is None)  # noqa: E731 -- re-plans that run together
        group = [s for s in todo if key(s) == key(todo[0])]
        outcomes = optimise_together(
            [s.ep.agent for s in group],
            [s.ep.plan.stages[i] for s in group],
            [s.ep.num_rigid for s in group],
            remaining[id(group[0])],
            [warm[id(s)] for s in group],
        )
        pairs = []
        for slot, outcome in zip(group, outcomes):
            if isinstance(outcome, Exception):
                batch.fail(slot, outcome, "execute")
                continue
            command, result, record = outcome
            pipeline.note_optimisation(slot.ep, result, record, first=warm[id(slot)] is None)
            remaining[id(slot)] -= command.num_frames
            warm[id(slot)] = np.asarray(result.waypoints, np.float32)
            pairs.append((slot, command))
        _step_together(batch, pairs)


def _step_together(batch: _Batch, pairs: list) -> None:
    """The worlds execute the commands (one batched rollout per command length); the agents see the
    results (their predictions as one batched rollout per length), as :func:`pipeline._execute` does."""
    for frames in sorted({c.num_frames for _, c in pairs}):
        group = [(s, c) for s, c in pairs if c.num_frames == frames and s.live]
        if not group:
            continue
        try:
            percepts = WorldBatch([s.ep.world for s, _ in group]).step([c for _, c in group])
        except Exception as err:  # the batch could not run (e.g. a scene the integrator refuses)
            for slot, _ in group:
                batch.fail(slot, err, "execute")
            continue
        seen = []
        for (slot, command), percept in zip(group, percepts):
            if isinstance(percept, Exception):
                batch.fail(slot, percept, "execute")
            else:
                pipeline.note_command(slot.ep, command)
                seen.append((slot, command, percept))
        if not seen:
            continue
        agents = [s.ep.agent for s, _, _ in seen]
        try:
            with contextlib.ExitStack() as stack:  # each episode waited for the whole batched prediction
                for agent in agents:
                    stack.enter_context(agent.belief.observer.timed("belief_rollout"))
                predictions = predict_together([a.belief for a in agents], [c for _, c, _ in seen])
        except Exception as err:  # noqa: BLE001 -- the prediction failed for every episode of the group
            for slot, _, _ in seen:
                batch.fail(slot, err, "execute")
            continue
        for (slot, command, percept), (predicted, healthy) in zip(seen, predictions):
            try:
                slot.ep.agent.absorb(command, percept, predicted, healthy)
            except Exception as err:  # noqa: BLE001 -- this episode's failure
                batch.fail(slot, err, "execute")


# ---------------------------------------------------------------------- the agents' side, batched
def predict_together(beliefs: Sequence, commands: Sequence) -> list[tuple[SimState, bool]]:
    """:meth:`smdjax.agent.Belief.predict` of every belief under its command (all of the same length),
    as the worlds of one batched rollout: per belief ``(state, healthy)``."""
    with agent_side():
        inputs = [b.prediction_inputs(c) for b, c in zip(beliefs, commands)]
        rollout = beliefs[0].backend.make_batched_rollout([scene for scene, _, _ in inputs], commands[0].num_frames)
        layout = rollout.layout
        state = _padded_state(layout, [b.state for b in beliefs])
        poses = jnp.asarray(np.stack([p for _, p, _ in inputs]))
        targets = jnp.asarray(layout.pad_grasp_targets([t for _, _, t in inputs]))
        final, trajectory = rollout(state, poses, targets)
        out = []
        for b, (belief, (scene, _, _)) in enumerate(zip(beliefs, inputs)):
            n = int(layout.particle_counts[b])
            mine = SimState(final.particle_q[b : b + 1, :n], final.particle_qd[b : b + 1, :n])
            out.append(belief.checked(scene, mine, trajectory[b : b + 1, :, :n]))
        return out


def _padded_state(layout, states: Sequence[SimState]) -> SimState:
    """One ``(W, P, 3)`` state from per-scene states ``(1, P_w, 3)`` (one per world of ``layout``)."""
    q = layout.pad_particles([np.asarray(s.particle_q[0]) for s in states])
    qd = layout.pad_particles([np.asarray(s.particle_qd[0]) for s in states])
    return SimState(jnp.asarray(q), jnp.asarray(qd))


def optimise_together(agents, stages, num_rigids, remaining: int, warms) -> list:
    """:meth:`smdjax.agent.Agent.optimise` of every agent (the same re-plan of one interaction stage:
    ``remaining`` frames, first plan or warm), with the gradient optimiser run for all of them over ONE
    rollout of ``B x restarts`` worlds per step; per agent ``(command, result, record)`` or the
    exception its re-plan raised. Other optimisers (``cem``, ``rekep``) run per agent."""
    out: list = [None] * len(agents)
    requests = {}
    for b, (agent, stage, num_rigid, warm) in enumerate(zip(agents, stages, num_rigids, warms)):
        try:
            requests[b] = agent.stage_request(stage, num_rigid, remaining, warm)
        except Exception as err:  # noqa: BLE001 -- this agent's failure
            out[b] = err
    batched = [b for b in requests if requests[b].config.method == "gradient"]
    for b in requests:
        if b not in batched or len(batched) == 1:  # alone: exactly the sequential episode's call
            try:
                out[b] = agents[b].optimise(stages[b], num_rigids[b], remaining, warms[b])
            except Exception as err:  # noqa: BLE001 -- this agent's failure
                out[b] = err
    if len(batched) > 1:
        for group in _same_shapes([(b, requests[b]) for b in batched]):
            try:
                results = _optimise_gradient([agents[b] for b in group], [requests[b] for b in group])
            except Exception as err:  # noqa: BLE001 -- the batched call failed for all of its agents
                results = [err] * len(group)
            for b, result in zip(group, results):
                out[b] = result
    return out


def _same_shapes(items: list) -> list[list[int]]:
    """Agent indices grouped by the shapes of their keypoint problems (stacked under ``vmap``)."""
    groups: dict = {}
    for b, request in items:
        shapes = tuple(np.shape(leaf) for leaf in jax.tree_util.tree_leaves(request.problem))
        groups.setdefault(shapes, []).append(b)
    return list(groups.values())


def _optimise_gradient(agents, requests) -> list:
    """The gradient re-plan of every request over one batched rollout (see :func:`optimise_together`)."""
    config = _shared_config(requests)
    restarts, frames = config.restarts, requests[0].remaining
    rollout = agents[0].backend.make_batched_rollout([r.scene for r in requests for _ in range(restarts)], frames)
    layout = rollout.layout
    worlds = [(r, k) for r in requests for k in range(restarts)]
    state = _padded_state(
        layout, [SimState(r.state.particle_q[k : k + 1], r.state.particle_qd[k : k + 1]) for r, k in worlds]
    )
    targets = jnp.asarray(layout.pad_grasp_targets([r.targets[k] for r, k in worlds]))
    inputs = _StageInputs(
        reference=jnp.stack([jnp.asarray(r.reference, jnp.float32) for r in requests]),
        start=jnp.stack([jnp.asarray(r.pose, jnp.float32) for r in requests]),
        state=state,
        targets=targets,
        problems=jax.tree_util.tree_map(lambda *leaves: jnp.asarray(np.stack(leaves)), *[r.problem for r in requests]),
        bases=jnp.stack([arm_base(r.config, r.scene) for r in requests]) if config.reachability else None,
    )
    records = [{} for _ in requests]
    if requests[0].first:
        for record, cost in zip(records, _no_motion_costs(rollout, config, inputs)):
            record["keypoint_cost_no_motion"] = cost
    results = _descend(rollout, config, inputs)
    out = []
    for agent, request, record, result in zip(agents, requests, records, results):
        if isinstance(result, Exception):
            out.append(result)
            continue
        substeps = int(request.scene.substeps) * frames
        out.append(agent.stage_command(request, gradient_work(result, request.config, restarts, substeps), record))
    return out


def _shared_config(requests):
    """The optimiser options of a batched re-plan: the same for every request but the arm's base (traced)."""
    config = requests[0].config
    for r in requests[1:]:
        if dataclasses.replace(r.config, arm_base_pose=None) != dataclasses.replace(config, arm_base_pose=None):
            raise ValueError("the re-plans of one batched optimisation must share their optimiser options")
    return config


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _StageInputs:
    """The traced inputs of a batched re-plan: per instance ``reference (B, K, 7)``, ``start (B, 7)``,
    the stacked keypoint ``problems`` and arm ``bases (B, 7)`` (or None); per world (``B x R``) the
    padded ``state`` and grasp ``targets``."""

    reference: jax.Array
    start: jax.Array
    state: SimState
    targets: jax.Array
    problems: object
    bases: jax.Array | None


def _batched_loss(delta, noise, inputs: _StageInputs, rollout, config):
    """Sum over instances of :func:`smdjax.optim.gradient.smoothed_loss` (each instance's own mean over
    its ``R`` worlds) for offsets ``delta (B, K, 6)`` perturbed by ``noise (B, R, K, 6)``, and the
    per-world terms ``(B, R)``. The instances share one rollout call; each one's gradient is its own."""
    b, r = noise.shape[:2]
    deltas = delta[:, None] + noise
    waypoints, poses = jax.vmap(lambda d, ref, s: stage_motion(d, ref, s, rollout.num_frames))(
        deltas, inputs.reference, inputs.start
    )
    _, trajectory = rollout(inputs.state, poses.reshape((b * r,) + poses.shape[2:]), inputs.targets)
    trajectory = trajectory.reshape((b, r) + trajectory.shape[1:])
    per_world, terms = jax.vmap(lambda d, w, p, t, pr, base: trajectory_loss(d, w, p, t, pr, config, base))(
        deltas, waypoints, poses, trajectory, inputs.problems, inputs.bases
    )
    return jnp.sum(jnp.sum(per_world, axis=1) / r), terms


def _no_motion_costs(rollout, config, inputs: _StageInputs) -> list[float]:
    """Per instance, the keypoint cost of not moving at all (see :func:`smdjax.agent.no_motion_cost`)."""
    b, k = inputs.reference.shape[:2]
    stay = dataclasses.replace(inputs, reference=jnp.broadcast_to(inputs.start[:, None], (b, k, 7)))
    zeros = jnp.zeros((b, k, 6), jnp.float32)
    _, terms = _batched_loss(zeros, jnp.zeros((b, config.restarts, k, 6)), stay, rollout, config)
    return [float(config.w_pos * terms["c_pos"][i, 0] + config.w_ori * terms["c_ori"][i, 0]) for i in range(b)]


def _make_batched_step(rollout, config):
    """A jitted ``step(delta, opt_state, noise, inputs)`` of every instance: one rollout, the optax update
    of each instance under ``vmap`` (clipping and ``apply_if_finite`` per instance)."""
    optimizer = make_optimizer(config)
    loss = functools.partial(_batched_loss, rollout=rollout, config=config)

    def step(delta, opt_state, noise, inputs):
        (_, terms), grads = jax.value_and_grad(loss, has_aux=True)(delta, noise, inputs)
        updates, opt_state = jax.vmap(optimizer.update)(grads, opt_state, delta)
        return optax.apply_updates(delta, updates), opt_state, terms

    return jax.jit(step), optimizer


def _descend(rollout, config, inputs: _StageInputs) -> list:
    """:func:`smdjax.optim.optimize_stage`'s loop for every instance at once; an instance stops on its
    own (``max_nonfinite``) and is masked from then on. Per instance its result or its exception."""
    t0 = time.perf_counter()
    b, k = inputs.reference.shape[:2]
    delta = jnp.zeros((b, k, 6), jnp.float32)
    noise = jnp.broadcast_to(smoothing_noise(config, config.restarts, k), (b, config.restarts, k, 6))
    step, optimizer = _make_batched_step(rollout, config)
    opt_state = jax.vmap(optimizer.init)(delta)
    logs = [StageLog(config, delta[i]) for i in range(b)]
    errors: list = [None] * b
    skipped = [0] * b
    active = set(range(b))
    for it in range(config.steps):
        new_delta, opt_state, terms = step(delta, opt_state, noise, inputs)
        terms = {key: np.asarray(v) for key, v in terms.items()}
        notfinite = np.asarray(opt_state.notfinite_count)
        total = np.asarray(opt_state.total_notfinite)
        for i in sorted(active):
            try:
                logs[i].add(it, delta[i], {key: v[i] for key, v in terms.items()})
            except OptimizationError as err:
                errors[i] = err
                active.discard(i)
                continue
            skipped[i] = int(total[i])
            if notfinite[i] >= config.max_nonfinite:
                logs[i].stopped_at = it + 1
                active.discard(i)
        delta = new_delta
        if not active:
            break
    out = []
    for i in range(b):
        if errors[i] is not None:
            out.append(errors[i])
            continue
        try:
            out.append(logs[i].result(inputs.reference[i], inputs.start[i], rollout.num_frames, skipped[i], t0))
        except OptimizationError as err:
            out.append(err)
    return out


# ---------------------------------------------------------------------- batched against sequential
def same_outcomes(sequential: Sequence[dict], together: Sequence[dict], tolerance: dict | None = None):
    """Whether episode summaries of the same instances agree: success, failure module, final costs
    within ``tolerance`` (default :data:`OUTCOME_TOLERANCE`). Returns ``(same, differences)``, one line
    per difference."""
    tolerance = OUTCOME_TOLERANCE if tolerance is None else tolerance
    differences = []
    for a, b in zip(sequential, together, strict=True):
        seed = a.get("seed")
        for key in ("success", "failure_module"):
            if a.get(key) != b.get(key):
                differences.append(f"seed {seed}: {key} {a.get(key)!r} vs {b.get(key)!r}")
        for key, tol in tolerance.items():
            x, y = a.get(key), b.get(key)
            if (x is None) != (y is None) or (x is not None and not abs(x - y) <= tol):
                differences.append(f"seed {seed}: {key} {x} vs {y} (tolerance {tol})")
    return not differences, differences


def _summary(outcome) -> dict:
    return outcome.summary if hasattr(outcome, "summary") and outcome.summary is not None else {}


def compare_with_sequential(configs, warmup: bool = True, progress: Callable[[str], None] | None = None) -> dict:
    """The episodes of ``configs`` run one by one (:func:`smdjax.pipeline.run_episode`) and as one batch
    in this process, timed; their outcomes compared (:func:`same_outcomes`).

    ``warmup``: first one untimed episode on another seed, so neither timing pays the process's
    first compilations. Returns ``{"batch", "sequential_s", "batched_s", "sequential_episodes_per_hour",
    "batched_episodes_per_hour", "speedup", "same_outcomes", "differences", "tolerance", "rows"}``."""
    configs = check_batch(configs)
    say = progress or (lambda *_: None)
    if warmup:
        say("warm-up episode")
        _run_alone(dataclasses.replace(configs[0], seed=max(c.seed for c in configs) + 1))
    t0 = time.perf_counter()
    sequential = []
    for config in configs:
        say(f"sequential seed {config.seed}")
        sequential.append(_summary(_run_alone(config)))
    sequential_s = time.perf_counter() - t0
    say(f"batched B={len(configs)}")
    t0 = time.perf_counter()
    together = [_summary(o) for o in run_batched_episodes(configs)]
    batched_s = time.perf_counter() - t0
    same, differences = same_outcomes(sequential, together)
    keys = ("success", "failure_module", "final_c_pos_m", "final_c_ori_deg", "failure")
    rows = [
        {"seed": a.get("seed"), "sequential": {k: a.get(k) for k in keys}, "batched": {k: b.get(k) for k in keys}}
        for a, b in zip(sequential, together)
    ]
    per_hour = lambda seconds: 3600.0 * len(configs) / seconds  # noqa: E731
    return {
        "batch": len(configs),
        "sequential_s": sequential_s,
        "batched_s": batched_s,
        "sequential_episodes_per_hour": per_hour(sequential_s),
        "batched_episodes_per_hour": per_hour(batched_s),
        "speedup": sequential_s / batched_s,
        "same_outcomes": same,
        "differences": differences,
        "tolerance": dict(OUTCOME_TOLERANCE),
        "rows": rows,
    }


def _run_alone(config):
    """:func:`smdjax.pipeline.run_episode`, its failure returned as the error (with its summary)."""
    try:
        return pipeline.run_episode(config)
    except EpisodeError as err:
        return err
