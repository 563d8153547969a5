"""One episode of the paper's method, across the world/agent boundary (:mod:`smdjax.boundary`).

    prepare      the demonstration's world and the execution world (truth), and the agent
    demonstrate  the scripted expert acts in the demonstration world; the agent gets its observed record
    learn        the agent extracts C_sparse from that record                     (paper IV.B)
    begin        the agent models the execution scene from its first percept and moves the
                 keypoints onto it with C_dense                                    (paper IV.D)
    plan         stages from the planner on the annotated keypoints               (paper IV.A)
    execute      each stage by the executor of its type; every command goes to the world, every
                 percept back to the agent, which re-tracks and re-plans           (paper IV.C)
    score        the world's success check and the truth-scored keypoint errors, and the module
                 a failure is attributed to

``run_episode(config)`` is the library call behind ``experiments/optimize.py``. It returns an
:class:`EpisodeRecord`; a failure in any phase raises :class:`~smdjax.errors.EpisodeError` naming
the module (``plan``, ``sparse``, ``dense``, ``rigid_tracking``, ``optimization``, ``config``,
``other``) with the summary so far attached (``error.summary``), so a failed run still writes one.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from . import observe, tracking, validation
from .agent import Agent, AgentConfig, Lesson
from .errors import EpisodeError, failure_module_of
from .optim import OptimConfig, work_summary
from .planning import AuxiliaryStage, InteractionStage, PlanningError
from .scoring import ERROR_MODULES, failure_module, score_episode
from .sim import get_backend
from .sparse import DegenerateKeypointsError
from .tasks import get_task
from .world import World, make_world

__all__ = ["ERROR_MODULES", "EpisodeConfig", "EpisodeRecord", "run_episode"]


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Plain options of one episode (the Hydra config maps onto this; see experiments/conf/config.yaml).

    ``task_config`` configures the world (shape ranges, initial deformation, ``physics_mismatch``)
    and the agent's skills; ``seed`` is the execution instance, ``demo_seed`` the demonstration's.
    """

    task: str = "racket"
    task_config: dict = dataclasses.field(default_factory=dict)
    seed: int = 0
    demo_seed: int = 0
    backend: str = "newton"
    planner: str = "offline"
    num_rigid_keypoints: int = 40
    tau: float = 0.05  # [m]
    num_pairs: int = 4
    horizon_frames: int = 30
    chunk_frames: int = 15
    lift_frames: int = 10
    grasp_count: int = 3
    cameras: dict = dataclasses.field(default_factory=dict)  # see smdjax.observe.cameras_from_config
    tracker: tracking.TrackerConfig = dataclasses.field(default_factory=tracking.TrackerConfig)
    observation_seed: int = 0
    transfer: str = "dense"  # "dense" | "template"; unused when seed == demo_seed (the same object)
    dense_checkpoint: str | None = None
    sparse_selection: str = "c_sparse"  # "c_sparse" | "generic" | "dense_all" (see smdjax.agent.AgentConfig)
    directional_target: str = "parallel"  # "parallel" | "demonstration" (see smdjax.agent.AgentConfig)
    positional_target: str = "zero"  # "zero" | "demonstration" (see smdjax.agent.AgentConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)


@dataclasses.dataclass
class EpisodeRecord:
    """An episode's summary (flat JSON) and, for pictures, the executed truth and the agent's lesson.

    Attributes:
      summary: see :func:`run_episode`.
      executed_trajectory: ``(T + 1, P, 3)`` [m] the world's particles; executed_poses ``(T + 1, 7)``
        the tool's true poses.
      loss_history: one ``(steps, B)`` array per optimiser run.
      lesson: what the agent learned from the demonstration (its K_r, K_d, C_sparse, demo model).
      instance: the world's instance (for pictures after the episode).
    """

    summary: dict
    executed_trajectory: np.ndarray
    executed_poses: np.ndarray
    loss_history: list
    lesson: Lesson | None
    instance: object


@dataclasses.dataclass
class Episode:
    """The state of an episode between its phases."""

    config: EpisodeConfig
    demo_world: World
    world: World
    agent: Agent
    summary: dict
    loss_history: list = dataclasses.field(default_factory=list)
    plan: object = None
    num_rigid: int = 0
    hand_poses: list = dataclasses.field(default_factory=list)  # robot B's commanded poses, per command
    results: list = dataclasses.field(default_factory=list)  # the optimiser's results, per run


def task_cameras(task: str, cameras: dict | None = None) -> tuple:
    """The cameras of an episode of ``task``: the default views plus the task's own (a tool's start
    or the racket bag's far end may be outside the default views), unless ``cameras`` (a config of
    :func:`smdjax.observe.cameras_from_config`) gives its own ``views``."""
    cfg = dict(cameras or {})
    if "views" not in cfg:
        cfg["views"] = {**observe.DEFAULT_CAMERA_CONFIG["views"], **get_task(task).extra_camera_views}
    return observe.cameras_from_config(cfg)


def camera_config(config: EpisodeConfig) -> tuple:
    """The episode's cameras (:func:`task_cameras` of its task and camera config)."""
    return task_cameras(config.task, config.cameras)


def agent_config(config: EpisodeConfig) -> AgentConfig:
    """The agent's options: everything but the seeds, the backend and the world's physics draw."""
    fields = {f.name for f in dataclasses.fields(AgentConfig)}
    values = {k: v for k, v in dataclasses.asdict(config).items() if k in fields}
    values.update(tracker=config.tracker, optim=config.optim)
    return AgentConfig(**values)


# ---------------------------------------------------------------------- phases
def prepare(config: EpisodeConfig, demo_world: World | None = None) -> Episode:
    """The two worlds and the agent (``demo_world``: the demonstration's world, if already built)."""
    backend = get_backend(config.backend)
    cameras = camera_config(config)
    if demo_world is None:
        demo_world = make_world(
            config.task, config.task_config, config.demo_seed, backend, cameras, config.observation_seed
        )
    world = (
        demo_world
        if config.seed == config.demo_seed
        else make_world(config.task, config.task_config, config.seed, backend, cameras, config.observation_seed)
    )
    summary = {
        "task": config.task,
        "seed": config.seed,
        "demo_seed": config.demo_seed,
        "backend": config.backend,
        "observation": "camera",
    }
    return Episode(config, demo_world, world, Agent(agent_config(config), backend), summary)


def demonstrate_and_learn(ep: Episode) -> None:
    """The expert demonstrates in the demonstration world; the agent learns C_sparse from the record."""
    record = ep.demo_world.demonstrate()
    try:
        lesson = ep.agent.learn(record)
    except DegenerateKeypointsError as err:
        raise EpisodeError("sparse", str(err)) from err
    note_lesson(ep, lesson)


def note_lesson(ep: Episode, lesson: Lesson) -> None:
    """The lesson's record in the summary; the execution world starts."""
    ep.summary.update(num_pairs=lesson.correspondences.num_pairs, tau_m=lesson.correspondences.tau)
    if ep.world is ep.demo_world:  # the same instance: it starts again from its first frame
        ep.world.restart()


def begin(ep: Episode) -> None:
    """The agent models the execution scene and moves the keypoints onto it; robot B takes the tool."""
    percept = ep.world.observe()
    same_object = ep.config.seed == ep.config.demo_seed
    record = ep.agent.begin(percept, same_object)
    if not percept.tool_in_hand:
        ep.world.grasp_tool(ep.agent.tool_pose)
    ep.summary.update(record)
    if ep.config.optim.reachability:  # the optimiser needs the arm during the episode
        ep.summary["arm_base_placement"] = ep.agent.place_arm()
    ep.hand_poses.append(np.asarray(ep.agent.tool_pose, np.float32)[None])


def plan(ep: Episode) -> None:
    """Stages from the planner (a failure to plan is the ``plan`` module's)."""
    try:
        result = ep.agent.plan()
    except PlanningError as err:
        raise EpisodeError("plan", str(err)) from err
    ep.plan = result
    ep.num_rigid = len(ep.agent.rigid_keypoints)
    ep.summary.update(planner=result.planner_name, stages=[s.name for s in result.stages])


def execute_auxiliary(ep: Episode, stage: AuxiliaryStage) -> None:
    """A grasp, lift, release or scripted tool motion: one command, then the agent re-tracks."""
    command = ep.agent.auxiliary_command(stage, ep.num_rigid)
    if command is not None:
        _execute(ep, command)


def execute_interaction(ep: Episode, stage: InteractionStage) -> None:
    """Closed-loop constraint optimisation: plan the remaining horizon, execute a chunk, re-track, re-plan."""
    remaining, warm = ep.config.horizon_frames, None
    while remaining > 0:
        command, result, record = ep.agent.optimise(stage, ep.num_rigid, remaining, warm)
        note_optimisation(ep, result, record, first=warm is None)
        _execute(ep, command)
        remaining -= command.num_frames
        warm = np.asarray(result.waypoints, np.float32)


def note_optimisation(ep: Episode, result, record: dict, first: bool) -> None:
    """One re-plan's record in the summary (``first``: the stage's first plan)."""
    s = ep.summary
    if first:
        s.setdefault("keypoint_cost_no_motion", record["keypoint_cost_no_motion"])
        opt = ep.config.optim
        s.setdefault(
            "keypoint_cost_initial_guess",
            opt.w_pos * result.initial_terms["c_pos"] + opt.w_ori * result.initial_terms["c_ori"],
        )
    s["iterations"] = s.get("iterations", 0) + record["iterations"]
    s["skipped_gradient_steps"] = s.get("skipped_gradient_steps", 0) + result.skipped_steps
    s["optimizer_terms"] = result.terms
    ep.loss_history.append(result.loss_history)
    ep.results.append(result)


def _execute(ep: Episode, command) -> None:
    """The world executes ``command``; the agent sees the result."""
    percept = ep.world.step(command)
    note_command(ep, command)
    ep.agent.update(command, percept)


def note_command(ep: Episode, command) -> None:
    """Robot B's commanded poses, for the arm's reachability report."""
    ep.hand_poses.append(np.asarray(command.tool_poses[1:], np.float32))


#: The executor of each stage type.
EXECUTORS: dict[type, Callable[[Episode, object], None]] = {
    AuxiliaryStage: execute_auxiliary,
    InteractionStage: execute_interaction,
}


def execute(ep: Episode, progress: Callable[[str, float], None]) -> None:
    """Every stage of the plan, in order, by its executor."""
    stages = ep.plan.stages
    for i, stage in enumerate(stages):
        progress(stage.name, 0.2 + 0.75 * i / max(len(stages), 1))
        ep.summary.setdefault("executed_stages", []).append(stage.name)
        EXECUTORS[type(stage)](ep, stage)


def score(ep: Episode, wall_start: float) -> EpisodeRecord:
    """The world's verdict and the truth-scored errors; the summary's final keys."""
    report = ep.agent.finish()
    scored = score_episode(ep.world, ep.demo_world, report)
    s = ep.summary
    trajectory = scored.pop("executed_trajectory")
    poses = scored.pop("executed_poses")
    instance = scored.pop("instance")
    s.update(scored)
    s["tracking"] = ep.agent.tracking
    s["failure_module"] = failure_module(s["success"], s)
    s["gradient_health"] = _gradient_health(s)
    s["final_c_pos_m"], s["final_c_ori_deg"] = _final_costs(ep)
    s["replans"] = len(ep.loss_history)
    s.update(work_summary(ep.results))
    s["switches"] = {
        "optim.method": ep.config.optim.method,
        "sparse.selection": ep.config.sparse_selection,
        "sparse.directional_target": ep.config.directional_target,
        "sparse.positional_target": ep.config.positional_target,
        "observation.tracker.keypoints": ep.config.tracker.keypoints,
    }
    s["observer_time_s"] = report["observer_time_s"]
    s["wall_time_s"] = time.perf_counter() - wall_start
    _arm_report(ep)
    return EpisodeRecord(s, trajectory, poses, ep.loss_history, ep.agent.lesson, instance)


def _arm_report(ep: Episode) -> None:
    """Could robot B's arm have executed the commanded hand poses? (IK of each; reported, and a
    failure of module ``other`` when the user asked for the arm with ``optim.reachability``.)"""
    from . import arm

    s = ep.summary
    if "arm_base_placement" not in s:
        s["arm_base_placement"] = ep.agent.place_arm()
    base = np.asarray(s["arm_base_placement"]["arm_base_pose"], np.float32)
    reach = arm.reachability_report(np.concatenate(ep.hand_poses), base, ep.config.optim.tcp_in_rigid)
    s["arm_reachability"] = reach
    if ep.config.optim.reachability and not reach["reachable"] and s["success"]:
        s.update(
            success=False,
            failure_module="other",
            failure=f"the arm cannot reach commanded poses at frames {reach['unreachable_frames'][:10]}",
        )


def _gradient_health(summary: dict) -> float | None:
    """Share of optimiser updates skipped for a non-finite gradient (0 = healthy; None: no optimisation)."""
    iterations = summary.get("iterations", 0)
    return summary.get("skipped_gradient_steps", 0) / iterations if iterations else None


def _final_costs(ep: Episode) -> tuple[float, float]:
    """c_pos [m] and c_ori [deg] of C_sparse as the agent believes them at the end."""
    from . import costs, geometry

    agent = ep.agent
    corr = agent.lesson.correspondences
    last = agent.log[-1]
    import jax.numpy as jnp

    rk = geometry.transform_points(jnp.asarray(last["tool_pose"], jnp.float32), jnp.asarray(last["rigid_body"]))
    dk = jnp.asarray(last["deformable"], jnp.float32)
    target, offsets = (None if x is None else jnp.asarray(x) for x in agent.sparse_targets())
    order = jnp.asarray(corr.plane_order)
    _, terms = costs.keypoint_cost(rk, dk, order, plane_target=target, pair_offsets=offsets)
    c_pos, c_ori = float(terms["c_pos"]), float(costs.orientation_angle(rk[order], dk[order], target))
    return c_pos, float(np.degrees(c_ori))


def run_episode(config: EpisodeConfig, progress: Callable[[str, float], None] | None = None) -> EpisodeRecord:
    """Run one episode (see the module docstring); ``progress(phase, fraction)`` reports progress.

    The summary (flat JSON) holds the outcome (``success``, ``success_reason``, ``success_metrics``,
    ``failure_module``), the transfer (``transfer_method``, ``transfer_keypoint_error_mean_m``), the
    tracking (``tracking_keypoint_error_mean_m``, ``rigid_keypoint_error_*``), the world the agent
    did not know (``physics_mismatch``: parameter -> relative difference from the agent's model;
    ``initial_deformation``), the optimiser's record (``iterations``, ``gradient_health``, final
    keypoint costs as believed) and timings."""
    t_start = time.perf_counter()
    validation.validate_episode_config(config)  # every option, before anything is built
    say = progress or (lambda *_: None)
    ep = None
    phase = "prepare"
    try:
        say("prepare", 0.0)
        ep = prepare(config)
        phase = "demonstrate"
        say("demonstrate", 0.02)
        demonstrate_and_learn(ep)
        phase = "begin"
        say("perceive and transfer", 0.1)
        begin(ep)
        phase = "plan"
        say("plan", 0.15)
        plan(ep)
        phase = "execute"
        execute(ep, say)
        phase = "score"
        record = score(ep, t_start)
    except Exception as err:
        wrapped = episode_error(err, config, ep, phase, t_start)
        if wrapped is err:
            raise
        raise wrapped from err
    say("done", 1.0)
    return record


def episode_error(err: Exception, config: EpisodeConfig, ep: Episode | None, phase: str, t_start: float):
    """The :class:`EpisodeError` of an episode that raised ``err`` in ``phase``, with the summary so far
    (``err`` itself if it is one)."""
    summary = dict(ep.summary) if ep is not None else {"task": config.task, "seed": config.seed}
    module = failure_module_of(err)
    summary.update(
        success=False, failure_module=module, failure=f"{type(err).__name__}: {err}", failed_phase=phase,
        wall_time_s=time.perf_counter() - t_start,
    )  # fmt: skip
    wrapped = err if isinstance(err, EpisodeError) else EpisodeError(module, str(err))
    wrapped.summary = summary
    return wrapped
