"""Scoop peanuts into bag (paper task 4).

A bag (two cloth layers stitched on three sides, open at x = length; :func:`smdjax.scenes.cloth.make_pocket`)
lies flat on the table in the bag frame: closed end at x = 0, opening towards +x. A pile of peanuts
(loose particles, :func:`smdjax.scenes.scoop.peanut_pile`) lies beyond the opening and a scoop
(:mod:`smdjax.scenes.scoop`, kinematic) beyond the pile. The scripted demonstration: robot B
sweeps the scoop through the pile (lip first, towards the bag) with its floor flush with the
table, so the lip passes under the peanuts and they end on the floor; it tips the scoop back and
lifts it; robot A lifts the top layer at the middle of the opening; robot B brings the lip over
the opening, inside the bag, and tips the scoop forward so the peanuts roll into the bag; robot A
keeps holding the opening.

Success (paper appendix: "all peanuts completely transferred into the bag"), a pure function of
the final particles: every peanut centre lies inside the bag's outline (``0 <= x <= length``,
``|y| <= width/2``, with ``success.tolerance``), under the top layer and over the bottom layer (the
layer test of :mod:`smdjax.tasks.common`). The scoop pose is not judged.

Loose particles switch on the backend's particle-particle contact (peanut-peanut, peanut-cloth
and cloth-cloth).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import perception
from ..boundary import world_only
from ..scenes import scoop as scoop_scene
from ..scenes.cloth import make_pocket
from ..scenes.primitives import quat_about, quat_mul, transform_points_np
from ..sim.base import ClothSpec, SceneSpec
from . import common, register
from .base import Demonstration, SuccessReport, Task, TaskInstance

# The bag frame is fitted to bottom-layer vertices with template u below this (away from the
# lifted opening).
FRAME_ANCHOR_U = 0.7

DEFAULT_CONFIG = {
    "seed": 0,
    "bag_ranges": {"length": [0.26, 0.32], "width": [0.24, 0.28]},  # [m]
    "scoop_ranges": dict(scoop_scene.DEFAULT_RANGES),
    "peanut_count": [5, 7],  # inclusive range of the number of peanuts
    "peanut_radius": 0.008,  # [m]
    "peanut_mass": 0.003,  # [kg]
    "cell_size": 0.04,  # cloth resolution [m]
    "bag_yaw_range_deg": [-8.0, 8.0],
    "bag_offset_range": 0.03,  # [m]
    "pile_gap": 0.16,  # pile centre beyond the opening [m]
    "pile_offset_range": 0.02,  # lateral offset of the pile [m]
    "scoop_start_gap": 0.08,  # scoop lip beyond the pile's far edge at start [m]
    "sweep_past": 0.03,  # the back wall passes the pile centre by this much [m]
    "sweep_floor_height": 0.0005,  # height of the floor's top surface while sweeping [m]
    "tilt_back_deg": 20.0,  # carrying tilt (lip up)
    "pour_tilt_deg": 35.0,  # pouring tilt (lip down)
    "pour_depth": 0.06,  # lip inside the opening while pouring [m] (0.08: measured less robust)
    "pour_height": 0.045,  # lip height while pouring [m]
    "lift_height": 0.11,  # robot A's lift of the opening [m]
    "lift_pull": 0.0,  # ... and its move towards the closed end [m] (<0: out over the scoop)
    "grasp_count": 3,  # particles robot A holds at the middle of the opening
    "frames": {"ready": 6, "sweep": 24, "tilt": 10, "carry": 25, "pour": 20, "settle": 20},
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
        "friction": 0.3,
    },
    "success": {
        "tolerance": 0.01,  # slack of the outline and layer tests [m]
    },
}


def _opening_grasp(regions: dict, template: np.ndarray, count: int) -> np.ndarray:
    """Indices ``(count,)`` of the opening's top-edge particles robot A holds in the demonstration:
    ``count`` consecutive ones at the middle of the edge (``regions``, ``template`` of the bag's mesh)."""
    opening = np.asarray(regions["opening_top"])
    count = int(count)
    if not 1 <= count <= len(opening):
        raise ValueError(f"peanuts: grasp_count must be in [1, {len(opening)}] (the opening's top edge), got {count}")
    # order along the edge by template v (0..1 across the width)
    ordered = opening[np.argsort(np.asarray(template)[opening, 1], kind="stable")]
    centre = 0.5 * (len(ordered) - 1)
    start = int(np.clip(round(centre - 0.5 * (count - 1)), 0, len(ordered) - count))
    return np.asarray(ordered[start : start + count], np.int32)


def _layer_faces(instance: TaskInstance) -> tuple[np.ndarray, np.ndarray]:
    """``(top_faces, bottom_faces)`` of the bag for the layer test.

    The stitched seam vertices are shared by both layers and belong to region ``bottom`` only
    (:func:`smdjax.scenes.cloth.make_pocket`). A top face is one with a vertex of the top layer alone;
    requiring all three vertices in ``top`` would drop the top faces along the three seams, a cell
    wide strip (4 cm at the default resolution) where a peanut on the bottom layer, under the top
    layer, was counted outside (measured: seed 0, a peanut 2.6 cm from the closed end).
    """
    faces = np.asarray(instance.scene.cloth.faces)
    n = instance.scene.cloth.num_particles
    top_only = np.zeros(n, bool)
    top_only[instance.regions["top"]] = True
    top_only[instance.regions["bottom"]] = False
    in_bottom = np.zeros(n, bool)
    in_bottom[instance.regions["bottom"]] = True
    is_top = np.any(top_only[faces], axis=1)
    return faces[is_top], faces[~is_top & np.all(in_bottom[faces], axis=1)]


# Options of the task config the agent may read: its skills, its model's resolution and the family's
# constants (the peanuts' size and mass), never the instance's draw (ranges, placements, user meshes).
_AGENT_KEYS = ("peanut_radius", "peanut_mass", "cell_size", "sweep_past", "sweep_floor_height", "tilt_back_deg",
               "pour_tilt_deg", "pour_depth", "pour_height", "lift_height", "lift_pull", "grasp_count", "frames",
               "physics")  # fmt: skip


def fit_scoop_params(tool_cloud: np.ndarray) -> scoop_scene.ScoopParams:
    """A scoop's tray from its observed points in its frame ``(N, 3)`` [m] (back wall at x = 0, lip at
    x = length, floor at z = 0): length, width and wall height from the tray's points; the handle nominal."""
    tray = np.asarray(tool_cloud)[np.asarray(tool_cloud)[:, 0] > 0.0]
    lo, hi = perception.extent_box(tray if tray.shape[0] >= 20 else tool_cloud)
    t = scoop_scene.PLATE_THICKNESS
    nominal = scoop_scene.ScoopParams()
    return dataclasses.replace(
        nominal, length=float(hi[0]), width=float(max(hi[1] - lo[1] - 2 * t, 0.03)),
        wall_height=float(np.clip(hi[2], 0.01, 0.08)),
    )  # fmt: skip


@register("peanuts")
class PeanutsTask(Task):
    name = "peanuts"
    DEFAULT_CONFIG = DEFAULT_CONFIG
    # the peanuts are about one pixel each in the default views: a closer, finer view of the pile
    extra_camera_views = {
        "pile": {"position": [0.03, -0.45, 0.40], "target": [0.03, 0.0, 0.0], "width": 192, "height": 144}
    }

    # ------------------------------------------------------------------ scene
    @world_only
    def build(self, config: dict | None, seed: int | None = None) -> TaskInstance:
        """Sample a bag, a scoop and a peanut pile (``seed`` overrides ``config.seed``)."""
        cfg = common.merge_config(DEFAULT_CONFIG, config)
        seed = int(cfg["seed"] if seed is None else seed)
        return self.assemble(cfg, self.sample(cfg, seed), seed)

    @world_only
    def sample(self, cfg: dict, seed: int) -> dict:
        """The instance's random draw: ``bag_size`` {length, width} [m], ``scoop_params``, ``rigid``,
        ``rigid_regions``, ``cloth`` (a user ClothMesh or None), ``bag_pose (7,)``, ``pile_center (2,)``
        (bag frame), ``peanuts (L, 3)`` [m] world, ``scoop_start_x`` [m] (bag frame), ``scoop_pose (7,)``."""
        rng = np.random.default_rng(seed)
        size = common.sample_ranges(rng, cfg["bag_ranges"], ["length", "width"])
        sp = scoop_scene.sample_scoop_params(rng, cfg["scoop_ranges"])
        count = int(rng.integers(cfg["peanut_count"][0], cfg["peanut_count"][1] + 1))
        reference = scoop_scene.make_scoop(sp, seed=seed)
        user_rigid, user_cloth = common.user_meshes(cfg, seed, reference)
        rigid = user_rigid or reference
        rigid_regions = (
            common.generic_rigid_regions(rigid.surface_points)
            if user_rigid
            else scoop_scene.scoop_regions(sp, rigid.surface_points)
        )
        yaw = np.deg2rad(rng.uniform(*cfg["bag_yaw_range_deg"]))
        offset = rng.uniform(-1.0, 1.0, 2) * cfg["bag_offset_range"]
        bag_pose = common.pose([offset[0] - 0.45, offset[1], 0.0], common.yaw_quat(yaw))
        pile_local = np.array([size["length"] + cfg["pile_gap"], rng.uniform(-1, 1) * cfg["pile_offset_range"]])
        pile_local_pts = scoop_scene.peanut_pile(rng, count, tuple(pile_local), cfg["peanut_radius"])
        pile_extent = float(np.max(np.abs(pile_local_pts[:, 0] - pile_local[0]))) + cfg["peanut_radius"]
        # Scoop: lip towards the bag (scoop +x = bag -x), floor on the table, beyond the pile.
        start_x = pile_local[0] + pile_extent + cfg["scoop_start_gap"] + sp.length
        floor_z = scoop_scene.PLATE_THICKNESS + 1e-3
        scoop_local = common.pose([start_x, pile_local[1], floor_z], common.yaw_quat(np.pi))
        return {
            "bag_size": size, "scoop_params": sp, "rigid": rigid, "rigid_regions": rigid_regions, "cloth": user_cloth,
            "bag_pose": bag_pose, "pile_center": pile_local, "peanuts": transform_points_np(bag_pose, pile_local_pts),
            "scoop_start_x": start_x, "scoop_pose": common.compose(bag_pose, scoop_local),
        }  # fmt: skip

    def assemble(self, cfg: dict, draw: dict, seed: int) -> TaskInstance:
        """The instance of ``draw`` (see :meth:`sample`) at the physics of ``cfg``."""
        phys = cfg["physics"]
        size, sp = draw["bag_size"], draw["scoop_params"]
        cells_x = max(4, int(round(size["length"] / cfg["cell_size"])))
        cells_y = max(4, int(round(size["width"] / cfg["cell_size"])))
        mesh = draw.get("cloth") or make_pocket(size["length"], size["width"], cells_x, cells_y, skeleton_shape=(5, 4))
        common.require_regions(self.name, mesh, ["opening_top", "top", "bottom"])
        bag_pose = np.asarray(draw["bag_pose"], np.float64)
        rest = mesh.vertices + np.array([0.0, 0.0, phys["particle_radius"] + 1e-4])
        vertices = transform_points_np(bag_pose, rest)
        grasp = _opening_grasp(mesh.regions, mesh.template, cfg["grasp_count"])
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
            loose_particles=np.asarray(draw["peanuts"], np.float64).reshape(-1, 3),
            loose_radius=cfg["peanut_radius"],
            loose_mass=cfg["peanut_mass"],
        )
        regions = dict(mesh.regions)
        bottom = mesh.regions["bottom"]
        regions["frame_anchor"] = bottom[mesh.template[bottom, 0] < FRAME_ANCHOR_U].astype(np.int32)
        return TaskInstance(
            name=self.name,
            seed=seed,
            params={
                "bag": size,
                "scoop": sp.__dict__,
                "peanut_count": int(scene.loose_particles.shape[0]),
                "bag_pose": bag_pose.tolist(),
            },  # fmt: skip
            scene=scene,
            deformable_skeleton=mesh.skeleton,
            deformable_template=mesh.template,
            regions=regions,
            rigid_initial_pose=np.asarray(draw["scoop_pose"], np.float32),
            stages=common.load_stages(self.name),
            extras={
                "config": cfg,
                "bag_size": size,
                "scoop_params": sp,
                "bag_pose": bag_pose,
                "rest_local": rest,
                "rigid_regions": draw["rigid_regions"],
                "pile_center": np.asarray(draw["pile_center"], np.float64),
                "scoop_start_x": float(draw["scoop_start_x"]),
            },
        )

    # ------------------------------------------------------------------ agent
    def agent_model(self, config: dict | None, percept, tool_cloud: np.ndarray, tool_pose: np.ndarray) -> TaskInstance:
        """The agent's bag, scoop and peanuts: a pocket of the observed footprint (heading prior: the
        opening faces +x) registered to the deformable cloud, a scoop of the observed tool's size, and
        one peanut per sphere found in the loose cloud (:func:`smdjax.perception.sphere_centres`)."""
        cfg = common.merge_config(DEFAULT_CONFIG, {k: v for k, v in (config or {}).items() if k in _AGENT_KEYS})
        cloud = percept.clouds["deformable"]
        box = perception.planar_box(cloud, prior_yaw=0.0)
        bag_pose = box.back_pose()
        peanuts = perception.sphere_centres(percept.clouds["loose"], cfg["peanut_radius"])
        if peanuts.shape[0] == 0:
            raise perception.PerceptionError("peanuts: no peanut found in the loose cloud")
        local = transform_points_np(common.inverse(bag_pose), peanuts)
        sp = fit_scoop_params(tool_cloud)
        rigid = scoop_scene.make_scoop(sp)
        scoop_local = transform_points_np(common.inverse(bag_pose), np.asarray(tool_pose, np.float64)[None, :3])[0]
        draw = {
            "bag_size": {"length": float(box.extent[0]), "width": float(box.extent[1])}, "scoop_params": sp,
            "rigid": rigid, "rigid_regions": scoop_scene.scoop_regions(sp, rigid.surface_points), "cloth": None,
            "bag_pose": bag_pose, "pile_center": local[:, :2].mean(axis=0), "peanuts": peanuts,
            "scoop_start_x": float(scoop_local[0]), "scoop_pose": np.asarray(tool_pose, np.float64),
        }  # fmt: skip
        return perception.with_registered_cloth(self.assemble(cfg, draw, seed=-1), cloud)

    # ------------------------------------------------------------ trajectories
    def lift_offset(self, model: TaskInstance, height: float) -> np.ndarray:
        """The lift moves the held edge up by ``height`` [m] and ``config.lift_pull`` towards the closed
        end (the demonstration's lift)."""
        return self._lift(model, height)

    def grasp_particles(self, model: TaskInstance, keypoint_particle: int, count: int) -> np.ndarray:
        """The ``grasp_count`` top-edge particles at the middle of the model's opening (the demonstration's hold)."""
        return _opening_grasp(model.regions, model.deformable_template, model.extras["config"]["grasp_count"])

    def _lift(self, instance: TaskInstance, height: float) -> np.ndarray:
        """World offset ``(3,)`` [m] of robot A's held particles: ``height`` up and ``config.lift_pull``
        towards the bag's closed end (bag -x)."""
        pull = instance.extras["config"]["lift_pull"]
        return common.quat_rotate_np(instance.extras["bag_pose"][3:], np.array([-pull, 0.0, height]))

    def _start_x(self, instance) -> float:
        return float(instance.extras["scoop_start_x"])

    def _local(self, instance, x, y, z, pitch_deg) -> np.ndarray:
        """Scoop pose in the bag frame: lip towards -x (yaw pi), ``pitch_deg`` > 0 tips the lip down."""
        q = quat_mul(common.yaw_quat(np.pi), quat_about([0.0, 1.0, 0.0], np.deg2rad(pitch_deg)))
        return common.compose(instance.extras["bag_pose"], common.pose([x, y, z], q))

    def _scoop_waypoints(self, instance: TaskInstance) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Poses ``(7,)`` of the scoop: ready (lip before the pile), swept (through it), tilted back."""
        cfg = instance.extras["config"]
        pile_x, pile_y = instance.extras["pile_center"]
        floor_z = scoop_scene.PLATE_THICKNESS + 1e-3
        # Body origin = back wall foot; lip at origin + length along body +x (= bag -x).
        # The floor's top surface slides along the table (the kinematic scoop may dip below it), so
        # the lip passes under the peanuts instead of pushing them.
        sweep_z = cfg["sweep_floor_height"]
        ready = self._local(instance, self._start_x(instance), pile_y, sweep_z, 0.0)
        swept = self._local(instance, pile_x - cfg["sweep_past"], pile_y, sweep_z, 0.0)
        tilted = self._local(instance, pile_x - cfg["sweep_past"], pile_y, floor_z + 0.03, -cfg["tilt_back_deg"])
        return ready, swept, tilted

    def _pour_origin(self, instance: TaskInstance) -> tuple[float, float]:
        """Bag-frame ``(x, z)`` [m] of the scoop's body origin while pouring: the lip (body x =
        length) ``pour_depth`` inside the opening and ``pour_height`` up at the pouring tilt."""
        cfg, sp, size = instance.extras["config"], instance.extras["scoop_params"], instance.extras["bag_size"]
        tilt = np.deg2rad(cfg["pour_tilt_deg"])
        x = size["length"] - cfg["pour_depth"] + sp.length * np.cos(tilt)
        return x, cfg["pour_height"] + sp.length * np.sin(tilt)

    def carry_pose(self, instance: TaskInstance) -> np.ndarray:
        """Where the demonstration carries the scoop to (tilted back, lip up, over the opening), from
        where it tips the scoop forward to pour."""
        x, z = self._pour_origin(instance)
        return self._local(instance, x, 0.0, z, -instance.extras["config"]["tilt_back_deg"])

    def demo_trajectory(self, instance: TaskInstance) -> tuple[np.ndarray, np.ndarray]:
        """Scripted ``(rigid_poses (F + 1, 7), grasp_targets (F + 1, G, 4))``."""
        cfg = instance.extras["config"]
        fr = cfg["frames"]
        start = np.asarray(instance.rigid_initial_pose, np.float64)
        ready, swept, tilted = self._scoop_waypoints(instance)
        # Pour: the lip (body x = length) at pour_depth inside the opening and pour_height up.
        origin_x, origin_z = self._pour_origin(instance)
        carry = self.carry_pose(instance)
        pour = self._local(instance, origin_x, 0.0, origin_z, cfg["pour_tilt_deg"])
        poses = common.pose_path(
            [start, ready, swept, tilted, carry, pour, pour],
            [fr["ready"], fr["sweep"], fr["tilt"], fr["carry"], fr["pour"], fr["settle"]],
        )
        rest = instance.scene.cloth.vertices[instance.scene.grasp_indices]
        lift = self._lift(instance, cfg["lift_height"])
        wait = fr["ready"] + fr["sweep"] + fr["tilt"]
        targets = common.grasp_schedule(
            rest,
            [(0, np.zeros(3), 0.0), (wait, np.zeros(3), 0.0), (fr["carry"], lift, 1.0),
             (fr["pour"] + fr["settle"], lift, 1.0)],
        )  # fmt: skip
        assert poses.shape[0] == targets.shape[0], (poses.shape, targets.shape)
        return poses.astype(np.float32), targets

    def rigid_primitive(
        self, instance: TaskInstance, operation: str, start_pose: np.ndarray, params: dict | None = None
    ) -> np.ndarray:
        """Scripted tool motion of an auxiliary stage, ``(F + 1, 7)``: ``"scoop"`` sweeps the scoop from
        ``start_pose`` through the pile and tips it back (the demonstration's first three segments);
        ``"pour"`` tips it forward by ``params["angle_deg"]`` (default: from the carrying tilt to the
        pouring tilt) about its body y axis through the back wall's foot, over ``frames.pour``
        frames, and holds it for ``frames.settle`` frames (the demonstration's last two segments)."""
        cfg = instance.extras["config"]
        fr = cfg["frames"]
        if operation == "carry":
            start = np.asarray(start_pose, np.float64)
            return common.pose_path([start, self.carry_pose(instance)], [fr["carry"]]).astype(np.float32)
        if operation == "pour":
            angle = float((params or {}).get("angle_deg", cfg["tilt_back_deg"] + cfg["pour_tilt_deg"]))
            start = np.asarray(start_pose, np.float64)
            tipped = common.compose(start, common.pose([0.0, 0.0, 0.0], quat_about([0.0, 1.0, 0.0], np.deg2rad(angle))))
            return common.pose_path([start, tipped, tipped], [fr["pour"], fr["settle"]]).astype(np.float32)
        if operation != "scoop":
            raise ValueError(f"peanuts: no rigid primitive {operation!r} (known: 'scoop', 'carry', 'pour')")
        ready, swept, tilted = self._scoop_waypoints(instance)
        start = np.asarray(start_pose, np.float64)
        return common.pose_path([start, ready, swept, tilted], [fr["ready"], fr["sweep"], fr["tilt"]]).astype(
            np.float32
        )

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
        """Bag frame ``(7,)``: trimmed rigid fit of the bottom layer (template u <
        :data:`FRAME_ANCHOR_U`) to its rest shape; closed end at x = 0, opening at x = length, z up."""
        anchor = instance.regions["frame_anchor"]
        rest = instance.extras["rest_local"]
        return common.fit_frame(rest[anchor], np.asarray(particle_q, np.float64)[anchor]).astype(np.float32)

    @world_only
    def success(
        self, instance: TaskInstance, particle_q: np.ndarray, rigid_pose: np.ndarray | None = None
    ) -> SuccessReport:
        """Every peanut inside the bag (see module doc); a pure function of the final particles."""
        cfg = instance.extras["config"]["success"]
        size = instance.extras["bag_size"]
        tol = cfg["tolerance"]
        n = instance.scene.cloth.num_particles
        q = np.asarray(particle_q, np.float64)
        inv = common.inverse(self.deformable_frame(q[:n], instance).astype(np.float64))
        local = transform_points_np(inv, q)
        cloth_q, peanuts = local[:n], local[n:]
        top_faces, bottom_faces = _layer_faces(instance)
        x, y = peanuts[:, 0], peanuts[:, 1]
        in_outline = (x >= -tol) & (x <= size["length"] + tol) & (np.abs(y) <= 0.5 * size["width"] + tol)
        inside = in_outline & common.between_layers(peanuts, cloth_q, top_faces, bottom_faces, tol)
        count = int(inside.sum())
        total = int(peanuts.shape[0])
        ok = count == total
        return SuccessReport(
            success=bool(ok),
            reason="every peanut inside the bag" if ok else f"{total - count} of {total} peanuts outside the bag",
            metrics={"inside_count": count, "peanut_count": total, "inside_fraction": count / max(total, 1)},
        )
