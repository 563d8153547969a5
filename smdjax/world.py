"""The world: the truth of one task instance, its simulation, its cameras and its success check.

A :class:`World` holds everything the agent must not read (inside a :class:`~smdjax.boundary.Truth`
container): the instance's meshes and particle ids, its physical parameters drawn per seed
(:func:`draw_physics`), its initial deformation, the simulator state, which particles robot A's
fingers actually pinch and where the tool really sits in robot B's hand. The agent talks to it
through two plain records:

* :class:`Percept` (world -> agent): segmented, partial, noisy depth clouds of the depth cameras, the
  cameras' poses, and the robots' own state (robot B's end-effector pose, robot A's finger points and
  whether they are closed);
* :class:`Command` (agent -> world): robot B's end-effector poses and robot A's finger points and
  closures over a chunk of frames.

Grasping is physical, not by index: when a finger closes at a point, the world pinches the particle
of the cloth's upper surface nearest to it within :data:`~smdjax.interface.PINCH_RADIUS` (a gripper
coming from above, :func:`~smdjax.interface.pinch`) and holds it at the finger's offset from then
on; a finger that closes on nothing holds nothing. The tool moves with
robot B's hand: ``true tool pose = hand pose * (the tool's pose in the hand)``, where the tool's
pose in the hand is fixed when the hand closes on it (:meth:`World.grasp_tool`) from where the
agent believed the tool to be.

After the episode :func:`score_episode` compares what the agent believed (its keypoint log) with the
truth: the success check, the transfer and tracking errors of the keypoints, and the module a
failure is attributed to (:mod:`smdjax.diagnosis`).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from . import geometry_np, observe
from .boundary import Truth, world_only
from .interface import Command, DemoRecord, Percept, driving_fingers, pinch
from .sim.base import SceneSpec, SimState
from .sim.health import check_health

#: Physical parameters drawn per instance and their default relative half-ranges: each is the task's
#: nominal value times a factor drawn uniformly from ``[1 - r, 1 + r]`` (seeded by the instance seed).
DEFAULT_PHYSICS_MISMATCH = {
    "stretch_stiffness": 0.3,
    "bend_stiffness": 0.3,
    "damping": 0.3,  # the cloth's stretch and bend damping (one factor)
    "friction": 0.3,
    "particle_mass": 0.3,
}
#: The world integrates with this many times the task's substeps per frame: the truth is simulated
#: more finely than the agent's model, and stays stable across the drawn physics (measured: book seed
#: 0's demonstration blows up with its draw at 16 substeps, succeeds at 32).
WORLD_SUBSTEP_FACTOR = 2
# salt mixed into the instance seed so the physics draw is independent of the shape draw
_PHYSICS_SALT = 104729


def physics_options(task_config: dict | None) -> dict:
    """The physics-mismatch options of a task config: ``task_config.physics_mismatch`` (``False`` or
    ``{}`` switches the draw off; a dict overrides :data:`DEFAULT_PHYSICS_MISMATCH` per parameter)."""
    raw = (task_config or {}).get("physics_mismatch", None)
    if raw is None:
        return dict(DEFAULT_PHYSICS_MISMATCH)
    if raw is False:
        return {}
    if not isinstance(raw, dict):
        raise ValueError(f"task_config.physics_mismatch must be false or a mapping, got {raw!r}")
    unknown = set(raw) - set(DEFAULT_PHYSICS_MISMATCH)
    if unknown:
        raise ValueError(
            f"task_config.physics_mismatch: unknown parameter(s) {sorted(unknown)}; known: "
            f"{sorted(DEFAULT_PHYSICS_MISMATCH)}"
        )
    opts = {**DEFAULT_PHYSICS_MISMATCH, **raw}
    for name, r in opts.items():
        if not (isinstance(r, (int, float)) and 0.0 <= r < 1.0):
            raise ValueError(f"task_config.physics_mismatch.{name} must be in [0, 1), got {r!r}")
    return {k: float(v) for k, v in opts.items() if v > 0}


def draw_physics(scene: SceneSpec, seed: int, options: dict) -> tuple[SceneSpec, dict]:
    """The instance's own physics: ``scene`` with its parameters scaled by seeded factors.

    Args:
      scene: the scene at the task's nominal physics.
      seed: the instance seed.
      options: parameter -> relative half-range (see :data:`DEFAULT_PHYSICS_MISMATCH`).

    Returns:
      ``(scene, factors)``: the drawn scene and parameter -> factor (1.0 = nominal).
    """
    rng = np.random.default_rng([int(seed), _PHYSICS_SALT])
    factors = {name: float(1.0 + rng.uniform(-r, r)) for name, r in sorted(options.items())}
    f = lambda name: factors.get(name, 1.0)  # noqa: E731
    cloth = dataclasses.replace(
        scene.cloth,
        stretch_stiffness=scene.cloth.stretch_stiffness * f("stretch_stiffness"),
        bend_stiffness=scene.cloth.bend_stiffness * f("bend_stiffness"),
        stretch_damping=scene.cloth.stretch_damping * f("damping"),
        bend_damping=scene.cloth.bend_damping * f("damping"),
        particle_mass=scene.cloth.particle_mass * f("particle_mass"),
    )
    return dataclasses.replace(scene, cloth=cloth, friction=scene.friction * f("friction")), factors


@dataclasses.dataclass(frozen=True, eq=False)
class _Motion:
    """One command as the world simulates it: the scene holding the pinched particles, the tool's
    true poses ``rigid (F + 1, 7)``, the pinched particles' targets ``(F + 1, H, 4)``, and the command."""

    scene: SceneSpec
    rigid: np.ndarray
    targets: np.ndarray
    poses: np.ndarray
    points: np.ndarray
    closed: np.ndarray

    @property
    def frames(self) -> int:
        return int(self.rigid.shape[0]) - 1


class World:
    """One task instance with its truth (see the module docstring).

    Build with :func:`make_world`. Methods: :meth:`observe`, :meth:`step`, :meth:`grasp_tool`,
    :meth:`demonstrate`; the truth is read after the episode by :func:`score_episode`.
    """

    def __init__(self, task, instance, backend, cameras, observation_seed: int, physics_factors: dict):
        self.task_name = instance.name
        self.frame = 0
        tool_pose = np.asarray(instance.rigid_initial_pose, np.float32)
        q = jnp.asarray(instance.scene.initial_positions())[None]
        self._truth = Truth(
            task=task,
            instance=instance,
            scene=instance.scene,
            backend=backend,
            cameras=tuple(cameras),
            rng=np.random.default_rng([int(observation_seed), int(instance.seed)]),
            state=SimState(q, jnp.zeros_like(q)),
            rigid_pose=tool_pose,
            hand_pose=tool_pose.copy(),
            tool_in_hand=bool(getattr(task, "tool_starts_in_hand", False)),
            tool_in_hand_pose=np.array([0, 0, 0, 0, 0, 0, 1], np.float64),
            fingers=np.zeros((0, 3), np.float32),
            closed=np.zeros(0, bool),
            pinched=np.zeros(0, np.int64),
            pinch_offsets=np.zeros((0, 3), np.float32),
            trajectory=[np.asarray(q[0])],
            rigid_poses=[tool_pose.copy()],
            physics_factors=dict(physics_factors),
            scenes={},
        )

    @world_only
    def restart(self) -> None:
        """Back to the instance's first frame (the demonstration's world, executed again)."""
        t = self._truth
        q = jnp.asarray(t.instance.scene.initial_positions())[None]
        pose = np.asarray(t.instance.rigid_initial_pose, np.float32)
        t.state, t.rigid_pose, t.hand_pose = SimState(q, jnp.zeros_like(q)), pose, pose.copy()
        t.tool_in_hand = bool(getattr(t.task, "tool_starts_in_hand", False))
        t.tool_in_hand_pose = np.array([0, 0, 0, 0, 0, 0, 1], np.float64)
        t.fingers, t.closed = np.zeros((0, 3), np.float32), np.zeros(0, bool)
        t.pinched, t.pinch_offsets = np.zeros(0, np.int64), np.zeros((0, 3), np.float32)
        t.trajectory, t.rigid_poses = [np.asarray(q[0])], [pose.copy()]
        self.frame = 0

    # ---------------------------------------------------------------- perception
    @world_only
    def observe(self) -> Percept:
        """Render the cameras at the current state; the robots' own state."""
        t = self._truth
        q = np.asarray(t.state.particle_q[0])
        obs = observe.observe(t.cameras, observe.scene_meshes(t.scene, q, t.rigid_pose), rng=t.rng)
        clouds = {
            "deformable": obs.object_cloud(observe.DEFORMABLE_ID).points.astype(np.float32),
            "rigid": obs.object_cloud(observe.RIGID_ID).points.astype(np.float32),
            "loose": obs.object_cloud(observe.LOOSE_ID).points.astype(np.float32),
        }
        return Percept(
            frame=self.frame,
            clouds=clouds,
            cameras=t.cameras,
            tool_pose=np.array(t.hand_pose, np.float32),
            tool_in_hand=bool(t.tool_in_hand),
            grasp_points=np.array(t.fingers, np.float32),
            grasp_closed=np.array(t.closed, bool),
        )

    # ---------------------------------------------------------------- actions
    @world_only
    def grasp_tool(self, believed_pose: np.ndarray) -> None:
        """Robot B's hand closes on the tool where the agent believes it is: ``believed_pose (7,)``.
        From now on the tool follows the hand with the error of that belief."""
        t = self._truth
        believed = np.asarray(believed_pose, np.float64)
        true_pose = np.asarray(t.rigid_pose, np.float64)
        t.tool_in_hand_pose = geometry_np.pose_compose(geometry_np.pose_inverse(believed), true_pose)
        t.hand_pose = believed.astype(np.float32)
        t.tool_in_hand = True

    @world_only
    def step(self, command: Command) -> Percept:
        """Execute ``command`` (``F`` frames) and observe the result."""
        t = self._truth
        motion = self._motion(command)
        rollout = t.backend.make_rollout(motion.scene, 1, motion.frames)
        state, traj = rollout(t.state, jnp.asarray(motion.rigid[None]), jnp.asarray(motion.targets[None], jnp.float32))
        return self._advance(motion, state, np.asarray(traj))

    def _motion(self, command: Command) -> _Motion:
        """What the simulator runs for ``command``: fingers that close now pinch, the tool follows the hand."""
        t = self._truth
        poses = np.asarray(command.tool_poses, np.float64)
        points = np.asarray(command.grasp_points, np.float32)
        closed = np.asarray(command.grasp_closed, np.float32)
        frames = command.num_frames
        if frames < 1 or points.shape[:1] != (frames + 1,) or closed.shape != points.shape[:2]:
            raise ValueError(
                f"command: tool_poses {poses.shape}, grasp_points {points.shape} and grasp_closed {closed.shape} "
                "must cover the same F + 1 >= 2 frames"
            )
        self._update_pinches(points[0], closed.max(axis=0) > 0.5)
        if t.tool_in_hand:
            rigid = np.stack([geometry_np.pose_compose(p, t.tool_in_hand_pose) for p in poses]).astype(np.float32)
        else:  # the tool lies where it is
            rigid = np.broadcast_to(t.rigid_pose, (frames + 1, 7)).astype(np.float32)
        held = driving_fingers(t.pinched)
        scene = self._scene_holding(t.pinched[held])
        targets = np.concatenate([points[:, held] + t.pinch_offsets[held][None], closed[:, held, None]], axis=-1)
        return _Motion(scene, rigid, targets, poses, points, closed)

    def _advance(self, motion: _Motion, state: SimState, traj: np.ndarray) -> Percept:
        """The world after ``motion``'s rollout (``state``, ``traj (1, F + 1, P, 3)`` [m]); its percept."""
        t = self._truth
        check_health(traj, motion.scene)
        t.state = state
        t.trajectory.extend(list(traj[0, 1:]))
        t.rigid_poses.extend(list(motion.rigid[1:]))
        t.rigid_pose = motion.rigid[-1]
        if t.tool_in_hand:
            t.hand_pose = motion.poses[-1].astype(np.float32)
        t.fingers, t.closed = motion.points[-1], motion.closed[-1] > 0.5
        self.frame += motion.frames
        return self.observe()

    def _scene_holding(self, particles: np.ndarray) -> SceneSpec:
        """The instance's scene with robot A holding ``particles`` (cached: one compiled rollout per grasp)."""
        t = self._truth
        key = tuple(int(i) for i in particles)
        if key not in t.scenes:
            t.scenes[key] = dataclasses.replace(t.scene, grasp_indices=np.asarray(particles, np.int32))
        return t.scenes[key]

    def _update_pinches(self, points: np.ndarray, closing: np.ndarray) -> None:
        """Fingers that close now pinch the cloth; fingers that open let go."""
        t = self._truth
        g = points.shape[0]
        if t.pinched.shape[0] != g:  # a new hand configuration: nothing held yet
            t.pinched, t.pinch_offsets = np.full(g, -1, np.int64), np.zeros((g, 3), np.float32)
            t.closed = np.zeros(g, bool)
        newly = closing & ~t.closed
        if newly.any():
            q = np.asarray(t.state.particle_q[0])[: t.scene.cloth.num_particles]
            ids = pinch(q, t.scene.cloth.faces, points[newly])
            t.pinched[newly] = ids
            t.pinch_offsets[newly] = np.where(ids[:, None] >= 0, q[np.maximum(ids, 0)] - points[newly], 0.0)
        opened = ~closing
        t.pinched[opened] = -1
        t.pinch_offsets[opened] = 0.0

    @world_only
    def demonstrate(self, record_every: int = 10) -> DemoRecord:
        """Run the task's scripted expert on this instance; the agent gets the observed record
        (percepts every ``record_every`` frames and at the end, the robots' commands)."""
        t = self._truth
        demo = t.task.demonstrate(t.instance, t.backend)
        t.demonstration = demo
        poses = np.asarray(demo.rigid_poses, np.float32)
        targets = np.asarray(demo.grasp_targets, np.float32)
        frames = poses.shape[0] - 1
        recorded = sorted(set(range(0, frames + 1, max(1, int(record_every)))) | {frames})
        percepts = []
        for f in recorded:
            t.state = SimState(jnp.asarray(demo.particle_trajectory[f])[None], t.state.particle_qd)
            t.rigid_pose = t.hand_pose = poses[f]
            t.fingers, t.closed = targets[f, :, :3], targets[f, :, 3] > 0.5
            self.frame = f
            percepts.append(self.observe())
        return DemoRecord(
            percepts=tuple(percepts), tool_poses=poses, grasp_points=targets[..., :3], grasp_closed=targets[..., 3]
        )


@world_only
def world_instance(task_name: str, task_config: dict | None, seed: int, backend) -> tuple:
    """The truth of instance ``seed`` as the world simulates it: the task's instance with its drawn
    physics (:func:`draw_physics`), :data:`WORLD_SUBSTEP_FACTOR` times the task's substeps, and its
    initial deformation settled under that physics.

    Returns:
      ``(instance, factors)``: the :class:`~smdjax.tasks.base.TaskInstance` and parameter -> drawn factor.
    """
    from .tasks import get_task
    from .tasks.initial_state import apply_initial_deformation

    instance = get_task(task_name).build(task_config, seed)
    scene, factors = draw_physics(instance.scene, seed, physics_options(task_config))
    scene = dataclasses.replace(scene, substeps=scene.substeps * WORLD_SUBSTEP_FACTOR)
    instance = apply_initial_deformation(dataclasses.replace(instance, scene=scene), backend, task_config)
    return instance, factors


@world_only
def make_world(task_name: str, task_config: dict, seed: int, backend, cameras, observation_seed: int = 0) -> World:
    """The world of instance ``seed`` (:func:`world_instance`), seen through ``cameras``."""
    from .tasks import get_task

    instance, factors = world_instance(task_name, task_config, seed, backend)
    return World(get_task(task_name), instance, backend, cameras, observation_seed, factors)


class WorldBatch:
    """Worlds that advance in lockstep: :meth:`step` runs one command per world, all of ``F`` frames,
    as the worlds of ONE batched rollout (:meth:`smdjax.sim.newton.NewtonBackend.make_batched_rollout`;
    world ``b`` of it simulates exactly what ``worlds[b].step`` would)."""

    def __init__(self, worlds):
        self.worlds = tuple(worlds)
        if len({id(w) for w in self.worlds}) != len(self.worlds):
            raise ValueError("a world can appear only once in a WorldBatch")

    @world_only
    def step(self, commands) -> list:
        """Execute ``commands[b]`` in ``worlds[b]``; per world its :class:`Percept`, or the exception that
        world raised (a blow-up ends that world's episode, not the others')."""
        frames = {c.num_frames for c in commands}
        if len(commands) != len(self.worlds) or len(frames) != 1:
            raise ValueError(f"one command per world, all of the same length; got frames {sorted(frames)}")
        motions = [w._motion(c) for w, c in zip(self.worlds, commands)]
        truths = [w._truth for w in self.worlds]
        rollout = truths[0].backend.make_batched_rollout([m.scene for m in motions], frames.pop())
        layout = rollout.layout
        state = SimState(
            jnp.asarray(layout.pad_particles([np.asarray(t.state.particle_q[0]) for t in truths])),
            jnp.asarray(layout.pad_particles([np.asarray(t.state.particle_qd[0]) for t in truths])),
        )
        poses = jnp.asarray(np.stack([m.rigid for m in motions]))
        targets = jnp.asarray(layout.pad_grasp_targets([m.targets for m in motions]))
        final, traj = rollout(state, poses, targets)
        traj = np.asarray(traj)
        out = []
        for b, (world, motion) in enumerate(zip(self.worlds, motions)):
            n = int(layout.particle_counts[b])
            mine = SimState(final.particle_q[b : b + 1, :n], final.particle_qd[b : b + 1, :n])
            try:
                out.append(world._advance(motion, mine, traj[b : b + 1, :, :n]))
            except Exception as err:  # this world's failure, reported to its episode
                out.append(err)
        return out
