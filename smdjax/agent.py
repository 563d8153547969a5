"""The agent: everything the robots decide, from percepts and the observed demonstration only.

The paper's method, in the order an episode calls it (:mod:`smdjax.pipeline`):

1. :meth:`Agent.learn` (sparse correspondences, paper IV.B): the agent builds its own model of the
   demonstration scene from the first percept (:meth:`smdjax.tasks.base.Task.agent_model`: the
   family's generator at quantities estimated from the clouds, registered to them), follows it
   through the demonstration with its own simulator (the demonstrators' commands, corrected by
   each recorded percept), and takes K_r by farthest point sampling of the tool's accumulated
   observed cloud and K_d as its model's skeleton at the final frame; C_sparse keeps the mutual
   nearest neighbours closer than tau (:func:`smdjax.sparse.sparse_correspondences`).
2. :meth:`Agent.begin` (generalisation, paper IV.D): on the execution scene the agent builds its
   model from the first percept and moves the keypoints onto it: the deformable keypoints by
   nearest neighbour in C_dense feature space on the observed clouds (:mod:`smdjax.dense.transfer`),
   the rigid ones by a registration of the demonstration's tool cloud to the new tool's cloud.
3. :meth:`Agent.plan`: the planner (offline stage data or a VLM) on the annotated keypoints.
4. Stages: :meth:`Agent.auxiliary_command` (grasps, lifts, scripted tool primitives on its model),
   :meth:`Agent.optimise` (interaction stages: waypoints by gradient through the rollouts of its
   belief, paper IV.C), and after every executed command :meth:`Agent.update` (predict with its
   simulator, correct against the percept with C_dense matches as anchors).

All public methods run on the agent side of the boundary (:func:`smdjax.boundary.agent_side`): a
read of the world's truth inside them raises. The agent's simulator uses the task's nominal
physics; the world does not.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import costs, geometry, geometry_np, perception, sparse, tracking
from .boundary import agent_side
from .interface import Command, DemoRecord, Percept, driving_fingers, pinch
from .optim import KeypointProblem, OptimConfig, get_optimizer, stage_loss
from .sim.base import SimState, SimulationError
from .sim.health import check_health
from .tasks import get_task

TRANSFER_METHODS = ("dense", "template")
SPARSE_SELECTIONS = ("c_sparse", "generic", "dense_all")
DIRECTIONAL_TARGETS = ("parallel", "demonstration")
POSITIONAL_TARGETS = ("zero", "demonstration")

#: What :meth:`Agent.learn` keeps for the episode (see :meth:`Agent.adopt`).
LEARNED = ("cameras", "demo_tool_poses", "demo_percepts", "lesson_tool_cloud", "lesson")


def agent_method(fn):
    """Run ``fn`` on the agent side of the boundary."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with agent_side():
            return fn(*args, **kwargs)

    return wrapper


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Static options of the agent (plain values).

    Attributes:
      task: task family name; task_config: the task's options (the agent reads only its skills and
        its model's resolution and nominal physics, see each task's ``agent_model``).
      num_rigid_keypoints: N_r; tau: C_sparse distance threshold [m]; num_pairs: N_s.
      horizon_frames, chunk_frames: interaction stages: planned horizon and executed chunk [frames].
      lift_frames: frames of robot A's lifts; grasp_count: particles robot A's gripper holds.
      transfer: ``"dense"`` (C_dense matches; low-confidence keypoints fall back to the agent's own
        template order) or ``"template"`` (the agent's template order only).
      tracker: the belief's registration options; optim: the waypoint optimiser's.
      planner: ``"offline"`` or ``"vlm"``; dense_checkpoint: C_dense checkpoint folder (None: committed).
      sparse_selection: which keypoint pairs constrain the interaction stages: ``"c_sparse"`` (the
        paper's mutual nearest neighbours closer than tau), ``"generic"`` (pairs by generic-feature
        similarity, the ablation without C_sparse) or ``"dense_all"`` (every rigid keypoint with its
        nearest deformable one closer than tau, the fully dense baseline); see :mod:`smdjax.evaluation.baselines`.
      directional_target: ``"parallel"`` (the paper's c_ori: the two keypoint planes parallel) or
        ``"demonstration"`` (the planes in their relative orientation at the demonstration's end);
        see :mod:`smdjax.costs`.
      positional_target: ``"zero"`` (the paper's c_pos: each rigid keypoint onto its deformable one) or
        ``"demonstration"`` (each pair at its offset at the demonstration's end); see :mod:`smdjax.costs`.
    """

    task: str = "racket"
    task_config: dict = dataclasses.field(default_factory=dict, hash=False)
    num_rigid_keypoints: int = 40
    tau: float = 0.05
    num_pairs: int = 4
    horizon_frames: int = 30
    chunk_frames: int = 15
    lift_frames: int = 10
    grasp_count: int = 3
    transfer: str = "dense"
    tracker: tracking.TrackerConfig = dataclasses.field(default_factory=tracking.TrackerConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    planner: str = "offline"
    dense_checkpoint: str | None = None
    observation_seed: int = 0
    sparse_selection: str = "c_sparse"
    directional_target: str = "parallel"
    positional_target: str = "zero"


@dataclasses.dataclass(frozen=True, eq=False)
class Lesson:
    """What the agent learned from the demonstration.

    Attributes:
      model: its model of the demonstration scene (t = 0).
      tool_cloud: ``(N, 3)`` [m] the tool's observed points, tool frame.
      rigid_keypoints: ``(N_r, 3)`` [m] K_r, tool frame.
      skeleton_start, skeleton_final: ``(N_d, 3)`` [m] K_d at the first and the final frame.
      skeleton_visible: ``(N_d,)`` bool, K_d on faces the cameras saw at the first frame.
      deformable_cloud: ``(M, 3)`` [m] the deformable's cloud at the first frame (C_dense reference).
      correspondences: C_sparse.
      final_positions: ``(P, 3)`` [m] the model's particles at the final frame (believed).
      final_tool_pose: ``(7,)`` the tool's pose at the final frame.
      tracking: the belief's registration diagnostics per recorded frame.
    """

    model: object
    tool_cloud: np.ndarray
    rigid_keypoints: np.ndarray
    skeleton_start: np.ndarray
    skeleton_final: np.ndarray
    skeleton_visible: np.ndarray
    deformable_cloud: np.ndarray
    correspondences: sparse.SparseCorrespondences
    final_positions: np.ndarray
    final_tool_pose: np.ndarray
    tracking: list


@dataclasses.dataclass(frozen=True, eq=False)
class StageRequest:
    """One re-plan of an interaction stage as the optimiser gets it (:meth:`Agent.stage_request`).

    Attributes:
      scene: the belief's scene (robot A holding what it holds); remaining: frames to plan.
      state: ``(R, P, 3)`` the belief's state, once per restart (``R = config.restarts``).
      pose: ``(7,)`` the tool's pose now; reference: ``(K, 7)`` the waypoints the offsets start from.
      targets: ``(R, F + 1, H, 4)`` robot A's grasp targets; problem: the stage's keypoint costs.
      config: the optimiser's options of this re-plan; first: the stage's first plan (not warm).
    """

    scene: object
    state: SimState
    pose: np.ndarray
    reference: np.ndarray
    targets: np.ndarray
    problem: KeypointProblem
    config: OptimConfig
    remaining: int
    first: bool

    def arguments(self) -> tuple:
        """The optimiser's positional arguments after the rollout (:func:`smdjax.optim.optimize_stage`)."""
        return self.state, self.pose, self.reference, self.targets, self.problem, self.config


def no_motion_cost(rollout, request: StageRequest) -> float:
    """The keypoint cost ``w_pos c_pos + w_ori c_ori`` of not moving at all over ``request``'s horizon."""
    opt = request.config
    stay = jnp.broadcast_to(jnp.asarray(request.pose), (opt.num_waypoints, 7))
    zeros = jnp.zeros((opt.restarts, opt.num_waypoints, 6))
    targets = jnp.asarray(request.targets, jnp.float32)
    pose = jnp.asarray(request.pose)
    _, terms = stage_loss(zeros, stay, pose, request.state, targets, request.problem, rollout, opt)
    return float(opt.w_pos * terms["c_pos"][0] + opt.w_ori * terms["c_ori"][0])


class Belief:
    """The agent's simulator of the scene: its model, one particle state, what its fingers hold.

    ``predict(command)`` rolls the model forward with the commanded motions; ``correct(percept)``
    registers the prediction to the observed clouds (:class:`smdjax.tracking.Observer`), robot A's
    held particles anchored at its fingers. Each of robot A's fingers holds one particle of the
    model (or none), like the world's (:func:`smdjax.interface.pinch`)."""

    def __init__(self, model, backend, observer: tracking.Observer):
        self.model = model
        self.backend = backend
        self.observer = observer
        q = jnp.asarray(model.scene.initial_positions())[None]
        self.state = SimState(q, jnp.zeros_like(q))
        self.finger_particles = np.zeros(0, np.int64)  # per finger: the particle it holds, -1: none
        self.offsets = np.zeros((0, 3), np.float32)  # per finger: particle - finger at the pinch [m]
        self._scenes: dict = {}

    @property
    def positions(self) -> np.ndarray:
        """``(P, 3)`` [m] the believed particle positions."""
        return np.asarray(self.state.particle_q[0])

    @property
    def held(self) -> np.ndarray:
        """``(H,)`` the particles held, each once (the first finger on a particle drives it)."""
        return self.finger_particles[self._driving()]

    def _driving(self) -> np.ndarray:
        return driving_fingers(self.finger_particles)

    def scene(self, held: np.ndarray):
        """The model's scene with robot A holding ``held`` (cached: one compiled rollout per grasp)."""
        key = tuple(int(i) for i in held)
        if key not in self._scenes:
            self._scenes[key] = dataclasses.replace(self.model.scene, grasp_indices=np.asarray(held, np.int32))
        return self._scenes[key]

    def hold(self, particles: np.ndarray, fingers: np.ndarray) -> None:
        """Robot A's fingers at ``fingers (G, 3)`` [m] hold ``particles (G,)`` of the model (the
        agent's own grasp: it closes its fingers on particles it chose)."""
        self.finger_particles = np.asarray(particles, np.int64)
        self.offsets = (self.positions[self.finger_particles] - np.asarray(fingers)).astype(np.float32)

    def pinch(self, command: Command) -> None:
        """Fingers of ``command`` that close take hold of the model's cloth (:func:`pinch`), fingers
        that open let go (replaying another robot's commands, e.g. the demonstration's)."""
        closed = np.asarray(command.grasp_closed) > 0.5
        g = closed.shape[1]
        if self.finger_particles.shape[0] != g:
            self.finger_particles, self.offsets = np.full(g, -1, np.int64), np.zeros((g, 3), np.float32)
        closing = closed.any(axis=0) & (self.finger_particles < 0)
        if closing.any():
            first = np.argmax(closed, axis=0)  # the frame at which each finger closes
            points = np.asarray(command.grasp_points)[first, np.arange(g)][closing]
            n_cloth = self.model.scene.cloth.num_particles
            ids = pinch(self.positions[:n_cloth], self.model.scene.cloth.faces, points)
            self.finger_particles[closing] = ids
            self.offsets[closing] = np.where(ids[:, None] >= 0, self.positions[np.maximum(ids, 0)] - points, 0.0)
        opened = ~closed.any(axis=0)
        self.finger_particles[opened] = -1
        self.offsets[opened] = 0.0

    def targets(self, command: Command) -> np.ndarray:
        """``(F + 1, H, 4)`` grasp targets of the held particles under ``command``."""
        drive = self._driving()
        points = np.asarray(command.grasp_points, np.float32)[:, drive] + self.offsets[drive][None]
        closed = np.asarray(command.grasp_closed, np.float32)[:, drive, None]
        return np.concatenate([points, closed], axis=-1)

    def predict(self, command: Command) -> tuple[SimState, bool]:
        """The state after ``command`` by the model's own simulator, and whether it stayed healthy (a
        prediction that blew up is replaced by the current state: the correction then starts there)."""
        scene, poses, targets = self.prediction_inputs(command)
        rollout = self.backend.make_rollout(scene, 1, command.num_frames)
        state, trajectory = rollout(self.state, jnp.asarray(poses[None]), jnp.asarray(targets[None]))
        return self.checked(scene, state, trajectory)

    def prediction_inputs(self, command: Command) -> tuple:
        """What :meth:`predict` simulates: ``(scene, tool poses (F + 1, 7), grasp targets (F + 1, H, 4))``."""
        return self.scene(self.held), np.asarray(command.tool_poses), self.targets(command)

    def checked(self, scene, state: SimState, trajectory) -> tuple[SimState, bool]:
        """``state`` after the prediction's ``trajectory (1, F + 1, P, 3)`` of ``scene``, or the current
        state with zero velocity if it blew up; and whether it stayed healthy."""
        try:
            check_health(np.asarray(trajectory), scene)
        except SimulationError:
            return SimState(self.state.particle_q, jnp.zeros_like(self.state.particle_qd)), False
        return jax.block_until_ready(state), True

    def correct(self, predicted: SimState, percept: Percept, command: Command) -> dict:
        """Register ``predicted`` to ``percept``; the held particles are anchored at the fingers."""
        last = self.targets(command)[-1]
        held = last[:, 3] > 0.5
        q, info = self.observer.estimate(
            np.asarray(predicted.particle_q[0]),
            percept.clouds,
            np.asarray(percept.tool_pose),
            anchors=self.held[held],
            anchor_targets=last[held, :3],
            anchor_weights=np.ones(int(held.sum()), np.float32),
        )
        self.state = SimState(jnp.asarray(q)[None], predicted.particle_qd)
        return {"frame": int(percept.frame), **info}


def _replay_command(record: DemoRecord, start: int, end: int) -> Command:
    """The demonstrators' commands from frame ``start`` to ``end``."""
    return Command(
        record.tool_poses[start : end + 1], record.grasp_points[start : end + 1], record.grasp_closed[start : end + 1]
    )


class Agent:
    """The agent of one episode (see the module docstring). Build with an :class:`AgentConfig`."""

    def __init__(self, config: AgentConfig, backend):
        if config.transfer not in TRANSFER_METHODS:
            raise ValueError(f"demo.transfer must be one of {TRANSFER_METHODS}, got {config.transfer!r}")
        if config.sparse_selection not in SPARSE_SELECTIONS:
            raise ValueError(f"sparse.selection must be one of {SPARSE_SELECTIONS}, got {config.sparse_selection!r}")
        if config.directional_target not in DIRECTIONAL_TARGETS:
            raise ValueError(
                f"sparse.directional_target must be one of {DIRECTIONAL_TARGETS}, got {config.directional_target!r}"
            )
        if config.positional_target not in POSITIONAL_TARGETS:
            raise ValueError(
                f"sparse.positional_target must be one of {POSITIONAL_TARGETS}, got {config.positional_target!r}"
            )
        self.config = config
        self.task = get_task(config.task)
        self.backend = backend
        self.log: list[dict] = []  # believed keypoints per frame (scored against the truth afterwards)
        self.tracking: list[dict] = []
        self.lesson: Lesson | None = None
        self.belief: Belief | None = None
        self.fingers = np.zeros((0, 3), np.float32)
        self.closed = np.zeros(0, np.float32)
        self.tool_pose = None

    # ------------------------------------------------------------------ dense model
    @functools.cached_property
    def dense_model(self):
        from .dense import load_model

        return load_model(self.config.dense_checkpoint)

    def _observer(self, model, dense: str) -> tracking.Observer:
        cfg = dataclasses.replace(self.config.tracker, dense=dense)
        return tracking.Observer(
            model.scene, self.cameras, cfg, seed=self.config.observation_seed, dense_model=self._dense
        )

    def _dense(self):
        return self.dense_model

    # ------------------------------------------------------------------ 1. learn from the demonstration
    @agent_method
    def learn(self, record: DemoRecord) -> Lesson:
        """C_sparse from the observed demonstration (see the module docstring)."""
        cfg = self.config
        first = record.percepts[0]
        self.cameras = tuple(first.cameras)
        self.demo_tool_poses = np.asarray(record.tool_poses, np.float32)
        self.demo_percepts = tuple(record.percepts)
        tool_cloud = perception.body_cloud(record.percepts)
        self.lesson_tool_cloud = tool_cloud
        model = self.task.agent_model(cfg.task_config, first, tool_cloud, record.tool_poses[0])
        belief = Belief(model, self.backend, self._observer(model, "off"))
        skeleton = sparse.check_deformable_keypoints(model.deformable_skeleton)
        start_q = belief.positions
        diagnostics = []
        for prev, percept in zip(record.percepts[:-1], record.percepts[1:]):
            command = _replay_command(record, prev.frame, percept.frame)
            belief.pinch(command)
            predicted, healthy = belief.predict(command)
            diagnostics.append({**belief.correct(predicted, percept, command), "prediction_healthy": healthy})
        final_q = belief.positions
        kr_idx = sparse.rigid_keypoints(tool_cloud, cfg.num_rigid_keypoints)
        rigid_keypoints = tool_cloud[kr_idx]
        kr_world = geometry_np.transform_points(record.tool_poses[-1], rigid_keypoints)
        corr = self._pairs(kr_world, final_q[skeleton], rigid_keypoints, record)
        visible = tracking.visible_particles(
            self.cameras, start_q[: model.scene.cloth.num_particles], model.scene.cloth.faces
        )
        self.lesson = Lesson(
            model=model,
            tool_cloud=tool_cloud,
            rigid_keypoints=rigid_keypoints,
            skeleton_start=start_q[skeleton],
            skeleton_final=final_q[skeleton],
            skeleton_visible=visible[skeleton],
            deformable_cloud=np.asarray(first.clouds["deformable"], np.float32),
            correspondences=corr,
            final_positions=final_q,
            final_tool_pose=np.asarray(record.tool_poses[-1], np.float64),
            tracking=diagnostics,
        )
        return self.lesson

    def adopt(self, teacher: Agent) -> None:
        """Start from ``teacher``'s lesson: what :meth:`learn` keeps (:data:`LEARNED`), so episodes that
        share one demonstration observe and learn it once."""
        unknown = set(vars(teacher)) - set(vars(self)) - set(LEARNED) - {"dense_model"}
        if unknown:
            raise RuntimeError(f"Agent.learn kept {sorted(unknown)}, which Agent.adopt does not copy (LEARNED)")
        for name in LEARNED:
            setattr(self, name, getattr(teacher, name))

    def _pairs(self, kr_world, kd_world, rigid_keypoints, record: DemoRecord) -> sparse.SparseCorrespondences:
        """The keypoint pairs of the demonstration's final state (``AgentConfig.sparse_selection``)."""
        cfg = self.config
        if cfg.sparse_selection == "c_sparse":
            return sparse.sparse_correspondences(kr_world, kd_world, rigid_keypoints, cfg.tau, cfg.num_pairs)
        from .evaluation import baselines

        if cfg.sparse_selection == "dense_all":
            return baselines.dense_all_correspondences(kr_world, kd_world, rigid_keypoints, cfg.tau)
        last = record.percepts[-1]
        tool_cloud = geometry_np.transform_points(record.tool_poses[-1], self.lesson_tool_cloud)
        return baselines.generic_sparse_correspondences(
            kr_world, kd_world, rigid_keypoints, tool_cloud, last.clouds["deformable"], cfg.num_pairs
        )

    # ------------------------------------------------------------------ 2. the execution scene
    @agent_method
    def begin(self, percept: Percept, same_object: bool) -> dict:
        """Build the model of the execution scene and move the keypoints onto it.

        ``same_object``: the execution instance is the demonstrated one (the user says so), so the
        demonstration's model and keypoints are reused. Returns the transfer record."""
        lesson = self.lesson
        self.cameras = tuple(percept.cameras)
        self.first_percept = percept
        self.fingers, self.closed = np.asarray(percept.grasp_points), np.asarray(percept.grasp_closed, np.float32)
        if percept.tool_in_hand:
            tool_pose = np.asarray(percept.tool_pose, np.float64)
        else:
            tool_pose = self._locate_tool(percept)
        self.tool_pose = tool_pose.astype(np.float32)
        if same_object:
            model = lesson.model
            skeleton_particles = np.asarray(model.deformable_skeleton, np.int32)
            rigid_keypoints = lesson.rigid_keypoints
            record = {"transfer_method": "same_object"}
        else:
            tool_cloud = perception.body_cloud([percept], poses=[tool_pose])
            model = self.task.agent_model(self.config.task_config, percept, tool_cloud, tool_pose)
            from .dense.rigid import transfer_rigid_keypoints

            rigid = transfer_rigid_keypoints(lesson.tool_cloud, lesson.rigid_keypoints, tool_cloud)
            rigid_keypoints = rigid.positions
            skeleton_particles, record = self._transfer_deformable(model, percept)
            record["transfer_rigid"] = {
                "confidence_mean": float(np.mean(rigid.confidence)),
                "fitness": float(rigid.fitness),
                "scale": [float(v) for v in rigid.scale],
            }
        self.model = model
        dense = self.config.tracker.dense
        self.belief = Belief(model, self.backend, self._observer(model, dense))
        self.skeleton_particles = np.asarray(skeleton_particles, np.int32)
        self.rigid_keypoints = np.asarray(rigid_keypoints, np.float32)
        corr = lesson.correspondences
        keypoints = self.skeleton_particles[corr.deformable_indices]
        if dense != "off":
            self.belief.observer.start_dense(percept.clouds, keypoints, self.belief.positions)
        self._log(percept.frame)
        return record

    def _locate_tool(self, percept: Percept) -> np.ndarray:
        """The tool's pose from its observed cloud: the demonstration's tool cloud registered to it,
        started from the demonstration's initial tool pose (tools start in similar places)."""
        lesson = self.lesson
        start = np.asarray(lesson.model.rigid_initial_pose, np.float64)
        reg = perception.register_rigid(
            lesson.tool_cloud, percept.clouds["rigid"], start, yaw_candidates_deg=(0.0, 90.0, 180.0, 270.0)
        )
        return reg.pose

    def _transfer_deformable(self, model, percept: Percept) -> tuple[np.ndarray, dict]:
        """K_d on the new model: C_dense matches on the observed clouds snapped to the model's particles
        (same visibility), low-confidence ones replaced by the model's own skeleton (its template order)."""
        lesson = self.lesson
        template = np.asarray(model.deformable_skeleton, np.int32)
        if len(template) != len(lesson.skeleton_start):
            raise ValueError(f"the agent's models disagree on K_d: {len(template)} vs {len(lesson.skeleton_start)}")
        if self.config.transfer == "template":
            return template, {"transfer_method": "template"}
        from .dense.transfer import transfer_particles

        q = model.scene.initial_positions()[: model.scene.cloth.num_particles]
        result = transfer_particles(
            self.dense_model, lesson.deformable_cloud, lesson.skeleton_start, percept.clouds["deformable"], q,
            fallback_particles=template, source_visible=lesson.skeleton_visible,
            target_visible=tracking.visible_particles(self.cameras, q, model.scene.cloth.faces),
        )  # fmt: skip
        return result.particles, {"transfer_method": "dense", "transfer_dense": result.record()}

    @agent_method
    def place_arm(self) -> dict:
        """Robot B's arm base: the user's (``optim.arm_base_pose``), or placed on the table where the
        arm reaches the demonstration's tool poses beside the model's deformable (:mod:`smdjax.arm`).
        With ``optim.reachability`` the optimiser then keeps the waypoints reachable."""
        from . import arm

        opt = self.config.optim
        if opt.arm_base_pose is not None:
            base, record = (
                arm.resolve_arm_base_pose(opt.arm_base_pose, self.model.scene),
                {"placement": "optim.arm_base_pose"},
            )
        else:
            base, record = arm.place_arm_base(self.demo_tool_poses, self.model.scene, opt.tcp_in_rigid)
        record["arm_base_pose"] = [float(v) for v in base]
        placed = dataclasses.replace(opt, arm_base_pose=tuple(record["arm_base_pose"]))
        self.config = dataclasses.replace(self.config, optim=placed)
        return record

    # ------------------------------------------------------------------ 3. plan
    @agent_method
    def annotated_keypoints(self):
        """The planner's keypoints: K_r at the tool's pose and K_d on the model, ids and regions."""
        from .planning import build_annotated_keypoints, deformable_regions_from_particles

        corr = self.lesson.correspondences
        q0 = self.belief.positions
        return build_annotated_keypoints(
            geometry_np.transform_points(self.tool_pose, self.rigid_keypoints),
            q0[self.skeleton_particles],
            sparse_pairs_local=list(zip(corr.rigid_indices.tolist(), corr.deformable_indices.tolist())),
            deformable_region_rows=deformable_regions_from_particles(self.skeleton_particles, self.model.regions, q0),
            rigid_grasp_point=np.asarray(self.tool_pose[:3]),
        )

    @agent_method
    def plan(self):
        """Stages from the planner: the offline stage data, or a VLM shown the annotated keypoints over
        the scene's observed clouds and a few observed frames of the demonstration."""
        from .planning import make_planner
        from .planning.images import episode_planner_images, frame_indices

        keypoints = self.annotated_keypoints()
        images = ()
        if self.config.planner != "offline":
            clouds = lambda p: [p.clouds["rigid"], p.clouds["deformable"], p.clouds["loose"]]  # noqa: E731
            demo = [clouds(self.demo_percepts[k]) for k in frame_indices(len(self.demo_percepts))]
            images = episode_planner_images(keypoints, clouds(self.first_percept), demo)
        planner = make_planner(
            {"planner": self.config.planner, "task": self.config.task, "stage_data": self.model.stages or None}
        )
        return planner.plan(f"task {self.config.task}", keypoints, tuple(images))

    # ------------------------------------------------------------------ 4. act
    @agent_method
    def auxiliary_command(self, stage, num_rigid: int) -> Command | None:
        """The command of an auxiliary stage, or ``None`` when it moves nothing (see :meth:`hold_command`)."""
        cfg = self.config
        if stage.object == "deformable":
            if stage.operation in ("grasp", "grasp_lift", "lift"):
                particle = int(self.skeleton_particles[int(stage.keypoint_id) - num_rigid])
                grasp = self.task.grasp_particles(self.model, particle, cfg.grasp_count)
                start = self.belief.positions[grasp]
                self.belief.hold(grasp, start)
                height = 0.0 if stage.operation == "grasp" else self.task.default_lift_height(self.model)
                height = float(stage.params.get("height_m", height))
                lift = self.task.lift_targets(self.model, start, cfg.lift_frames, height)
                poses = np.broadcast_to(self.tool_pose, (cfg.lift_frames + 1, 7))
                closed = np.ones(lift.shape[:2], np.float32)
                return Command(np.asarray(poses, np.float32), lift, closed)
            if stage.operation == "release":
                self.closed = np.zeros_like(self.closed)
                return None
            if stage.operation == "hold":
                return None
            raise ValueError(
                f"stage {stage.name!r}: auxiliary operation {stage.operation!r} on the deformable is not "
                "implemented (known: grasp, grasp_lift, lift, hold, release)"
            )
        if stage.operation in ("grasp", "release", "hold"):
            return None  # robot B holds the tool from the start of the episode (see the pipeline)
        path = self.task.rigid_primitive(self.model, stage.operation, self.tool_pose, dict(stage.params))
        return self.hold_command(np.asarray(path, np.float32))

    def hold_command(self, tool_poses: np.ndarray) -> Command:
        """Robot B follows ``tool_poses (F + 1, 7)``; robot A's fingers stay as they are."""
        return Command.hold(tool_poses, self.fingers, self.closed)

    @agent_method
    def optimise(self, stage, num_rigid: int, remaining: int, warm) -> tuple[Command, object, dict]:
        """One re-plan of an interaction stage: waypoints over ``remaining`` frames by gradient through
        the belief's rollouts; returns the command of the next chunk, the optimiser's result and a record."""
        request = self.stage_request(stage, num_rigid, remaining, warm)
        rollout = self.backend.make_rollout(request.scene, request.config.restarts, remaining)
        record = {}
        if request.first:  # reference point for the report: the loss of not moving at all
            record["keypoint_cost_no_motion"] = no_motion_cost(rollout, request)
        optimizer = get_optimizer(request.config.method)
        step = optimizer.make_step(rollout, request.config)
        result = optimizer(rollout, *request.arguments(), step_fn=step)
        return self.stage_command(request, result, record)

    @agent_method
    def stage_request(self, stage, num_rigid: int, remaining: int, warm) -> StageRequest:
        """What the optimiser of one re-plan gets (see :meth:`optimise`); ``warm``: the previous
        re-plan's waypoints ``(K, 7)``, ``None`` for the stage's first plan."""
        opt = self.config.optim
        problem = self.interaction_problem(stage, num_rigid)
        state = SimState(
            jnp.repeat(self.belief.state.particle_q, opt.restarts, 0),
            jnp.repeat(self.belief.state.particle_qd, opt.restarts, 0),
        )
        hold = self.hold_command(np.broadcast_to(self.tool_pose, (remaining + 1, 7)))
        targets = np.broadcast_to(self.belief.targets(hold), (opt.restarts,) + self.belief.targets(hold).shape)
        pose = np.asarray(self.tool_pose, np.float32)
        if warm is None:
            reference, stage_opt = self._initial_waypoints(problem, pose), opt
        else:
            reference = warm
            stage_opt = dataclasses.replace(opt, steps=opt.replan_steps, learning_rate=2 * opt.final_learning_rate)
        scene = self.belief.scene(self.belief.held)
        return StageRequest(scene, state, pose, reference, targets, problem, stage_opt, remaining, warm is None)

    @agent_method
    def stage_command(self, request: StageRequest, result, record: dict) -> tuple[Command, object, dict]:
        """The command of the next chunk of ``request``'s optimised ``result``; the result; the record."""
        record["iterations"] = len(result.terms_history)
        chunk = min(self.config.chunk_frames, request.remaining)
        return self.hold_command(np.asarray(result.poses[: chunk + 1], np.float32)), result, record

    def interaction_problem(self, stage, num_rigid: int) -> KeypointProblem:
        """The positional and directional keypoint costs of ``stage``'s pairs on the agent's model."""
        corr = self.lesson.correspondences
        rigid_rows = np.array([r for r, _ in stage.pairs], np.int32)
        deform_rows = np.array([d - num_rigid for _, d in stage.pairs], np.int32)
        same = np.array_equal(rigid_rows, corr.rigid_indices) and np.array_equal(deform_rows, corr.deformable_indices)
        kr, kd = self._demonstrated_pairs(rigid_rows, deform_rows)
        # another set of pairs than C_sparse: its own best plane triple in the demonstration
        plane_order = corr.plane_order if same else sparse.best_plane_triple(kr, kd)
        rigid_pairs = self.rigid_keypoints[rigid_rows]
        return KeypointProblem(
            rigid_body_points=rigid_pairs.astype(np.float32),
            deformable_particles=self.skeleton_particles[deform_rows].astype(np.int32),
            deformable_offsets=np.zeros_like(rigid_pairs, np.float32),
            plane_order=np.asarray(plane_order, np.int32),
            table_points=self.rigid_keypoints.astype(np.float32),
            plane_target=self.plane_target(kr[plane_order], kd[plane_order]),
            pair_offsets=self.pair_offsets(kr, kd, plane_order),
        )

    def pair_offsets(self, rigid: np.ndarray, deformable: np.ndarray, plane_order) -> np.ndarray | None:
        """The positional target of ``sparse.positional_target`` for ``(N_s, 3)`` keypoint pairs [m] of the
        demonstration's final state: None (coinciding keypoints) or their offsets there."""
        if self.config.positional_target == "zero":
            return None
        return costs.demonstration_pair_offsets(rigid, deformable, plane_order)

    def _demonstrated_pairs(self, rigid_rows: np.ndarray, deform_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rigid and deformable keypoints ``(N_s, 3)`` [m] of these rows at the demonstration's end."""
        lesson = self.lesson
        kr = geometry_np.transform_points(lesson.final_tool_pose, lesson.rigid_keypoints)[rigid_rows]
        return kr, lesson.skeleton_final[deform_rows]

    def sparse_targets(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """:meth:`plane_target` and :meth:`pair_offsets` of C_sparse."""
        corr = self.lesson.correspondences
        kr, kd = self._demonstrated_pairs(corr.rigid_indices, corr.deformable_indices)
        order = corr.plane_order
        return self.plane_target(kr[order], kd[order]), self.pair_offsets(kr, kd, order)

    def plane_target(self, rigid_plane: np.ndarray, deformable_plane: np.ndarray) -> np.ndarray | None:
        """The directional target of ``sparse.directional_target`` for the ``(3, 3)`` plane keypoints [m]
        of the demonstration's final state: None (parallel planes) or their relative orientation."""
        if self.config.directional_target == "parallel":
            return None
        return costs.demonstration_plane_target(rigid_plane, deformable_plane)

    def _initial_waypoints(self, problem: KeypointProblem, pose: np.ndarray) -> np.ndarray:
        """The first guess of the waypoints: all at the current pose (``stay``), or along the geodesic
        to the pose aligning the rigid keypoints with the deformable ones now (``kabsch``)."""
        opt = self.config.optim
        if opt.initial_guess not in ("kabsch", "stay"):
            raise ValueError(f"optim.initial_guess must be 'kabsch' or 'stay', got {opt.initial_guess!r}")
        goal = jnp.asarray(pose)
        if opt.initial_guess == "kabsch":
            deform = self.belief.state.particle_q[0][jnp.asarray(problem.deformable_particles)]
            goal = geometry.fit_rigid_transform(jnp.asarray(problem.rigid_body_points), deform)
        fractions = jnp.arange(1, opt.num_waypoints + 1) / opt.num_waypoints
        return np.asarray(geometry.pose_interpolate(jnp.asarray(pose)[None], goal[None], fractions), np.float32)

    @agent_method
    def update(self, command: Command, percept: Percept) -> None:
        """After ``command`` was executed: predict with the model, correct against ``percept``."""
        with self.belief.observer.timed("belief_rollout"):
            predicted, healthy = self.belief.predict(command)
        self.absorb(command, percept, predicted, healthy)

    @agent_method
    def absorb(self, command: Command, percept: Percept, predicted: SimState, healthy: bool) -> None:
        """:meth:`update` after the belief's prediction (``predicted``, ``healthy``: :meth:`Belief.predict`)."""
        info = self.belief.correct(predicted, percept, command)
        self.tracking.append({**info, "prediction_healthy": healthy})
        self.tool_pose = np.asarray(percept.tool_pose, np.float32)
        self.fingers = np.asarray(command.grasp_points[-1], np.float32)
        self.closed = np.asarray(command.grasp_closed[-1], np.float32)
        self._log(percept.frame)

    def _log(self, frame: int) -> None:
        corr = self.lesson.correspondences
        particles = self.skeleton_particles[corr.deformable_indices]
        template = self.model.deformable_template
        self.log.append(
            {
                "frame": int(frame),
                "deformable": self.belief.positions[particles].copy(),
                "deformable_layer": np.asarray(template[particles, 2]).copy(),
                "rigid_body": self.rigid_keypoints[corr.rigid_indices].copy(),
                "tool_pose": np.asarray(self.tool_pose, np.float64).copy(),
            }
        )

    @agent_method
    def finish(self) -> dict:
        """Wait for background work; the agent's report for scoring (its beliefs, never the truth)."""
        self.belief.observer.finish()
        corr = self.lesson.correspondences
        return {
            "log": self.log,
            "demo_deformable_start": self.lesson.skeleton_start[corr.deformable_indices],
            "demo_deformable_layer": np.asarray(
                self.lesson.model.deformable_template[self.lesson.model.deformable_skeleton[corr.deformable_indices], 2]
            ),
            "demo_rigid_body": self.lesson.rigid_keypoints[corr.rigid_indices],
            "observer_time_s": self.belief.observer.timing_report(),
        }
