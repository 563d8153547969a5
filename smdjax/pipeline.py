"""One episode end to end: demonstration -> C_sparse -> plan -> stages -> success.

``run_episode(config)`` is the library call behind ``experiments/optimize.py``. It returns an
:class:`EpisodeRecord` (JSON-serialisable summary plus arrays for figures) and never hides a failure:
each failure is recorded with the module that caused it (the paper's error breakdown: ``plan``,
``sparse``, ``dense``, ``rigid_tracking``, ``optimization``, ``other``).

Observation modes (the summary says which ran):

* ``camera`` (default): the closed loop sees only the segmented, partial, noisy point clouds of
  the simulated depth cameras (:mod:`smdjax.observe`) and the robots' own end-effector poses. A
  belief state of the known cloth mesh is predicted with the executed commands and corrected
  against each observation (:mod:`smdjax.tracking`); the optimiser plans from the belief. The
  simulator's true state is read only to score the episode and to report the tracking error.
* ``privileged``: the closed loop reads the simulator's particles (debugging).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import arm, costs, geometry, observe, sparse, tracking
from .optim import KeypointProblem, OptimConfig, make_stage_step, optimize_stage, stage_loss
from .sim import get_backend
from .sim.base import SimState
from .sim.health import check_health
from .tasks import build_instance, get_task

ERROR_MODULES = ("plan", "sparse", "dense", "rigid_tracking", "optimization", "other")


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Plain options of one episode (the Hydra config maps onto this)."""

    task: str = "racket"
    task_config: dict = dataclasses.field(default_factory=dict)
    seed: int = 0  # execution instance
    demo_seed: int = 0  # demonstration instance (differs from seed: one-shot transfer)
    backend: str = "newton"
    planner: str = "offline"
    num_rigid_keypoints: int = 40
    tau: float = 0.05  # [m]
    num_pairs: int = 4
    horizon_frames: int = 30
    chunk_frames: int = 15
    lift_frames: int = 10
    grasp_count: int = 3
    observation: str = "camera"  # "camera" (observed clouds only) | "privileged" (simulator state)
    cameras: dict = dataclasses.field(default_factory=dict)  # see smdjax.observe.cameras_from_config
    tracker: tracking.TrackerConfig = dataclasses.field(default_factory=tracking.TrackerConfig)
    observation_seed: int = 0
    # one-shot transfer of the deformable keypoints to a novel instance (seed != demo_seed):
    # "template" (the family's ordered skeleton) | "dense" (C_dense matches on observed clouds,
    # low-confidence ones fall back to the template; smdjax.dense.transfer)
    transfer: str = "template"
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)


@dataclasses.dataclass
class EpisodeRecord:
    summary: dict
    executed_trajectory: np.ndarray  # (T + 1, P, 3) [m]
    executed_poses: np.ndarray  # (T + 1, 7)
    loss_history: list  # one (steps, B) array per replan
    rigid_keypoints_body: np.ndarray  # K_r (N_r, 3) body frame
    deformable_skeleton: np.ndarray  # K_d particle indices (N_d,)
    correspondences: sparse.SparseCorrespondences | None
    demo_trajectory: np.ndarray | None
    demo_poses: np.ndarray | None
    instance: object


def _transfer_rigid_points(points_body: np.ndarray, source_surface: np.ndarray, target_surface: np.ndarray):
    """Map body-frame rigid keypoints to another object of the family by normalised bounding-box
    coordinates, snapped to the nearest target surface sample (a template transfer)."""
    lo_s, hi_s = source_surface.min(0), source_surface.max(0)
    lo_t, hi_t = target_surface.min(0), target_surface.max(0)
    u = (points_body - lo_s) / np.maximum(hi_s - lo_s, 1e-9)
    mapped = lo_t + u * (hi_t - lo_t)
    d2 = ((mapped[:, None] - target_surface[None]) ** 2).sum(-1)
    return target_surface[np.argmin(d2, axis=1)]


def _dense_transfer(config, demo_instance, instance, demo_particles, template_particles):
    """Deformable keypoints of the demonstration (``demo_particles``, ids on the demo object) moved
    to the execution instance through C_dense: both objects observed at t = 0 by the episode's
    cameras, matched, snapped to the novel object's particles (the t = 0 belief in camera mode,
    the simulator's state in privileged mode). Returns ``(particles (K,), record)``; the record
    compares the dense particles with the template ones (reported, not used)."""
    from .dense import load_model
    from .dense.transfer import transfer_particles

    cameras = observe.cameras_from_config(config.cameras)
    rng = np.random.default_rng(config.observation_seed + 1)

    def deformable_cloud(inst, q):
        meshes = observe.scene_meshes(inst.scene, q, np.asarray(inst.rigid_initial_pose, np.float32))
        return observe.observe(cameras, meshes, rng=rng).object_cloud(observe.DEFORMABLE_ID).points

    src_q = demo_instance.scene.initial_positions()
    tgt_world_q = instance.scene.initial_positions()
    tgt_cloud = deformable_cloud(instance, tgt_world_q)
    if config.observation == "camera":
        observer = tracking.Observer(instance.scene, cameras, dataclasses.replace(config.tracker, dense="off"))
        clouds = {"deformable": tgt_cloud, "loose": np.zeros((0, 3))}
        rigid_pose = np.asarray(instance.rigid_initial_pose, np.float32)
        tgt_q, _ = observer.estimate(instance.scene.rest_positions(), clouds, rigid_pose)
    else:
        tgt_q = tgt_world_q
    n_cloth, n_demo = instance.scene.cloth.num_particles, demo_instance.scene.cloth.num_particles
    result = transfer_particles(
        load_model(), deformable_cloud(demo_instance, src_q), src_q[demo_particles], tgt_cloud, tgt_q[:n_cloth],
        fallback_particles=template_particles,
        source_visible=tracking.visible_particles(cameras, src_q[:n_demo], demo_instance.scene.cloth.faces)[
            demo_particles
        ],
        target_visible=tracking.visible_particles(cameras, tgt_q[:n_cloth], instance.scene.cloth.faces),
    )  # fmt: skip
    return result.particles, result.record(tgt_world_q[:n_cloth], template_particles)


def evaluate_dense_transfer(config: EpisodeConfig, seeds, progress: bool = True) -> list[dict]:
    """Dense transfer of the whole deformable skeleton K_d from the demonstration instance
    (``config.demo_seed``) to each instance of ``seeds``, compared with the template skeleton
    (the family's parametrisation: ground truth for the procedural families). One record per seed
    (:meth:`smdjax.dense.transfer.TransferResult.record` plus ``seed`` and ``seconds``)."""
    from tqdm import tqdm

    backend = get_backend(config.backend)
    demo_instance = build_instance(config.task, config.task_config, config.demo_seed, backend)
    records = []
    for seed in tqdm(list(seeds), desc=f"dense transfer {config.task}", disable=not progress):
        t0 = time.perf_counter()
        instance = build_instance(config.task, config.task_config, int(seed), backend)
        skeleton = instance.deformable_skeleton
        if len(skeleton) != len(demo_instance.deformable_skeleton):
            raise ValueError(f"seed {seed}: skeleton of {len(skeleton)} points, the demonstration's has "
                             f"{len(demo_instance.deformable_skeleton)}")  # fmt: skip
        _, record = _dense_transfer(config, demo_instance, instance, demo_instance.deformable_skeleton, skeleton)
        records.append({"seed": int(seed), **record, "seconds": time.perf_counter() - t0})
    return records


def _grasp_particles(instance, keypoint_particle: int, count: int, task=None) -> np.ndarray:
    """The particles robot A holds when it grasps the deformable at the planned keypoint: the task's
    ``grasp_particles(instance, keypoint_particle)`` if it defines one (the hold of its
    demonstration), else the ``count`` opening particles nearest to the keypoint (the gripper's width)."""
    chosen = getattr(task, "grasp_particles", None)
    chosen = chosen(instance, keypoint_particle) if chosen is not None else None
    if chosen is not None:
        return np.sort(np.asarray(chosen)).astype(np.int32)
    region = None
    for name, idx in instance.regions.items():
        if keypoint_particle in set(np.asarray(idx).tolist()) and name.startswith("opening"):
            region = np.asarray(idx)
            break
    if region is None:
        region = np.arange(instance.scene.cloth.num_particles)
    x = instance.scene.cloth.vertices
    d = np.linalg.norm(x[region] - x[keypoint_particle], axis=1)
    return np.sort(region[np.argsort(d)[:count]]).astype(np.int32)


def _initial_world(scene) -> SimState:
    """The world's state at t = 0 (one world): the scene's initial particles, at rest."""
    q = jnp.asarray(scene.initial_positions())[None]
    return SimState(q, jnp.zeros_like(q))


def _dense_errors(dense_positions: np.ndarray, true_keypoints: np.ndarray) -> dict:
    """Mean and max error [m] of the dense model's keypoints against the simulator's truth (reported only)."""
    err = np.linalg.norm(np.asarray(dense_positions) - true_keypoints, axis=-1)
    return {"dense_keypoint_mean_error_m": float(err.mean()), "dense_keypoint_max_error_m": float(err.max())}


def _log_tracking(log: list, belief_q: np.ndarray, world_q: np.ndarray, keypoints: np.ndarray, info: dict) -> None:
    """Tracking error [m] of the belief against the simulator's truth (reported, never used): over
    all particles and over the deformable keypoints of C_sparse (``keypoints`` particle ids). A dense
    report still running in the background (``dense_pending``) is filled in by :func:`_finish_tracking_log`."""
    err = np.linalg.norm(np.asarray(belief_q) - np.asarray(world_q), axis=-1)
    info = dict(info)
    dense = info.pop("dense_positions", None)
    pending = info.pop("dense_pending", None)
    if dense is not None:
        info.update(_dense_errors(dense, np.asarray(world_q)[keypoints]))
    entry = {
        **info,
        "mean_error_m": float(err.mean()),
        "max_error_m": float(err.max()),
        "keypoint_mean_error_m": float(err[keypoints].mean()),
        "keypoint_max_error_m": float(err[keypoints].max()),
    }
    if pending is not None:
        entry["_dense_pending"] = (pending, np.asarray(world_q)[keypoints])
    log.append(entry)


def _finish_tracking_log(observer, log: list) -> None:
    """Wait for the observer's background dense reports and add them to their log entries."""
    if observer is None:
        return
    observer.finish()
    for entry in log:
        pending = entry.pop("_dense_pending", None)
        if pending is not None:
            future, true_keypoints = pending
            dense = future.result()
            entry["dense_low_confidence"] = dense["dense_low_confidence"]
            entry.update(_dense_errors(dense["dense_positions"], true_keypoints))


def _first_belief(observer, scene, world: SimState, pose, log: list, keypoints) -> SimState:
    """Belief at t = 0: the cloth's rest mesh (the known object model) registered to the first
    observation; in privileged mode the world's state itself."""
    if observer is None:
        return world
    prior = scene.rest_positions()
    world_q = np.asarray(world.particle_q[0])
    clouds = observer.see(world_q, pose)
    q, info = observer.estimate(prior, clouds, pose)
    observer.start_dense(clouds, keypoints, q)
    _log_tracking(log, q, world_q, keypoints, {"frame": 0, **info})
    q = jnp.asarray(q)[None]
    return SimState(q, jnp.zeros_like(q))


def _predict_and_correct(
    observer, rollout, belief, world, poses, targets, scene, held_targets, log, keypoints
) -> SimState:
    """Advance the belief with the executed commands, then correct it against the new observation.

    Robot A's gripper positions (its own end-effector) anchor the particles it holds."""
    if observer is None:
        return world
    with observer.timed("belief_rollout"):
        predicted, _ = rollout(belief, jnp.asarray(poses), jnp.asarray(targets))
        predicted = jax.block_until_ready(predicted)
    held = np.asarray(held_targets)[:, 3] > 0.5
    anchors = np.asarray(scene.grasp_indices)[held]
    world_q = np.asarray(world.particle_q[0])
    pose = np.asarray(poses[0][-1])
    q, info = observer.estimate(
        np.asarray(predicted.particle_q[0]),
        observer.see(world_q, pose),
        pose,
        anchors=anchors,
        anchor_targets=np.asarray(held_targets)[held, :3],
        anchor_weights=np.ones(anchors.shape[0], np.float32),
    )
    frame = (log[-1]["frame"] if log else 0) + int(np.asarray(poses).shape[1]) - 1
    _log_tracking(log, q, world_q, keypoints, {"frame": frame, **info})
    return SimState(jnp.asarray(q)[None], predicted.particle_qd)


def run_episode(config: EpisodeConfig, progress: Callable[[str, float], None] | None = None) -> EpisodeRecord:
    """Run one episode; see the module docstring. ``progress(stage, fraction)`` reports progress."""
    t_start = time.perf_counter()
    say = progress or (lambda *_: None)
    if config.transfer not in ("template", "dense"):
        raise ValueError(f"transfer must be 'template' or 'dense', got {config.transfer!r}")
    task = get_task(config.task)
    backend = get_backend(config.backend)
    failure = None
    summary: dict = {
        "task": config.task,
        "seed": config.seed,
        "demo_seed": config.demo_seed,
        "backend": config.backend,
        "observation": config.observation,
    }

    # --- demonstration and sparse correspondences ---------------------------------------
    say("demonstration", 0.0)
    demo_instance = build_instance(config.task, config.task_config, config.demo_seed, backend)
    demo = task.demonstrate(demo_instance, backend)
    summary["demo_success"] = bool(demo.success.success)
    surface = demo_instance.scene.rigid.surface_points
    kr_idx = sparse.rigid_keypoints(surface, config.num_rigid_keypoints)
    kr_body = surface[kr_idx]
    kd_idx = sparse.check_deformable_keypoints(demo_instance.deformable_skeleton)
    demo_final_pose = jnp.asarray(demo.rigid_poses[-1])
    kr_world = np.asarray(geometry.transform_points(demo_final_pose, jnp.asarray(kr_body)))
    kd_world = demo.particle_trajectory[-1][kd_idx]
    try:
        corr = sparse.sparse_correspondences(kr_world, kd_world, kr_body, config.tau, config.num_pairs)
    except sparse.DegenerateKeypointsError as err:
        summary.update(success=False, failure_module="sparse", failure=str(err))
        raise

    # --- execution instance (one-shot transfer when the seeds differ) ------------------------
    instance = build_instance(config.task, config.task_config, config.seed, backend)
    summary["initial_deformation"] = instance.extras.get("initial_deformation")
    deform_particles = instance.deformable_skeleton[corr.deformable_indices]
    if config.seed != config.demo_seed:
        kr_body = _transfer_rigid_points(kr_body, surface, instance.scene.rigid.surface_points)
        summary["transfer"] = "template (normalised rigid bbox, ordered deformable skeleton)"
        if config.transfer == "dense":
            deform_particles, summary["transfer_dense"] = _dense_transfer(
                config, demo_instance, instance, demo_instance.deformable_skeleton[corr.deformable_indices],
                deform_particles,
            )  # fmt: skip
            summary["transfer"] = "rigid: template (normalised bbox); deformable: dense (C_dense on observed clouds)"
    rigid_pairs = kr_body[corr.rigid_indices]

    # --- plan -----------------------------------------------------------------------------
    say("plan", 0.1)
    from .planning import build_annotated_keypoints, deformable_regions_from_particles, make_planner

    q0 = instance.scene.cloth.vertices
    kr_now = np.asarray(geometry.transform_points(jnp.asarray(instance.rigid_initial_pose), jnp.asarray(kr_body)))
    keypoints = build_annotated_keypoints(
        kr_now,
        q0[instance.deformable_skeleton],
        sparse_pairs_local=list(zip(corr.rigid_indices.tolist(), corr.deformable_indices.tolist())),
        deformable_region_rows=deformable_regions_from_particles(instance.deformable_skeleton, instance.regions, q0),
        rigid_grasp_point=np.asarray(instance.rigid_initial_pose[:3]),
    )
    planner = make_planner({"planner": config.planner, "task": config.task, "stage_data": instance.stages or None})
    plan = planner.plan(f"task {config.task}", keypoints, ())
    summary["planner"] = plan.planner_name
    summary["stages"] = [s.name for s in plan.stages]

    # --- execute the stages ---------------------------------------------------------------
    if config.observation not in ("camera", "privileged"):
        raise ValueError(f"observation must be 'camera' or 'privileged', got {config.observation!r}")
    observer = None
    if config.observation == "camera":
        observer = tracking.Observer(
            instance.scene, observe.cameras_from_config(config.cameras), config.tracker, seed=config.observation_seed
        )
    tracking_log: list[dict] = []
    world = _initial_world(instance.scene)  # the simulated world (ground truth)
    belief = None  # what the closed loop believes; set from the first observation
    scene = instance.scene
    pose = np.asarray(instance.rigid_initial_pose, np.float32)
    executed_q, executed_poses, loss_history = [], [], []
    held_targets = None
    opt = config.optim
    # Robot B's arm base: the user's (optim.arm_base_pose), or placed on the table where the arm
    # reaches the demonstration's rigid trajectory (the default scenes place no arm). Only the
    # reachability cost needs it during the episode; otherwise it is placed for the final report,
    # after the timed part (its IK compiles for ~10 s on a 2-core CPU).
    if opt.arm_base_pose is None and opt.reachability:
        arm_base, summary["arm_base_placement"] = arm.place_arm_base(demo.rigid_poses, instance.scene, opt.tcp_in_rigid)
        opt = dataclasses.replace(opt, arm_base_pose=tuple(float(v) for v in arm_base))
    elif opt.arm_base_pose is not None:
        summary["arm_base_placement"] = {"placement": "optim.arm_base_pose", "arm_base_pose": list(opt.arm_base_pose)}
    iterations = 0
    skipped_steps = 0  # optimiser updates skipped for a NaN/inf gradient
    initial_loss = final_terms = None
    for stage in plan.stages:
        summary.setdefault("executed_stages", []).append(stage.name)
        if stage.__class__.__name__ == "AuxiliaryStage":
            if stage.object == "deformable" and stage.operation in ("grasp_lift", "lift", "grasp"):
                row = int(stage.keypoint_id) - keypoints.num_rigid
                particle = int(instance.deformable_skeleton[row])
                grasp = _grasp_particles(instance, particle, config.grasp_count, task)
                scene = dataclasses.replace(instance.scene, grasp_indices=grasp)
                instance = dataclasses.replace(instance, scene=scene)
                default_height = 0.0 if stage.operation == "grasp" else instance.extras["config"]["lift_height"]
                height = float(stage.params.get("height_m", default_height))
                lift = task.lift_targets(instance, config.lift_frames, height)
                rollout = backend.make_rollout(scene, 1, config.lift_frames)
                belief = belief or _first_belief(observer, instance.scene, world, pose, tracking_log, deform_particles)
                poses = np.broadcast_to(pose, (config.lift_frames + 1, 7))[None]
                world, traj = rollout(world, jnp.asarray(poses), jnp.asarray(lift[None]))
                check_health(np.asarray(traj), scene)
                executed_q.append(np.asarray(traj[0]))
                executed_poses.append(poses[0])
                held_targets = lift[-1]
                belief = _predict_and_correct(
                    observer,
                    rollout,
                    belief,
                    world,
                    poses,
                    lift[None],
                    scene,
                    held_targets,
                    tracking_log,
                    deform_particles,
                )
            elif stage.object == "deformable" and stage.operation == "release":
                # robot A opens its gripper: the held particles are free from the next rollout on
                if held_targets is not None:
                    held_targets = np.concatenate([held_targets[:, :3], np.zeros_like(held_targets[:, 3:])], axis=1)
            elif stage.object == "deformable" and stage.operation != "hold":  # hold: keep the targets
                raise ValueError(
                    f"stage {stage.name!r}: auxiliary operation {stage.operation!r} on the deformable is not "
                    "implemented (known: grasp, grasp_lift, lift, hold, release)"
                )
            elif stage.object == "rigid" and stage.operation not in ("grasp", "release", "hold"):
                # a scripted motion primitive of the tool (the peanuts task's scoop, picking up the book or
                # taking the hanger off its rod), executed open loop
                primitive = getattr(task, "rigid_primitive", None)
                if primitive is None:
                    raise ValueError(
                        f"stage {stage.name!r}: task {config.task!r} has no rigid primitive for operation "
                        f"{stage.operation!r} (define rigid_primitive(instance, operation, start_pose, params) on "
                        "the task)"
                    )
                path = np.asarray(primitive(instance, stage.operation, pose, dict(stage.params)), np.float32)[None]
                frames = path.shape[1] - 1
                targets = held_targets if held_targets is not None else np.zeros((scene.grasp_indices.shape[0], 4))
                targets = np.broadcast_to(np.asarray(targets, np.float32), (1, frames + 1) + targets.shape)
                rollout = backend.make_rollout(scene, 1, frames)
                belief = belief or _first_belief(observer, instance.scene, world, pose, tracking_log, deform_particles)
                world, traj = rollout(world, jnp.asarray(path), jnp.asarray(targets))
                check_health(np.asarray(traj), scene)
                executed_q.append(np.asarray(traj[0]))
                executed_poses.append(path[0])
                pose = path[0, -1]
                belief = _predict_and_correct(
                    observer, rollout, belief, world, path, targets, scene,
                    targets[0, -1], tracking_log, deform_particles,
                )  # fmt: skip
            # rigid grasp / release: the rigid body is kinematic and moved by the robot that holds it
            # (which robot is bookkeeping here; the pose stays where the last stage left it)
            continue
        # interaction stage: closed-loop gradient optimisation
        if held_targets is None:
            held_targets = np.zeros((scene.grasp_indices.shape[0], 4), np.float32)
        table_points = kr_body
        remaining = config.horizon_frames
        warm = None
        replan = 0
        while remaining > 0:
            horizon = remaining
            rollout = backend.make_rollout(scene, opt.restarts, horizon)
            belief = belief or _first_belief(observer, instance.scene, world, pose, tracking_log, deform_particles)
            batch_state = SimState(
                jnp.repeat(belief.particle_q, opt.restarts, 0), jnp.repeat(belief.particle_qd, opt.restarts, 0)
            )
            targets = np.broadcast_to(held_targets, (opt.restarts, horizon + 1) + held_targets.shape)
            problem = KeypointProblem(
                rigid_body_points=rigid_pairs.astype(np.float32),
                deformable_particles=deform_particles.astype(np.int32),
                deformable_offsets=np.zeros_like(rigid_pairs, np.float32),
                plane_order=corr.plane_order.astype(np.int32),
                table_points=table_points.astype(np.float32),
            )
            if warm is None:
                # Initialisation: the pose that best aligns the rigid C_sparse keypoints with the
                # deformable ones now (Kabsch, ignoring dynamics), reached along a geodesic; the
                # gradient through the rollout then refines it with the cloth's response.
                goal = geometry.fit_rigid_transform(
                    jnp.asarray(rigid_pairs), belief.particle_q[0][jnp.asarray(deform_particles)]
                )
                fractions = jnp.arange(1, opt.num_waypoints + 1) / opt.num_waypoints
                if opt.initial_guess not in ("kabsch", "stay"):
                    raise ValueError(f"optim.initial_guess must be 'kabsch' or 'stay', got {opt.initial_guess!r}")
                if opt.initial_guess == "stay":
                    goal = jnp.asarray(pose)
                reference = np.asarray(
                    geometry.pose_interpolate(jnp.asarray(pose)[None], goal[None], fractions), np.float32
                )
                # reference point for the report: the loss of not moving at all
                stay = jnp.broadcast_to(jnp.asarray(pose), (opt.num_waypoints, 7))
                _, stay_terms = stage_loss(
                    jnp.zeros((opt.restarts, opt.num_waypoints, 6)),
                    stay,
                    jnp.asarray(pose),
                    batch_state,
                    jnp.asarray(targets, jnp.float32),
                    problem,
                    rollout,
                    opt,
                )
                summary["keypoint_cost_no_motion"] = float(
                    opt.w_pos * stay_terms["c_pos"][0] + opt.w_ori * stay_terms["c_ori"][0]
                )
            else:
                reference = warm
            say(f"optimise (replan {replan})", 0.2 + 0.7 * (1 - remaining / config.horizon_frames))
            # warm-started re-plans refine: fewer iterations at the final learning rate
            stage_opt = (
                opt
                if warm is None
                else dataclasses.replace(opt, steps=opt.replan_steps, learning_rate=2 * opt.final_learning_rate)
            )
            result = optimize_stage(
                rollout,
                batch_state,
                pose,
                reference,
                targets,
                problem,
                stage_opt,
                step_fn=make_stage_step(rollout, stage_opt),
            )
            iterations += stage_opt.steps
            skipped_steps += result.skipped_steps
            loss_history.append(result.loss_history)
            if initial_loss is None:
                initial_loss = float(result.loss_history[0][0])
                summary["keypoint_cost_initial_guess"] = float(
                    opt.w_pos * result.initial_terms["c_pos"] + opt.w_ori * result.initial_terms["c_ori"]
                )
            final_terms = result.terms
            chunk = min(config.chunk_frames, horizon)
            exec_rollout = backend.make_rollout(scene, 1, chunk)
            poses = result.poses[: chunk + 1][None]
            exec_targets = np.broadcast_to(held_targets, (1, chunk + 1) + held_targets.shape)
            world, traj = exec_rollout(world, jnp.asarray(poses), jnp.asarray(exec_targets))
            check_health(np.asarray(traj), scene)
            belief = _predict_and_correct(
                observer,
                exec_rollout,
                belief,
                world,
                poses,
                exec_targets,
                scene,
                held_targets,
                tracking_log,
                deform_particles,
            )
            executed_q.append(np.asarray(traj[0]))
            executed_poses.append(poses[0])
            pose = np.asarray(result.poses[chunk], np.float32)
            remaining -= chunk
            # warm start: the not yet reached waypoints, re-spread over the shorter horizon
            warm = np.asarray(result.waypoints, np.float32)
            replan += 1

    executed = np.concatenate([executed_q[0]] + [q[1:] for q in executed_q[1:]]) if executed_q else q0[None]
    executed_p = np.concatenate([executed_poses[0]] + [p[1:] for p in executed_poses[1:]])
    final_q = executed[-1]
    report = task.success(instance, final_q, pose)
    rk = geometry.transform_points(jnp.asarray(pose), jnp.asarray(rigid_pairs))
    dk = jnp.asarray(final_q[deform_particles])
    c_pos = float(costs.position_cost(rk, dk))
    c_ori = float(costs.orientation_angle(rk[corr.plane_order], dk[corr.plane_order]))
    final_loss = float(result.terms["loss"]) if loss_history else None
    _finish_tracking_log(observer, tracking_log)
    summary.update(
        success=bool(report.success),
        success_reason=report.reason,
        success_metrics=report.metrics,
        final_c_pos_m=c_pos,
        final_c_ori_deg=float(np.degrees(c_ori)),
        iterations=iterations,
        skipped_gradient_steps=skipped_steps,
        replans=len(loss_history),
        loss_initial_guess=initial_loss,
        keypoint_cost_final=opt.w_pos * c_pos + opt.w_ori * c_ori,
        keypoint_cost_reduction_vs_no_motion=summary.get("keypoint_cost_no_motion", np.nan)
        / max(opt.w_pos * c_pos + opt.w_ori * c_ori, 1e-12),
        keypoint_cost_reduction_vs_initial_guess=summary.get("keypoint_cost_initial_guess", np.nan)
        / max(opt.w_pos * c_pos + opt.w_ori * c_ori, 1e-12),
        final_loss=final_loss,
        optimizer_terms=final_terms,
        num_pairs=corr.num_pairs,
        tracking=tracking_log,
        tracking_keypoint_error_mean_m=float(np.mean([t["keypoint_mean_error_m"] for t in tracking_log]))
        if tracking_log
        else None,
        tracking_keypoint_error_max_m=float(np.max([t["keypoint_max_error_m"] for t in tracking_log]))
        if tracking_log
        else None,
        dense_tracking_keypoint_error_mean_m=float(
            np.mean([t["dense_keypoint_mean_error_m"] for t in tracking_log if "dense_keypoint_mean_error_m" in t])
        )
        if any("dense_keypoint_mean_error_m" in t for t in tracking_log)
        else None,
        tau_m=corr.tau,
        observer_time_s=None if observer is None else observer.timing_report(),
        wall_time_s=time.perf_counter() - t_start,
    )
    # Could robot B's arm have executed the motion? (IK of every executed pose; error module "other")
    if opt.arm_base_pose is None:
        base, summary["arm_base_placement"] = arm.place_arm_base(demo.rigid_poses, instance.scene, opt.tcp_in_rigid)
    else:
        base = arm.resolve_arm_base_pose(opt.arm_base_pose, instance.scene)
    reach = arm.reachability_report(executed_p, base, opt.tcp_in_rigid)
    summary["arm_reachability"] = reach
    # The default episode moves kinematic grippers (no arm placed in the scene); the arm's
    # reachability is then reported only. With optim.reachability=true the user asked for the arm,
    # and an unreachable executed pose fails the episode ("other" in the error breakdown).
    if opt.reachability and not reach["reachable"] and failure is None:
        failure = f"the arm cannot reach executed poses at frames {reach['unreachable_frames'][:10]}"
        summary.update(success=False, failure_module="other", failure=failure)
    if not report.success and failure is None:
        summary["failure_module"] = "optimization"
    say("done", 1.0)
    return EpisodeRecord(
        summary=summary,
        executed_trajectory=executed,
        executed_poses=executed_p,
        loss_history=loss_history,
        rigid_keypoints_body=kr_body,
        deformable_skeleton=instance.deformable_skeleton,
        correspondences=corr,
        demo_trajectory=demo.particle_trajectory,
        demo_poses=demo.rigid_poses,
        instance=instance,
    )
