"""Put racket into bag (paper task 2).

A racket bag (two cloth layers stitched on three sides, open at one end) lies flat on the table
with its closed end at the bag frame's origin and its opening towards +x. Robot A grasps the top
layer at the middle of the opening and lifts it (auxiliary stage); robot B holds the racket and
inserts it head first (interaction stage). Success (paper appendix): the racket is fully inside the
bag and geometrically aligned with it; thresholds are in the task config (``success``) and in
``docs/tasks.md``.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .. import geometry, perception
from ..boundary import world_only
from ..scenes.cloth import make_pocket
from ..scenes.racket import SUBTYPES, RacketParams, make_racket, racket_axis_points, sample_racket
from ..sim.base import ClothSpec, SceneSpec
from . import common, register
from .base import Demonstration, SuccessReport, Task, TaskInstance

DEFAULT_CONFIG = {
    "seed": 0,
    "subtype": "tennis",  # tennis | badminton | table_tennis
    "scale_range": [0.95, 1.05],
    "bag_margin_length": 0.12,  # bag length = racket length + margin [m]
    "bag_margin_width": 0.10,  # bag width = head width + margin [m]
    "cell_size": 0.05,  # cloth resolution [m]
    "bag_puff": 0.05,  # rest height of the top layer above the bottom one (a padded bag) [m]
    "bag_yaw_range_deg": [-8.0, 8.0],
    "bag_offset_range": 0.03,  # [m], uniform in x and y
    "racket_offset_range": 0.03,  # lateral offset of the racket's start [m]
    "racket_yaw_range_deg": [-8.0, 8.0],
    "racket_start_gap": 0.06,  # head tip distance in front of the opening at start [m]
    "insert_height": 0.032,  # racket centre height while inserting [m]
    "start_height": 0.06,  # racket centre height at start [m]
    "tip_clearance": 0.05,  # head tip distance from the closed end at the end of the demo [m]
    "lift_height": 0.12,  # robot A's lift of the opening [m]
    "grasp_count": 3,  # particles robot A holds at the middle of the opening
    "lift_frames": 10,
    "insert_frames": 30,
    "rigid_mesh": None,  # optional user mesh paths (see smdjax.meshes)
    "deformable_mesh": None,
    "physics": {
        "substeps": 16,
        "frame_dt": 1.0 / 30.0,
        "particle_mass": 0.002,
        "particle_radius": 0.006,
        "stretch_stiffness": 60.0,
        "bend_stiffness": 0.01,
        "contact_stiffness": 200.0,
        "contact_damping": 1.0,
        "friction": 0.05,  # slippery bag lining; higher friction makes the loss landscape rough
    },
    "success": {
        "inside_fraction": 0.95,  # share of the racket's solid samples (frame axes, string mid-plane) inside the bag
        "max_axis_angle_deg": 20.0,  # racket long axis vs bag axis
        "max_face_angle_deg": 35.0,  # racket face normal vs bag normal
        "tolerance": 0.02,  # slack for 'inside' tests [m]
    },
}


# Options of the task config the agent may read: its skills and its model's resolution, never the
# instance's draw (shape ranges, placements, user meshes).
_AGENT_KEYS = ("cell_size", "bag_puff", "insert_height", "lift_height", "grasp_count", "lift_frames", "insert_frames",
               "physics")  # fmt: skip


def _mid_surface(rigid, seed: int) -> np.ndarray:
    """``(N, 3)`` [m] mid-surface samples of a user racket's mesh, as many as its surface samples."""
    from .. import meshes

    mesh = meshes.TriangleMesh(np.asarray(rigid.mesh_vertices, np.float64), np.asarray(rigid.mesh_faces))
    return meshes.mid_surface_points(mesh, len(rigid.surface_points), seed)


def _racket_extent(rigid, params) -> tuple[float, float, float]:
    """``(length, width, tip x)`` [m] of a racket: from its parameters, or a user mesh's surface samples."""
    if params is not None:
        return params.total_length, params.head_width, float(racket_axis_points(params)[1][0])
    surface = rigid.surface_points
    return float(np.ptp(surface[:, 0])), float(np.ptp(surface[:, 1])), float(surface[:, 0].max())


def fit_racket_params(tool_cloud: np.ndarray) -> RacketParams:
    """The racket template that best explains a racket's observed points in its frame ``(N, 3)`` [m]:
    each sub-type's mean racket scaled to the cloud's length (x) and head width (y); the one whose
    surface is nearest to the cloud (mean distance) wins."""
    lo, hi = perception.extent_box(tool_cloud)
    best = None
    for base in SUBTYPES.values():
        s = (hi[0] - lo[0]) / base.total_length
        aspect = (hi[1] - lo[1]) / max(base.head_width * s, 1e-6)
        p = dataclasses.replace(
            base, total_length=base.total_length * s, head_length=base.head_length * s,
            head_width=base.head_width * s * aspect, handle_length=base.handle_length * s,
        )  # fmt: skip
        surface = make_racket(p, num_surface_points=300).surface_points
        _, dist = perception.nearest_points(np.asarray(tool_cloud, np.float64), surface)
        score = float(np.mean(dist))
        if best is None or score < best[0]:
            best = (score, p)
    return best[1]


@register("racket")
class RacketTask(Task):
    name = "racket"
    tool_starts_in_hand = True
    # the racket starts beyond the bag's opening, outside the default views: a third camera sees it
    extra_camera_views = {"tool": {"position": [1.2, -1.0, 0.8], "target": [1.2, -0.1, 0.05]}}
    DEFAULT_CONFIG = DEFAULT_CONFIG

    # ------------------------------------------------------------------ scene
    @world_only
    def build(self, config: dict | None, seed: int | None = None) -> TaskInstance:
        """Draw instance ``seed`` (overrides ``config.seed``): racket shape, bag size and placements."""
        cfg = common.merge_config(DEFAULT_CONFIG, config)
        seed = int(cfg["seed"] if seed is None else seed)
        return self.assemble(cfg, self.sample(cfg, seed), seed)

    @world_only
    def sample(self, cfg: dict, seed: int) -> dict:
        """The instance's random draw: ``racket_params``, ``rigid`` (its RigidSpec, or the user's), ``tip``
        (x of the head tip [m], body frame), ``bag_length``, ``bag_width`` [m], ``bag_pose (7,)``,
        ``racket_pose (7,)``, ``cloth`` (None or a user ClothMesh), ``check_points`` (None, or a user
        racket's ``(N, 3)`` mid-surface samples [m] for the success check)."""
        rng = np.random.default_rng(seed)
        params = sample_racket(cfg["subtype"], rng, tuple(cfg["scale_range"]))
        reference = make_racket(params, seed=seed)
        # a user's racket is registered to the procedural one: +x the head, origin at the grip
        user_rigid, user_cloth = common.user_meshes(cfg, seed, reference)
        rigid = user_rigid if user_rigid is not None else reference
        length, width, tip = _racket_extent(rigid, None if user_rigid is not None else params)
        # the check scores a racket's solid, where make_racket samples it (frame axes, string mid-plane)
        check_points = None if user_rigid is None else _mid_surface(rigid, seed)
        bag_length = length + cfg["bag_margin_length"]
        bag_width = width + cfg["bag_margin_width"]
        if user_cloth is not None:  # laid out with the closed end at x = 0, the opening towards +x
            bag_length, bag_width = float(np.ptp(user_cloth.vertices[:, 0])), float(np.ptp(user_cloth.vertices[:, 1]))
        yaw = np.deg2rad(rng.uniform(*cfg["bag_yaw_range_deg"]))
        offset = rng.uniform(-1, 1, 2) * cfg["bag_offset_range"]
        bag_pose = np.concatenate([[offset[0], offset[1], 0.0], common.yaw_quat(yaw)])
        # racket starts in front of the opening, head towards the bag (racket +x = bag -x)
        r_yaw = np.deg2rad(rng.uniform(*cfg["racket_yaw_range_deg"]))
        lateral = rng.uniform(-1, 1) * cfg["racket_offset_range"]
        start_local = np.array([bag_length + cfg["racket_start_gap"] + tip, lateral, cfg["start_height"]])
        start_world = common.transform_points_np(bag_pose, start_local[None])[0]
        racket_pose = np.concatenate([start_world, common.yaw_quat(yaw + np.pi + r_yaw)])
        return {
            "racket_params": params, "rigid": rigid, "tip": tip, "bag_length": bag_length, "bag_width": bag_width,
            "bag_pose": bag_pose, "racket_pose": racket_pose, "cloth": user_cloth, "check_points": check_points,
        }  # fmt: skip

    def assemble(self, cfg: dict, draw: dict, seed: int) -> TaskInstance:
        """The instance of ``draw`` (see :meth:`sample`) at the physics of ``cfg``."""
        phys = cfg["physics"]
        length, width = float(draw["bag_length"]), float(draw["bag_width"])
        cells_x = max(4, int(round(length / cfg["cell_size"])))
        cells_y = max(4, int(round(width / cfg["cell_size"])))
        mesh = draw.get("cloth") or make_pocket(
            length, width, cells_x, cells_y, layer_gap=cfg["bag_puff"], skeleton_shape=(5, 4), padded=True
        )
        common.require_regions(self.name, mesh, ["opening_top", "opening_bottom", "closed_end", "bottom", "top"])
        bag_pose = np.asarray(draw["bag_pose"], np.float64)
        rest = mesh.vertices + np.array([0.0, 0.0, phys["particle_radius"] + 1e-4])
        vertices = common.transform_points_np(bag_pose, rest)
        rigid = draw["rigid"]
        params, tip = draw["racket_params"], float(draw["tip"])
        opening = mesh.regions["opening_top"]
        mid = len(opening) // 2
        k = int(cfg["grasp_count"])
        grasp = opening[max(0, mid - k // 2) : max(0, mid - k // 2) + k]
        cloth = ClothSpec(
            vertices=vertices,
            faces=mesh.faces,
            particle_mass=phys["particle_mass"],
            particle_radius=phys["particle_radius"],
            stretch_stiffness=phys["stretch_stiffness"],
            bend_stiffness=phys["bend_stiffness"],
            seams=mesh.springs,
        )
        scene = SceneSpec(
            cloth=cloth,
            rigid=rigid,
            grasp_indices=np.asarray(grasp, np.int32),
            frame_dt=phys["frame_dt"],
            substeps=int(phys["substeps"]),
            contact_stiffness=phys["contact_stiffness"],
            contact_damping=phys["contact_damping"],
            friction=phys["friction"],
        )
        return TaskInstance(
            name=self.name,
            seed=seed,
            params={
                "racket": params.__dict__ if params is not None else None,
                "bag_length": length,
                "bag_width": width,
                "bag_pose": bag_pose.tolist(),
            },
            scene=scene,
            deformable_skeleton=mesh.skeleton,
            deformable_template=mesh.template,
            regions=mesh.regions,
            rigid_initial_pose=np.asarray(draw["racket_pose"], np.float32),
            stages=common.load_stages(self.name),
            extras={
                "config": cfg,
                "racket_params": params,
                "bag_pose": bag_pose,
                "tip": tip,
                "user_mesh_check": draw.get("check_points") is not None,
                "check_points": rigid.surface_points if draw.get("check_points") is None else draw["check_points"],
            },  # fmt: skip
        )

    # ------------------------------------------------------------------ agent
    def agent_model(self, config: dict | None, percept, tool_cloud: np.ndarray, tool_pose: np.ndarray) -> TaskInstance:
        """The agent's racket and bag: the racket template closest to the tool's observed cloud
        (:func:`fit_racket_params`), a pocket of the observed footprint's size at its observed pose
        (heading prior: the opening faces +x), registered to the deformable cloud."""
        cfg = common.merge_config(DEFAULT_CONFIG, {k: v for k, v in (config or {}).items() if k in _AGENT_KEYS})
        params = fit_racket_params(tool_cloud)
        box = perception.planar_box(percept.clouds["deformable"], prior_yaw=0.0)
        draw = {
            "racket_params": params,
            "rigid": make_racket(params),
            "tip": _racket_extent(None, params)[2],
            "bag_length": float(box.extent[0]),
            "bag_width": float(box.extent[1]),
            "bag_pose": box.back_pose(),
            "racket_pose": np.asarray(tool_pose, np.float64),
        }
        return perception.with_registered_cloth(self.assemble(cfg, draw, seed=-1), percept.clouds["deformable"])

    # ------------------------------------------------------------ trajectories
    def _demo_lift(self, instance: TaskInstance, num_frames: int) -> np.ndarray:
        """The demonstration's grasp targets ``(num_frames + 1, G, 4)``: lift the opening straight up."""
        height = instance.extras["config"]["lift_height"]
        start = instance.scene.initial_positions()[instance.scene.grasp_indices]
        s = np.linspace(0.0, 1.0, num_frames + 1)
        s = 0.5 - 0.5 * np.cos(np.pi * s)  # smooth start and stop
        xyz = start[None] + s[:, None, None] * np.array([0.0, 0.0, height])
        return np.concatenate([xyz, np.ones(xyz.shape[:2] + (1,))], axis=-1).astype(np.float32)

    def hold_targets(self, final_lift: np.ndarray, num_frames: int) -> np.ndarray:
        """Keep robot A's grasp targets ``(G, 4)`` fixed for ``num_frames`` frames."""
        return np.broadcast_to(final_lift, (num_frames + 1,) + final_lift.shape).astype(np.float32).copy()

    def demo_final_pose(self, instance: TaskInstance) -> np.ndarray:
        """Racket pose at the end of the scripted insertion (aligned with the bag axis)."""
        cfg = instance.extras["config"]
        bag_pose = instance.extras["bag_pose"]
        tip = instance.extras["tip"]
        local = np.array([cfg["tip_clearance"] + tip, 0.0, cfg["insert_height"]])
        world = np.asarray(geometry.transform_points(jnp.asarray(bag_pose), jnp.asarray(local[None])))[0]
        yaw = 2.0 * np.arctan2(bag_pose[5], bag_pose[6])
        return np.concatenate([world, common.yaw_quat(yaw + np.pi)]).astype(np.float32)

    def insertion_poses(self, instance: TaskInstance, start_pose: np.ndarray, num_frames: int) -> np.ndarray:
        """Scripted path ``(num_frames + 1, 7)``: align in front of the opening, then slide in."""
        cfg = instance.extras["config"]
        bag_pose = jnp.asarray(instance.extras["bag_pose"])
        end = jnp.asarray(self.demo_final_pose(instance))
        entry_local = jnp.array(
            [instance.params["bag_length"] + 0.02 + instance.extras["tip"], 0.0, cfg["insert_height"]]
        )
        entry = jnp.concatenate([geometry.transform_points(bag_pose, entry_local[None])[0], end[3:]])
        n_align = max(1, num_frames // 4)
        s1 = jnp.linspace(0.0, 1.0, n_align + 1)[1:]
        s2 = jnp.linspace(0.0, 1.0, num_frames - n_align + 1)[1:]
        start = jnp.asarray(start_pose)
        first = geometry.pose_interpolate(start[None], entry[None], s1)
        second = geometry.pose_interpolate(entry[None], end[None], s2)
        return np.asarray(jnp.concatenate([start[None], first, second]), np.float32)

    @world_only
    def demonstrate(self, instance: TaskInstance, backend) -> Demonstration:
        """Scripted expert: lift the opening, then insert the racket; returns the final relative pose."""
        cfg = instance.extras["config"]
        lift_f, insert_f = int(cfg["lift_frames"]), int(cfg["insert_frames"])
        total = lift_f + insert_f
        lift = self._demo_lift(instance, lift_f)
        targets = np.concatenate([lift, self.hold_targets(lift[-1], insert_f)[1:]])
        poses = np.concatenate(
            [
                np.broadcast_to(instance.rigid_initial_pose, (lift_f + 1, 7)),
                self.insertion_poses(instance, instance.rigid_initial_pose, insert_f)[1:],
            ]
        )
        rollout = backend.make_rollout(instance.scene, 1, total)
        _, trajectory = rollout(rollout.initial_state(), jnp.asarray(poses[None]), jnp.asarray(targets[None]))
        trajectory = np.asarray(trajectory[0])
        from ..sim.health import check_health

        check_health(trajectory[None], instance.scene)
        final_q = trajectory[-1]
        bag_frame = self.deformable_frame(final_q, instance)
        relative = np.asarray(geometry.pose_relative(jnp.asarray(bag_frame), jnp.asarray(poses[-1])))
        return Demonstration(
            rigid_poses=poses,
            grasp_targets=targets,
            particle_trajectory=trajectory,
            final_relative_pose=relative,
            success=self.success(instance, final_q, poses[-1]),
        )

    # ---------------------------------------------------------------- checks
    def deformable_frame(self, particle_q: np.ndarray, instance: TaskInstance) -> np.ndarray:
        """Bag frame ``(7,)`` from particles: origin at the closed end's centre (bottom layer), +x to the
        opening, +z the bottom layer's upward normal."""
        q = np.asarray(particle_q)
        closed = q[instance.regions["closed_end"]].mean(axis=0)
        opening = q[instance.regions["opening_bottom"]].mean(axis=0)
        bottom = q[instance.regions["bottom"]]
        centered = bottom - bottom.mean(axis=0)
        normal = np.linalg.svd(centered, full_matrices=False)[2][-1]
        normal = normal if normal[2] > 0 else -normal
        x = opening - closed
        x = x - normal * np.dot(x, normal)
        x /= max(np.linalg.norm(x), 1e-9)
        y = np.cross(normal, x)
        rot = np.stack([x, y, normal], axis=1)
        return np.concatenate([closed, common.matrix_to_quat_np(rot)]).astype(np.float32)

    @world_only
    def inside_tests(self, instance: TaskInstance, particle_q, rigid_pose, body_points=None) -> dict:
        """The success check's tests per racket sample: name -> ``(N,)`` bool, True where it passes.

        ``in_outline`` (within the bag's outline in x and y), ``covered`` (the top layer's particle
        nearest in the plane is above it) and ``above_floor`` (the bottom layer's nearest is below it),
        each with the ``success.tolerance`` slack, in the bag frame of ``particle_q (P, 3)`` [m].
        ``body_points (N, 3)`` [m] in the racket's body frame default to the instance's check points:
        samples of the racket's solid on its mid-surface (a procedural racket's frame axes and string
        mid-plane, a user mesh's :func:`smdjax.meshes.mid_surface_points`).
        """
        tol = instance.extras["config"]["success"]["tolerance"]
        q = np.asarray(particle_q)
        inv = geometry.pose_inverse(jnp.asarray(self.deformable_frame(q, instance)))
        body = instance.extras["check_points"] if body_points is None else body_points
        pts_world = geometry.transform_points(jnp.asarray(rigid_pose), jnp.asarray(body))
        pts = np.asarray(geometry.transform_points(inv, pts_world))
        local_q = np.asarray(geometry.transform_points(inv, jnp.asarray(q)))
        open_x = local_q[instance.regions["opening_bottom"], 0].mean()
        half_w = 0.5 * instance.params["bag_width"]
        top = local_q[instance.regions["top"]]
        bottom = local_q[instance.regions["bottom"]]
        nearest_top = top[np.argmin(((pts[:, None, :2] - top[None, :, :2]) ** 2).sum(-1), axis=1)]
        nearest_bottom = bottom[np.argmin(((pts[:, None, :2] - bottom[None, :, :2]) ** 2).sum(-1), axis=1)]
        return {
            "in_outline": (pts[:, 0] >= -tol) & (pts[:, 0] <= open_x + tol) & (np.abs(pts[:, 1]) <= half_w + tol),
            "covered": nearest_top[:, 2] >= pts[:, 2] - tol,
            "above_floor": nearest_bottom[:, 2] <= pts[:, 2] + tol,
        }

    @world_only
    def success(self, instance: TaskInstance, particle_q: np.ndarray, rigid_pose: np.ndarray) -> SuccessReport:
        """Racket fully inside (its solid's samples between the layers, within the bag's outline) and aligned."""
        cfg = instance.extras["config"]["success"]
        q = np.asarray(particle_q)
        frame = jnp.asarray(self.deformable_frame(q, instance))
        tests = self.inside_tests(instance, q, rigid_pose)
        fraction = float(np.logical_and.reduce(list(tests.values())).mean())
        extra = {}
        if instance.extras["user_mesh_check"]:
            on_surface = self.inside_tests(instance, q, rigid_pose, instance.scene.rigid.surface_points)
            extra["surface_inside_fraction"] = float(np.logical_and.reduce(list(on_surface.values())).mean())

        rot = np.asarray(geometry.quat_to_matrix(jnp.asarray(rigid_pose[3:])))
        frame_rot = np.asarray(geometry.quat_to_matrix(frame[3:]))
        axis_angle = np.degrees(np.arccos(np.clip(-rot[:, 0] @ frame_rot[:, 0], -1, 1)))
        face_angle = np.degrees(np.arccos(np.clip(abs(rot[:, 2] @ frame_rot[:, 2]), -1, 1)))
        ok_inside = fraction >= cfg["inside_fraction"]
        ok_axis = axis_angle <= cfg["max_axis_angle_deg"]
        ok_face = face_angle <= cfg["max_face_angle_deg"]
        reasons = []
        if not ok_inside:
            reasons.append(f"only {fraction:.0%} of the racket is inside the bag (need {cfg['inside_fraction']:.0%})")
        if not ok_axis:
            reasons.append(f"racket axis {axis_angle:.1f} deg off the bag axis (max {cfg['max_axis_angle_deg']})")
        if not ok_face:
            reasons.append(f"racket face {face_angle:.1f} deg off the bag plane (max {cfg['max_face_angle_deg']})")
        return SuccessReport(
            success=bool(ok_inside and ok_axis and ok_face),
            reason="; ".join(reasons) or "racket fully inside and aligned",
            metrics={
                "inside_fraction": fraction,
                "axis_angle_deg": float(axis_angle),
                "face_angle_deg": float(face_angle),
                # which of the inside tests the samples fail (a sample may fail several)
                **{f"failing_{name}_fraction": float(1.0 - passed.mean()) for name, passed in tests.items()},
                **extra,  # a user mesh: the share of its surface samples inside, for comparison
            },
        )
