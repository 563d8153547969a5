"""Put book into backpack (paper task 3).

A backpack (a pocket with depth: front, back and gusset panels, open on top; see
:mod:`smdjax.scenes.backpack`) lies flat on the table in the backpack frame: bottom at x = 0, the
opening at x = height facing +x, back panel on the table, front panel on top. The book
(:mod:`smdjax.scenes.book`) lies flat on the table beyond the opening. The scripted
demonstration: robot A lifts the front panel (held as a patch over the book's final footprint,
moved slightly towards the bottom to slacken the gusset); robot B picks up the book, brings it in
through the opening leading edge first, flat, above the back panel, lowers it onto the back
panel, and robot A keeps holding the front panel over it. The simulated cloth has no
self-collision and only particle contacts, so panels that lie flat coincide: the front panel is
lifted before the book passes under it (see :mod:`smdjax.tasks.hanger`).

Success (paper appendix: "placed inside the bag with correct spatial alignment"), a pure function
of the final particles and book pose, in the backpack frame fitted to the back panel: a share of
at least ``success.inside_fraction`` of the book's surface samples lies inside the backpack's
outline (``0 <= x <= height``, ``|y| <= width/2``, with ``success.tolerance``) and, projected onto
the book's mid-plane and inset by :data:`EDGE_INSET` from its edges, under the front panel and
over the back panel; the book's long axis is
within ``success.max_axis_angle_deg`` of the backpack's bottom-to-opening axis and its cover within
``success.max_face_angle_deg`` of the panels.
"""

from __future__ import annotations

import numpy as np

from .. import perception
from ..boundary import world_only
from ..scenes import backpack as backpack_scene
from ..scenes import book as book_scene
from ..scenes.primitives import transform_points_np
from ..sim.base import ClothSpec, SceneSpec
from . import common, register
from .base import Demonstration, SuccessReport, Task, TaskInstance

# The backpack frame is fitted to back-panel vertices with template u above this (away from the
# bottom gusset, which lifts with the front panel).
FRAME_ANCHOR_U = 0.3
# The layer test ignores the outer EDGE_INSET [m] of the book (see BookTask.success).
EDGE_INSET = 0.02

DEFAULT_CONFIG = {
    "seed": 0,
    "backpack_ranges": dict(backpack_scene.DEFAULT_RANGES),
    "book_ranges": dict(book_scene.DEFAULT_RANGES),
    "cell_size": 0.04,  # cloth resolution [m]
    "backpack_yaw_range_deg": [-8.0, 8.0],
    "backpack_offset_range": 0.03,  # [m], uniform in x and y
    "book_start_gap": 0.06,  # book's leading edge beyond the opening at start [m]
    "book_offset_range": 0.03,  # lateral offset of the book's start [m]
    "book_yaw_range_deg": [-10.0, 10.0],
    "lead_share": 0.4,  # final gap to the bottom = lead_share * (backpack height - book height)
    "insert_clearance": -0.001,  # book bottom above the back panel's particle tops [m]
    "entry_gap": 0.05,  # leading edge beyond the opening before sliding in [m]
    "lift_height": 0.12,  # robot A's lift of the front panel [m]
    "lift_pull": 0.02,  # ... and move towards the bottom [m]
    "patch_margin": 0.04,  # the held patch extends this far beyond the book's footprint [m]
    "hover_fraction": 0.45,  # book bottom height while sliding in, as a share of the lift
    "frames": {"lift": 15, "approach": 16, "insert": 24, "descend": 10, "settle": 10},
    "rigid_mesh": None,  # optional user meshes (see smdjax.tasks.common.user_meshes)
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
        "inside_fraction": 0.9,  # share of the book's surface points inside the backpack
        "tolerance": 0.006,  # slack of the layer and outline tests [m]
        "max_axis_angle_deg": 15.0,  # book long axis vs backpack axis
        "max_face_angle_deg": 20.0,  # cover vs panels
    },
}


# Options of the task config the agent may read: its skills and its model's resolution, never the
# instance's draw (shape ranges, placements, user meshes).
_AGENT_KEYS = ("cell_size", "lead_share", "patch_margin", "insert_clearance", "entry_gap", "lift_height",
               "hover_fraction", "lift_pull", "frames", "physics")  # fmt: skip


@register("book")
class BookTask(Task):
    name = "book"
    DEFAULT_CONFIG = DEFAULT_CONFIG

    # ------------------------------------------------------------------ scene
    @world_only
    def build(self, config: dict | None, seed: int | None = None) -> TaskInstance:
        """Sample a backpack, a book and their poses (``seed`` overrides ``config.seed``)."""
        cfg = common.merge_config(DEFAULT_CONFIG, config)
        seed = int(cfg["seed"] if seed is None else seed)
        return self.assemble(cfg, self.sample(cfg, seed), seed)

    @world_only
    def sample(self, cfg: dict, seed: int) -> dict:
        """The instance's random draw: ``backpack_params``, ``book_params``, ``rigid``, ``rigid_regions``,
        ``cloth`` (a user ClothMesh or None), ``backpack_pose (7,)``, ``book_pose (7,)``."""
        rng = np.random.default_rng(seed)
        bp = backpack_scene.sample_backpack_params(rng, cfg["backpack_ranges"])
        kp = book_scene.sample_book_params(rng, cfg["book_ranges"])
        reference = book_scene.make_book(kp, seed=seed)
        user_rigid, user_cloth = common.user_meshes(cfg, seed, reference)
        rigid = user_rigid or reference
        rigid_regions = (
            common.generic_rigid_regions(rigid.surface_points)
            if user_rigid
            else book_scene.book_regions(kp, rigid.surface_points)
        )
        yaw = np.deg2rad(rng.uniform(*cfg["backpack_yaw_range_deg"]))
        offset = rng.uniform(-1.0, 1.0, 2) * cfg["backpack_offset_range"]
        bag_pose = common.pose([offset[0] - 0.5 * bp.height - 0.1, offset[1], 0.0], common.yaw_quat(yaw))
        b_yaw = np.deg2rad(rng.uniform(*cfg["book_yaw_range_deg"]))
        lateral = rng.uniform(-1.0, 1.0) * cfg["book_offset_range"]
        start_local = common.pose(
            [bp.height + cfg["book_start_gap"] + 0.5 * kp.height, lateral, 0.5 * kp.thickness + 1e-3],
            common.yaw_quat(b_yaw),
        )
        return {
            "backpack_params": bp, "book_params": kp, "rigid": rigid, "rigid_regions": rigid_regions,
            "cloth": user_cloth, "backpack_pose": bag_pose, "book_pose": common.compose(bag_pose, start_local),
        }  # fmt: skip

    def assemble(self, cfg: dict, draw: dict, seed: int) -> TaskInstance:
        """The instance of ``draw`` (see :meth:`sample`) at the physics of ``cfg``."""
        phys = cfg["physics"]
        bp, kp = draw["backpack_params"], draw["book_params"]
        mesh = draw.get("cloth") or backpack_scene.make_backpack(bp, spacing=cfg["cell_size"])
        common.require_regions(self.name, mesh, ["front", "back"])
        bag_pose = np.asarray(draw["backpack_pose"], np.float64)
        rest = mesh.vertices + np.array([0.0, 0.0, phys["particle_radius"] + 1e-4])
        vertices = transform_points_np(bag_pose, rest)

        lead = cfg["lead_share"] * (bp.height - kp.height)
        x, y = mesh.vertices[:, 0], mesh.vertices[:, 1]
        front = mesh.regions["front"]
        m = cfg["patch_margin"]
        inner = np.abs(y[front]) <= min(0.5 * kp.width + m, 0.5 * bp.width - 0.6 * cfg["cell_size"])
        patch = front[inner & (x[front] >= max(lead - m, 0.6 * cfg["cell_size"]))]
        grasp = np.sort(patch).astype(np.int32)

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
        regions["lift_patch"] = grasp
        back = mesh.regions["back"]
        regions["frame_anchor"] = back[mesh.template[back, 0] > FRAME_ANCHOR_U].astype(np.int32)
        return TaskInstance(
            name=self.name,
            seed=seed,
            params={"backpack": bp.__dict__, "book": kp.__dict__, "backpack_pose": bag_pose.tolist()},
            scene=scene,
            deformable_skeleton=mesh.skeleton,
            deformable_template=mesh.template,
            regions=regions,
            rigid_initial_pose=np.asarray(draw["book_pose"], np.float32),
            stages=common.load_stages(self.name),
            extras={
                "config": cfg,
                "backpack_params": bp,
                "book_params": kp,
                "backpack_pose": bag_pose,
                "rest_local": rest,
                "rigid_regions": draw["rigid_regions"],
                "lead": lead,
            },
        )

    # ------------------------------------------------------------------ agent
    def agent_model(self, config: dict | None, percept, tool_cloud: np.ndarray, tool_pose: np.ndarray) -> TaskInstance:
        """The agent's backpack and book: a backpack of the observed footprint (heading prior: the
        opening faces +x; its depth from the observed height) registered to the deformable cloud, a
        book of the observed tool's size."""
        cfg = common.merge_config(DEFAULT_CONFIG, {k: v for k, v in (config or {}).items() if k in _AGENT_KEYS})
        cloud = percept.clouds["deformable"]
        box = perception.planar_box(cloud, prior_yaw=0.0)
        radius = cfg["physics"]["particle_radius"]
        depth = float(np.clip(box.top - radius, 0.01, 0.1))
        bp = backpack_scene.BackpackParams(height=float(box.extent[0]), width=float(box.extent[1]), depth=depth)
        lo, hi = perception.extent_box(tool_cloud)
        kp = book_scene.BookParams(
            height=float(hi[0] - lo[0]), width=float(hi[1] - lo[1]), thickness=float(hi[2] - lo[2])
        )
        rigid = book_scene.make_book(kp)
        draw = {
            "backpack_params": bp, "book_params": kp, "rigid": rigid,
            "rigid_regions": book_scene.book_regions(kp, rigid.surface_points), "cloth": None,
            "backpack_pose": box.back_pose(),
            "book_pose": np.asarray(tool_pose, np.float64),
        }  # fmt: skip
        return perception.with_registered_cloth(self.assemble(cfg, draw, seed=-1), cloud)

    # ------------------------------------------------------------ trajectories
    def grasp_particles(self, model: TaskInstance, keypoint_particle: int, count: int) -> np.ndarray:
        """Particles robot A holds when it grasps the front panel (the plan's grasp_lift stage): the
        demonstration's held patch over the book's final footprint (region ``lift_patch`` of the model)."""
        return np.asarray(model.regions["lift_patch"], np.int32)

    def lift_offset(self, model: TaskInstance, height: float) -> np.ndarray:
        """The lift moves the held patch up by ``height`` [m] and by ``config.lift_pull`` towards the
        bottom (the demonstration's lift)."""
        pull = model.extras["config"]["lift_pull"]
        return common.quat_rotate_np(model.extras["backpack_pose"][3:], np.array([-pull, 0.0, float(height)]))

    def rigid_primitive(
        self, instance: TaskInstance, operation: str, start_pose: np.ndarray, params: dict | None = None
    ) -> np.ndarray:
        """Scripted motion of an auxiliary stage, ``(F + 1, 7)``: ``"grasp_lift"`` picks the book up,
        straight up by ``params["height_m"]`` [m] from ``start_pose`` over ``frames.lift`` frames
        (the demonstration lifts it to its hover height before sliding it in)."""
        if operation != "grasp_lift":
            raise ValueError(f"book: no rigid primitive {operation!r} (known: 'grasp_lift')")
        cfg = instance.extras["config"]
        height = float((params or {}).get("height_m", cfg["hover_fraction"] * cfg["lift_height"]))
        start = np.asarray(start_pose, np.float64)
        up = start.copy()
        up[2] += height
        return common.pose_path([start, up], [int(cfg["frames"]["lift"])]).astype(np.float32)

    def _insert_height(self, instance: TaskInstance) -> float:
        cfg, kp = instance.extras["config"], instance.extras["book_params"]
        return 2.0 * cfg["physics"]["particle_radius"] + 1e-4 + cfg["insert_clearance"] + 0.5 * kp.thickness

    def _pose_in_bag(self, instance: TaskInstance, lead_x: float, z: float) -> np.ndarray:
        kp = instance.extras["book_params"]
        local = common.pose([lead_x + 0.5 * kp.height, 0.0, z], [0, 0, 0, 1])
        return common.compose(instance.extras["backpack_pose"], local)

    def demo_final_pose(self, instance: TaskInstance) -> np.ndarray:
        """Book pose at the end of the scripted insertion (flat on the back panel, centred)."""
        return self._pose_in_bag(instance, instance.extras["lead"], self._insert_height(instance))

    def demo_trajectory(self, instance: TaskInstance) -> tuple[np.ndarray, np.ndarray]:
        """Scripted ``(rigid_poses (F + 1, 7), grasp_targets (F + 1, G, 4))``."""
        cfg, bp, kp = instance.extras["config"], instance.extras["backpack_params"], instance.extras["book_params"]
        fr = cfg["frames"]
        bag_pose = instance.extras["backpack_pose"]
        rest = instance.scene.cloth.vertices[instance.scene.grasp_indices]
        lifted = common.quat_rotate_np(bag_pose[3:], np.array([-cfg["lift_pull"], 0.0, cfg["lift_height"]]))
        hold = fr["approach"] + fr["insert"] + fr["descend"] + fr["settle"]
        targets = common.grasp_schedule(
            rest,
            [(0, np.zeros(3), 0.0), (fr["lift"], lifted, 1.0), (hold, lifted, 1.0)],  # lift_backpack_opening
        )
        hover = cfg["hover_fraction"] * cfg["lift_height"] + 0.5 * kp.thickness
        start = np.asarray(instance.rigid_initial_pose, np.float64)
        entry_x = bp.height + cfg["entry_gap"]
        above_entry = self._pose_in_bag(instance, entry_x, hover + 0.05)  # grasp_book: pick up
        entry = self._pose_in_bag(instance, entry_x, hover)
        inside = self._pose_in_bag(instance, instance.extras["lead"], hover)  # insert_book
        end = self.demo_final_pose(instance)
        poses = common.pose_path(
            [start, above_entry, entry, inside, end, end],
            [fr["lift"], fr["approach"], fr["insert"], fr["descend"], fr["settle"]],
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
        relative = common.compose(common.inverse(frame.astype(np.float64)), np.asarray(poses[-1], np.float64))
        return Demonstration(
            rigid_poses=poses,
            grasp_targets=targets,
            particle_trajectory=trajectory,
            final_relative_pose=relative.astype(np.float32),
            success=self.success(instance, final_q, poses[-1]),
        )

    # ---------------------------------------------------------------- checks
    def deformable_frame(self, particle_q: np.ndarray, instance: TaskInstance) -> np.ndarray:
        """Backpack frame ``(7,)``: rigid fit of the back panel (region ``frame_anchor``, template
        u > :data:`FRAME_ANCHOR_U`) to its rest shape; bottom at x = 0, opening at x = height, z up."""
        anchor = instance.regions["frame_anchor"]
        rest = instance.extras["rest_local"]
        return common.fit_frame(rest[anchor], np.asarray(particle_q, np.float64)[anchor]).astype(np.float32)

    @world_only
    def success(self, instance: TaskInstance, particle_q: np.ndarray, rigid_pose: np.ndarray) -> SuccessReport:
        """Book inside the backpack and aligned (see module doc); a pure function of the final state."""
        cfg = instance.extras["config"]["success"]
        bp = instance.extras["backpack_params"]
        tol = cfg["tolerance"]
        q = np.asarray(particle_q, np.float64)[: instance.scene.cloth.num_particles]
        inv = common.inverse(self.deformable_frame(q, instance).astype(np.float64))
        local_q = transform_points_np(inv, q)
        # The layer test is made on the book's mid-plane (surface samples flattened to body z = 0)
        # and inset from its edges by EDGE_INSET: a 4 cm cloth mesh cannot resolve the book's edges
        # (a steep gusset beside an edge projects over it), but it does say what lies over and under.
        kp = instance.extras["book_params"]
        body = instance.scene.rigid.surface_points
        half = np.array([0.5 * kp.height, 0.5 * kp.width])
        inset = np.clip(body[:, :2], -half + EDGE_INSET, half - EDGE_INSET)
        mid = np.concatenate([inset, np.zeros((body.shape[0], 1))], axis=1)
        pose = np.asarray(rigid_pose, np.float64)
        pts = transform_points_np(inv, transform_points_np(pose, mid))
        outline_pts = transform_points_np(inv, transform_points_np(pose, body))
        faces = instance.scene.cloth.faces
        member = np.zeros((2, q.shape[0]), bool)
        member[0, instance.regions["front"]] = True
        member[1, instance.regions["back"]] = True
        front_faces = faces[np.all(member[0][faces], axis=1)]
        back_faces = faces[np.all(member[1][faces], axis=1)]
        x, y = outline_pts[:, 0], outline_pts[:, 1]
        in_outline = (x >= -tol) & (x <= bp.height + tol) & (np.abs(y) <= 0.5 * bp.width + tol)
        inside = in_outline & common.between_layers(pts, local_q, front_faces, back_faces, tol)
        fraction = float(inside.mean())
        rot = common.quat_to_matrix_np(common.quat_mul(inv[3:], np.asarray(rigid_pose, np.float64)[3:]))
        axis_angle = common.angle_deg(rot[:, 0], np.array([1.0, 0.0, 0.0]))
        face_angle = common.angle_deg(rot[:, 2], np.array([0.0, 0.0, 1.0]), unsigned=True)
        need, ax_max, fa_max = cfg["inside_fraction"], cfg["max_axis_angle_deg"], cfg["max_face_angle_deg"]
        checks = [
            (fraction >= need, f"only {fraction:.0%} of the book is inside the backpack (need {need:.0%})"),
            (axis_angle <= ax_max, f"book axis {axis_angle:.1f} deg off the backpack axis (max {ax_max})"),
            (face_angle <= fa_max, f"book cover {face_angle:.1f} deg off the backpack panels (max {fa_max})"),
        ]
        reasons = [msg for ok, msg in checks if not ok]
        return SuccessReport(
            success=not reasons,
            reason="; ".join(reasons) or "book inside the backpack and aligned",
            metrics={"inside_fraction": fraction, "axis_angle_deg": axis_angle, "face_angle_deg": face_angle},
        )
