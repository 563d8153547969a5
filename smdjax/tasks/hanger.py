"""Insert hanger into shirt (paper task 1).

A shirt (two layers stitched at shoulders and sides, open at collar, hem and sleeves; see
:mod:`smdjax.scenes.shirt`) lies flat on the table in the shirt frame: hem at x = 0, collar at
x = length, left side at -y, front layer on top. The hanger (:mod:`smdjax.scenes.hanger`) starts
hanging from a rod beyond the collar. The scripted demonstration follows the stage list in spirit: robot B
lifts the right side of the front layer (collar and shoulder band over the hanger's final
footprint), then the left side; robot A brings the hanger in through the collar, flat, above the
lifted shoulder seam, lowers it onto the back layer, and the front layer stays held over it at
the end (as robot A keeps holding the bag opening in the racket task). The simulated cloth has
no self-collision and only particle contacts (no triangle contacts), so two layers that lie flat
coincide and a released layer can fall through the thin hanger arms: the demonstration therefore
lifts the front layer before the hanger passes under it and keeps holding it.

Success (paper appendix: "fully inserted, with its final orientation meeting predefined angular
constraints"), a pure function of the final particles and hanger pose, in the shirt frame fitted
to the back layer: a share of at least ``success.inside_fraction`` of the hanger's arm surface
points lies inside the shirt's outline, under the front layer and over the back layer
(tolerance ``success.tolerance``); the hook axis is within ``success.max_axis_angle_deg`` of the
shirt's hem-to-collar axis, the hanger plane within ``success.max_plane_angle_deg`` of the shirt
plane; the neck is centred (``|y| <= success.max_neck_offset``) and at most
``success.max_neck_depth`` below the collar.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import geometry_np, perception
from ..boundary import world_only
from ..scenes import hanger as hanger_scene
from ..scenes import shirt as shirt_scene
from ..scenes.primitives import quat_about, quat_mul, transform_points_np
from ..sim.base import ClothSpec, SceneSpec
from . import common, register
from .base import Demonstration, SuccessReport, Task, TaskInstance

# The shirt frame is fitted to the back layer's vertices below this template u (the hem half).
FRAME_ANCHOR_U = 0.6

DEFAULT_CONFIG = {
    "seed": 0,
    "shirt_ranges": dict(shirt_scene.DEFAULT_RANGES),
    "hanger_ranges": dict(hanger_scene.DEFAULT_RANGES),
    "cell_size": 0.04,  # cloth resolution [m]
    "shirt_yaw_range_deg": [-8.0, 8.0],
    "shirt_offset_range": 0.03,  # [m], uniform in x and y
    "rod_position": [0.28, 0.0, 0.32],  # rod relative to the collar centre, shirt frame [m]
    "neck_depth": 0.02,  # neck below the collar edge at the end [m]
    "insert_clearance": -0.001,  # arm bottom above the back layer's particle tops [m] (<0: press)
    "entry_gap": 0.14,  # neck distance beyond the collar before sliding in [m]
    "lift_height": 0.08,  # robot B's lift of the front layer [m]
    "hover_fraction": 0.8,  # the hanger slides in at this share of the lift height, then descends
    "lift_pull": -0.02,  # ... and move towards the hem [m] (<0: towards the collar, slackens the seam)
    "band_half_width_margin": 0.0,  # lifted band reaches this far past the arm tips [m] ...
    "band_depth_margin": 0.02,  # ... and this far beyond them towards the hem [m]
    "frames": {"lift": 10, "approach": 16, "insert": 24, "descend": 10, "settle": 10},
    "rigid_mesh": None,  # optional user meshes (see smdjax.meshes, smdjax.tasks.common.user_meshes)
    "deformable_mesh": None,
    "physics": {
        "substeps": 16,
        "frame_dt": 1.0 / 30.0,
        "particle_mass": 0.002,
        "particle_radius": 0.006,
        "stretch_stiffness": 60.0,
        "contact_stiffness": 200.0,
        "contact_damping": 1.0,
        "friction": 0.2,
    },
    "success": {
        "inside_fraction": 0.9,  # share of arm surface points inside the shirt
        "tolerance": 0.006,  # slack of the layer and outline tests [m]
        "max_axis_angle_deg": 15.0,  # hook axis vs shirt axis
        "max_plane_angle_deg": 20.0,  # hanger plane vs shirt plane
        "max_neck_offset": 0.04,  # |y| of the neck in the shirt frame [m]
        "max_neck_depth": 0.10,  # neck below the collar edge [m]
    },
}


# Options of the task config the agent may read: its skills and its model's resolution, never the
# instance's draw (shape ranges, placements, user meshes).
_AGENT_KEYS = ("cell_size", "rod_position", "neck_depth", "insert_clearance", "entry_gap", "lift_height",
               "hover_fraction", "lift_pull", "band_half_width_margin", "band_depth_margin", "frames",
               "physics")  # fmt: skip


def fit_hanger_params(tool_cloud: np.ndarray) -> hanger_scene.HangerParams:
    """A hanger's shape from its observed points in its frame ``(N, 3)`` [m] (neck at the origin, hook
    along +x, arms to ``y = -+width/2`` at ``x = -drop``, thickness along z); the hook's shape nominal."""
    lo, hi = perception.extent_box(tool_cloud)
    nominal = hanger_scene.HangerParams()
    radius = float(np.clip(0.5 * (hi[2] - lo[2]), 0.002, 0.012))
    return dataclasses.replace(
        nominal, width=float(hi[1] - lo[1] - 2 * radius), drop=float(max(-lo[0] - radius, 0.01)), radius=radius
    )


def _shirt_params_from_footprint(cloud: np.ndarray, box) -> shirt_scene.ShirtParams:
    """A shirt's shape from its observed cloud and footprint box: length along the box's x, the body
    width from the lower half (no sleeves there), the sleeves from the rest of the width; sleeve
    width and neck width nominal, scaled with the length."""
    nominal = shirt_scene.ShirtParams()
    pose = box.pose()
    local = geometry_np.transform_points(common.inverse(pose), cloud)
    length = float(box.extent[0])
    lower = local[local[:, 0] < 0.0]  # the hem half (box centre at mid-length)
    body = float(np.ptp(np.quantile(lower[:, 1], [0.01, 0.99]))) if lower.shape[0] > 20 else nominal.body_width
    sleeve = max(0.5 * (float(box.extent[1]) - body), 0.02)
    scale = length / nominal.length
    return dataclasses.replace(
        nominal, length=length, body_width=body, sleeve_length=sleeve,
        sleeve_width=nominal.sleeve_width * scale, neck_width=nominal.neck_width * scale,
    )  # fmt: skip


@register("hanger")
class HangerTask(Task):
    name = "hanger"
    DEFAULT_CONFIG = DEFAULT_CONFIG

    # ------------------------------------------------------------------ scene
    @world_only
    def build(self, config: dict | None, seed: int | None = None) -> TaskInstance:
        """Sample a shirt, a hanger and their poses from ``config`` (``seed`` overrides ``config.seed``)."""
        cfg = common.merge_config(DEFAULT_CONFIG, config)
        seed = int(cfg["seed"] if seed is None else seed)
        return self.assemble(cfg, self.sample(cfg, seed), seed)

    @world_only
    def sample(self, cfg: dict, seed: int) -> dict:
        """The instance's random draw: ``shirt_params``, ``hanger_params``, ``rigid`` (RigidSpec),
        ``rigid_regions``, ``cloth`` (a user ClothMesh or None), ``shirt_pose (7,)``, ``hanger_pose (7,)``."""
        rng = np.random.default_rng(seed)
        sp = shirt_scene.sample_shirt_params(rng, cfg["shirt_ranges"])
        hp = hanger_scene.sample_hanger_params(rng, cfg["hanger_ranges"])
        reference = hanger_scene.make_hanger(hp, seed=seed)
        user_rigid, user_cloth = common.user_meshes(cfg, seed, reference)
        rigid = user_rigid or reference
        rigid_regions = (
            common.generic_rigid_regions(rigid.surface_points)
            if user_rigid
            else hanger_scene.hanger_regions(hp, rigid.surface_points)
        )
        yaw = np.deg2rad(rng.uniform(*cfg["shirt_yaw_range_deg"]))
        offset = rng.uniform(-1.0, 1.0, 2) * cfg["shirt_offset_range"]
        # Shirt frame: centred on the table (collar towards +x).
        shirt_pose = common.pose([offset[0] - 0.5 * sp.length, offset[1], 0.0], common.yaw_quat(yaw))
        rod = transform_points_np(shirt_pose, np.array([[sp.length, 0.0, 0.0]]) + np.asarray(cfg["rod_position"]))[0]
        # Hanging: hook up (body x -> world z), plane facing the shirt (body z -> shirt -x).
        hang = quat_mul(shirt_pose[3:], quat_about([0, 1, 0], -np.pi / 2))
        return {
            "shirt_params": sp, "hanger_params": hp, "rigid": rigid, "rigid_regions": rigid_regions,
            "cloth": user_cloth, "shirt_pose": shirt_pose, "hanger_pose": common.pose(rod, hang),
        }  # fmt: skip

    def assemble(self, cfg: dict, draw: dict, seed: int) -> TaskInstance:
        """The instance of ``draw`` (see :meth:`sample`) at the physics of ``cfg``."""
        phys = cfg["physics"]
        sp, hp = draw["shirt_params"], draw["hanger_params"]
        mesh = draw.get("cloth") or shirt_scene.make_shirt(sp, spacing=cfg["cell_size"])
        common.require_regions(
            self.name, mesh, ["front", "back", "seams", "collar_back", "shoulder_left", "shoulder_right"]
        )
        shirt_pose = np.asarray(draw["shirt_pose"], np.float64)
        rest = mesh.vertices + np.array([0.0, 0.0, phys["particle_radius"] + 1e-4])
        vertices = transform_points_np(shirt_pose, rest)

        # Robot B's lift: the front layer's free vertices over the hanger's final footprint (the
        # collar and the shoulder band under the seam, out to the arm tips plus a margin), one
        # side at a time: "right" (y > 0) first.
        x, y = mesh.vertices[:, 0], mesh.vertices[:, 1]
        front_free = np.setdiff1d(mesh.regions["front"], mesh.regions["seams"])
        reach = 0.5 * hp.width + cfg["band_half_width_margin"]
        depth = cfg["neck_depth"] + hp.drop + cfg["band_depth_margin"]
        band = front_free[(x[front_free] >= sp.length - depth) & (np.abs(y[front_free]) <= reach)]
        right = np.sort(band[y[band] > 0])
        left = np.sort(band[y[band] < 0])
        grasp = np.concatenate([right, left]).astype(np.int32)

        cloth = ClothSpec(
            vertices=vertices,
            faces=mesh.faces,
            particle_mass=phys["particle_mass"],
            particle_radius=phys["particle_radius"],
            stretch_stiffness=phys["stretch_stiffness"],
        )
        scene = SceneSpec(
            cloth=cloth,
            rigid=draw["rigid"],
            grasp_indices=grasp,
            frame_dt=phys["frame_dt"],
            substeps=int(phys["substeps"]),
            contact_stiffness=phys["contact_stiffness"],
            contact_damping=phys["contact_damping"],
            friction=phys["friction"],
        )
        regions = dict(mesh.regions)
        regions["lift_right"], regions["lift_left"] = right.astype(np.int32), left.astype(np.int32)
        back = mesh.regions["back"]
        regions["frame_anchor"] = back[mesh.template[back, 0] < FRAME_ANCHOR_U].astype(np.int32)
        return TaskInstance(
            name=self.name,
            seed=seed,
            params={"shirt": sp.__dict__, "hanger": hp.__dict__, "shirt_pose": shirt_pose.tolist()},
            scene=scene,
            deformable_skeleton=mesh.skeleton,
            deformable_template=mesh.template,
            regions=regions,
            rigid_initial_pose=np.asarray(draw["hanger_pose"], np.float32),
            stages=common.load_stages(self.name),
            extras={
                "config": cfg,
                "shirt_params": sp,
                "hanger_params": hp,
                "shirt_pose": shirt_pose,
                "rest_local": rest,
                "rigid_regions": draw["rigid_regions"],
                "grasp_sides": {"right": np.arange(right.size), "left": right.size + np.arange(left.size)},
            },
        )

    # ------------------------------------------------------------------ agent
    def agent_model(self, config: dict | None, percept, tool_cloud: np.ndarray, tool_pose: np.ndarray) -> TaskInstance:
        """The agent's shirt and hanger: a shirt of the observed footprint (heading prior: the collar
        faces +x) registered to the deformable cloud, a hanger of the observed tool's size."""
        cfg = common.merge_config(DEFAULT_CONFIG, {k: v for k, v in (config or {}).items() if k in _AGENT_KEYS})
        cloud = percept.clouds["deformable"]
        box = perception.planar_box(cloud, prior_yaw=0.0)
        sp = _shirt_params_from_footprint(cloud, box)
        hp = fit_hanger_params(tool_cloud)
        rigid = hanger_scene.make_hanger(hp)
        draw = {
            "shirt_params": sp, "hanger_params": hp, "rigid": rigid,
            "rigid_regions": hanger_scene.hanger_regions(hp, rigid.surface_points), "cloth": None,
            "shirt_pose": box.back_pose(),
            "hanger_pose": np.asarray(tool_pose, np.float64),
        }  # fmt: skip
        return perception.with_registered_cloth(self.assemble(cfg, draw, seed=-1), cloud)

    # ------------------------------------------------------------ trajectories
    def grasp_particles(self, model: TaskInstance, keypoint_particle: int, count: int) -> np.ndarray:
        """Particles the lifting robot holds when it grasps the collar (the plan's grasp_lift stage):
        the demonstration's held band, the front layer's collar and shoulder band over the hanger's
        final footprint on both sides (``lift_right`` and ``lift_left`` of the agent's model)."""
        return np.concatenate([model.regions["lift_right"], model.regions["lift_left"]]).astype(np.int32)

    def lift_offset(self, model: TaskInstance, height: float) -> np.ndarray:
        """The lift moves the held band up by ``height`` [m] and by ``-config.lift_pull`` along the
        shirt's hem-to-collar axis (the demonstration's lift)."""
        pull = model.extras["config"]["lift_pull"]
        return common.quat_rotate_np(model.extras["shirt_pose"][3:], np.array([-pull, 0.0, float(height)]))

    def demo_final_pose(self, instance: TaskInstance) -> np.ndarray:
        """Hanger pose at the end of the scripted insertion (flat, centred, neck under the collar)."""
        cfg, sp = instance.extras["config"], instance.extras["shirt_params"]
        return self._pose_in_shirt(instance, sp.length - cfg["neck_depth"], 0.0)

    def carry_pose(self, instance: TaskInstance) -> np.ndarray:
        """Where robot A holds the hanger after taking it off the rod: flat, hook towards the collar,
        ``entry_gap`` beyond the collar at the hover height of the demonstration (the rod is fixed
        relative to the shirt, so this pose is a fixed offset from the rod)."""
        cfg, sp = instance.extras["config"], instance.extras["shirt_params"]
        hover = cfg["hover_fraction"] * cfg["lift_height"] - self._insert_height(instance)
        return self._pose_in_shirt(instance, sp.length + cfg["entry_gap"], hover)

    def rigid_primitive(
        self, instance: TaskInstance, operation: str, start_pose: np.ndarray, params: dict | None = None
    ) -> np.ndarray:
        """Scripted motion of an auxiliary stage, ``(F + 1, 7)``: ``"grasp_lift"`` lifts the hanger
        off the rod by ``params["height_m"]`` [m] and carries it to :meth:`carry_pose` (above it
        first, then down), the first segments of the demonstration's path."""
        if operation != "grasp_lift":
            raise ValueError(f"hanger: no rigid primitive {operation!r} (known: 'grasp_lift')")
        fr = instance.extras["config"]["frames"]
        start = np.asarray(start_pose, np.float64)
        off_rod = start.copy()
        off_rod[2] += float((params or {}).get("height_m", 0.05))
        carry = self.carry_pose(instance)
        above = carry.copy()
        above[2] += 0.05
        half = fr["approach"] // 2
        frames = [fr["lift"], fr["lift"] + half, fr["approach"] - half]
        return common.pose_path([start, off_rod, above, carry], frames).astype(np.float32)

    def _insert_height(self, instance: TaskInstance) -> float:
        cfg, hp = instance.extras["config"], instance.extras["hanger_params"]
        r = cfg["physics"]["particle_radius"]
        return 2.0 * r + 1e-4 + cfg["insert_clearance"] + hp.radius

    def _pose_in_shirt(self, instance: TaskInstance, x: float, z_extra: float) -> np.ndarray:
        local = common.pose([x, 0.0, self._insert_height(instance) + z_extra], [0, 0, 0, 1])
        return common.compose(instance.extras["shirt_pose"], local)

    def demo_trajectory(self, instance: TaskInstance) -> tuple[np.ndarray, np.ndarray]:
        """Scripted ``(rigid_poses (F + 1, 7), grasp_targets (F + 1, G, 4))``."""
        cfg, sp = instance.extras["config"], instance.extras["shirt_params"]
        fr = cfg["frames"]
        sides = instance.extras["grasp_sides"]
        shirt_pose = instance.extras["shirt_pose"]
        rest = instance.scene.cloth.vertices[instance.scene.grasp_indices]
        g = rest.shape[0]
        up = np.zeros((g, 3))
        lifted = common.quat_rotate_np(shirt_pose[3:], np.array([-cfg["lift_pull"], 0.0, cfg["lift_height"]]))
        w_none, w_right, w_both = np.zeros(g), np.zeros(g), np.ones(g)
        w_right[sides["right"]] = 1.0
        off_right = up.copy()
        off_right[sides["right"]] = lifted
        off_both = np.broadcast_to(lifted, (g, 3))
        w_left = np.zeros(g)
        w_left[sides["left"]] = 1.0
        targets = common.grasp_schedule(
            rest,
            [
                (0, up, w_none),
                (fr["lift"], off_right, w_right),  # lift_collar_right
                (fr["lift"], off_both, w_both),  # lift_collar_left (held while inserting)
                (fr["approach"] + fr["insert"] + fr["descend"], off_both, w_both),  # insert
                (fr["settle"], off_both, w_both),  # hold: the front layer stays lifted over the arms
            ],
        )
        start = np.asarray(instance.rigid_initial_pose, np.float64)
        hover = cfg["hover_fraction"] * cfg["lift_height"] - self._insert_height(instance)
        entry = self._pose_in_shirt(instance, sp.length + cfg["entry_gap"], hover)
        above_entry = self._pose_in_shirt(instance, sp.length + cfg["entry_gap"], hover + 0.05)
        inside = self._pose_in_shirt(instance, sp.length - cfg["neck_depth"], hover)
        end = self.demo_final_pose(instance)
        poses = common.pose_path(
            [start, above_entry, entry, inside, end, end],
            [2 * fr["lift"], fr["approach"], fr["insert"], fr["descend"], fr["settle"]],
        )
        assert poses.shape[0] == targets.shape[0], (poses.shape, targets.shape)
        return poses.astype(np.float32), targets

    @world_only
    def demonstrate(self, instance: TaskInstance, backend) -> Demonstration:
        """Scripted expert (see module doc); returns the final relative pose T_rd and the success report."""
        import jax.numpy as jnp

        from ..sim.health import check_health

        poses, targets = self.demo_trajectory(instance)
        rollout = backend.make_rollout(instance.scene, 1, poses.shape[0] - 1)
        _, trajectory = rollout(rollout.initial_state(), jnp.asarray(poses[None]), jnp.asarray(targets[None]))
        trajectory = np.asarray(trajectory[0])
        check_health(trajectory[None], instance.scene)
        final_q = trajectory[-1]
        frame = self.deformable_frame(final_q, instance)
        relative = common.compose(common.inverse(frame), np.asarray(poses[-1], np.float64))
        return Demonstration(
            rigid_poses=poses,
            grasp_targets=targets,
            particle_trajectory=trajectory,
            final_relative_pose=relative.astype(np.float32),
            success=self.success(instance, final_q, poses[-1]),
        )

    # ---------------------------------------------------------------- checks
    def deformable_frame(self, particle_q: np.ndarray, instance: TaskInstance) -> np.ndarray:
        """Shirt frame ``(7,)``: rigid fit of the back layer's hem half (region ``frame_anchor``,
        template u < :data:`FRAME_ANCHOR_U`, away from the lifted shoulders) to its rest shape;
        hem at x = 0, collar at x = length, z up."""
        back = instance.regions["frame_anchor"]
        rest = instance.extras["rest_local"]
        return common.fit_frame(rest[back], np.asarray(particle_q, np.float64)[back]).astype(np.float32)

    @world_only
    def success(self, instance: TaskInstance, particle_q: np.ndarray, rigid_pose: np.ndarray) -> SuccessReport:
        """Hanger inside the shirt and aligned (see module doc); a pure function of the final state."""
        cfg = instance.extras["config"]["success"]
        sp = instance.extras["shirt_params"]
        tol = cfg["tolerance"]
        q = np.asarray(particle_q, np.float64)[: instance.scene.cloth.num_particles]
        frame = self.deformable_frame(q, instance).astype(np.float64)
        inv = common.inverse(frame)
        local_q = transform_points_np(inv, q)
        rig = instance.extras["rigid_regions"]
        arms = np.concatenate([rig["arm_left"], rig["arm_right"]])
        pts = transform_points_np(inv, common.rigid_points_world(instance, rigid_pose)[arms])
        mesh_faces = instance.scene.cloth.faces
        regions = instance.regions
        member_front = np.zeros(q.shape[0], bool)
        member_front[regions["front"]] = True
        member_back = np.zeros(q.shape[0], bool)
        member_back[regions["back"]] = True
        front_faces = mesh_faces[np.all(member_front[mesh_faces], axis=1)]
        back_faces = mesh_faces[np.all(member_back[mesh_faces], axis=1)]
        half, span = 0.5 * sp.body_width, 0.5 * sp.body_width + sp.sleeve_length
        x, y = pts[:, 0], pts[:, 1]
        sleeve_zone = x >= sp.length - sp.sleeve_width
        in_outline = (x >= -tol) & (x <= sp.length + tol) & (np.abs(y) <= np.where(sleeve_zone, span, half) + tol)
        inside = in_outline & common.between_layers(pts, local_q, front_faces, back_faces, tol)
        fraction = float(inside.mean())

        rot = common.quat_to_matrix_np(common.quat_mul(inv[3:], np.asarray(rigid_pose, np.float64)[3:]))
        axis_angle = common.angle_deg(rot[:, 0], np.array([1.0, 0.0, 0.0]))
        plane_angle = common.angle_deg(rot[:, 2], np.array([0.0, 0.0, 1.0]), unsigned=True)
        neck = transform_points_np(inv, np.asarray(rigid_pose, np.float64)[None, :3])[0]
        neck_offset, neck_depth = abs(float(neck[1])), float(sp.length - neck[0])
        need, ax_max, pl_max = cfg["inside_fraction"], cfg["max_axis_angle_deg"], cfg["max_plane_angle_deg"]
        off_max, depth_max = cfg["max_neck_offset"], cfg["max_neck_depth"]
        checks = [
            (
                fraction >= need,
                f"only {fraction:.0%} of the hanger's arms are inside the shirt (need {need:.0%})",
            ),
            (axis_angle <= ax_max, f"hook axis {axis_angle:.1f} deg off the shirt axis (max {ax_max})"),
            (plane_angle <= pl_max, f"hanger plane {plane_angle:.1f} deg off the shirt plane (max {pl_max})"),
            (neck_offset <= off_max, f"neck {neck_offset:.3f} m off the shirt's centre line (max {off_max})"),
            (
                -tol <= neck_depth <= depth_max,
                f"neck {neck_depth:.3f} m below the collar (allowed 0..{depth_max})",
            ),
        ]
        reasons = [msg for ok, msg in checks if not ok]
        return SuccessReport(
            success=not reasons,
            reason="; ".join(reasons) or "hanger fully inside the shirt and aligned",
            metrics={
                "inside_fraction": fraction,
                "axis_angle_deg": axis_angle,
                "plane_angle_deg": plane_angle,
                "neck_offset_m": neck_offset,
                "neck_depth_m": neck_depth,
            },
        )
