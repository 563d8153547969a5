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

import numpy as np

from ..scenes import scoop as scoop_scene
from ..scenes.cloth import make_pocket
from ..scenes.primitives import quat_about, quat_mul, transform_points_np
from ..sim.base import ClothSpec, SceneSpec
from . import common, register
from .base import Demonstration, SuccessReport, TaskInstance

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
    "pour_depth": 0.06,  # lip inside the opening while pouring [m] (0.08: seed 0 ok, less robust; docs/results.md)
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


def _opening_grasp(mesh, count: int) -> np.ndarray:
    """Indices ``(count,)`` of the opening's top-edge particles robot A holds in the demonstration:
    ``count`` consecutive ones at the middle of the edge."""
    opening = np.asarray(mesh.regions["opening_top"])
    count = int(count)
    if not 1 <= count <= len(opening):
        raise ValueError(f"peanuts: grasp_count must be in [1, {len(opening)}] (the opening's top edge), got {count}")
    # order along the edge by template v (0..1 across the width)
    ordered = opening[np.argsort(mesh.template[opening, 1], kind="stable")]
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


@register("peanuts")
class PeanutsTask:
    name = "peanuts"

    def default_config(self) -> dict:
        return common.merge_config(DEFAULT_CONFIG, None)

    # ------------------------------------------------------------------ scene
    def build(self, config: dict | None, seed: int | None = None) -> TaskInstance:
        """Sample a bag, a scoop and a peanut pile (``seed`` overrides ``config.seed``)."""
        cfg = common.merge_config(DEFAULT_CONFIG, config)
        seed = int(cfg["seed"] if seed is None else seed)
        rng = np.random.default_rng(seed)
        phys = cfg["physics"]
        size = common.sample_ranges(rng, cfg["bag_ranges"], ["length", "width"])
        sp = scoop_scene.sample_scoop_params(rng, cfg["scoop_ranges"])
        count = int(rng.integers(cfg["peanut_count"][0], cfg["peanut_count"][1] + 1))
        user_rigid, user_cloth = common.user_meshes(cfg, seed)
        cells_x = max(4, int(round(size["length"] / cfg["cell_size"])))
        cells_y = max(4, int(round(size["width"] / cfg["cell_size"])))
        mesh = user_cloth or make_pocket(size["length"], size["width"], cells_x, cells_y, skeleton_shape=(5, 4))
        rigid = user_rigid or scoop_scene.make_scoop(sp, seed=seed)
        rigid_regions = (
            common.generic_rigid_regions(rigid.surface_points)
            if user_rigid
            else scoop_scene.scoop_regions(sp, rigid.surface_points)
        )
        common.require_regions(self.name, mesh, ["opening_top", "top", "bottom"])

        yaw = np.deg2rad(rng.uniform(*cfg["bag_yaw_range_deg"]))
        offset = rng.uniform(-1.0, 1.0, 2) * cfg["bag_offset_range"]
        bag_pose = common.pose([offset[0] - 0.45, offset[1], 0.0], common.yaw_quat(yaw))
        rest = mesh.vertices + np.array([0.0, 0.0, phys["particle_radius"] + 1e-4])
        vertices = transform_points_np(bag_pose, rest)

        pile_local = np.array([size["length"] + cfg["pile_gap"], rng.uniform(-1, 1) * cfg["pile_offset_range"]])
        pile_local_pts = scoop_scene.peanut_pile(rng, count, tuple(pile_local), cfg["peanut_radius"])
        pile = transform_points_np(bag_pose, pile_local_pts)
        pile_extent = float(np.max(np.abs(pile_local_pts[:, 0] - pile_local[0]))) + cfg["peanut_radius"]

        grasp = _opening_grasp(mesh, cfg["grasp_count"])

        cloth = ClothSpec(
            vertices=vertices,
            faces=mesh.faces,
            particle_mass=phys["particle_mass"],
            particle_radius=phys["particle_radius"],
            stretch_stiffness=phys["stretch_stiffness"],
        )
        scene = SceneSpec(
            cloth=cloth,
            rigid=rigid,
            grasp_indices=grasp,
            frame_dt=phys["frame_dt"],
            substeps=int(phys["substeps"]),
            contact_stiffness=phys["contact_stiffness"],
            contact_damping=phys["contact_damping"],
            friction=phys["friction"],
            loose_particles=pile,
            loose_radius=cfg["peanut_radius"],
            loose_mass=cfg["peanut_mass"],
        )
        regions = dict(mesh.regions)
        bottom = mesh.regions["bottom"]
        regions["frame_anchor"] = bottom[mesh.template[bottom, 0] < FRAME_ANCHOR_U].astype(np.int32)
        # Scoop: lip towards the bag (scoop +x = bag -x), floor on the table, beyond the pile.
        start_x = pile_local[0] + pile_extent + cfg["scoop_start_gap"] + sp.length
        extras_start_x = start_x
        floor_z = scoop_scene.PLATE_THICKNESS + 1e-3
        scoop_local = common.pose([start_x, pile_local[1], floor_z], common.yaw_quat(np.pi))
        scoop_initial = common.compose(bag_pose, scoop_local)
        return TaskInstance(
            name=self.name,
            seed=seed,
            params={"bag": size, "scoop": sp.__dict__, "peanut_count": count, "bag_pose": bag_pose.tolist()},
            scene=scene,
            deformable_skeleton=mesh.skeleton,
            deformable_template=mesh.template,
            regions=regions,
            rigid_initial_pose=scoop_initial.astype(np.float32),
            stages=common.load_stages(self.name),
            extras={
                "config": cfg,
                "bag_size": size,
                "scoop_params": sp,
                "bag_pose": bag_pose,
                "rest_local": rest,
                "rigid_regions": rigid_regions,
                "pile_center": pile_local,
                "scoop_start_x": extras_start_x,
            },
        )

    # ------------------------------------------------------------ trajectories
    def lift_targets(self, instance: TaskInstance, num_frames: int, height: float | None = None) -> np.ndarray:
        """Robot A's grasp targets ``(num_frames + 1, G, 4)``: lift by ``height`` [m] (default
        ``config.lift_height``) and ``config.lift_pull`` [m] towards the closed end (0: straight up),
        smoothly, held throughout, as in the demonstration; used by the pipeline's auxiliary lift stages."""
        cfg = instance.extras["config"]
        height = cfg["lift_height"] if height is None else height
        return common.lift_targets(instance, num_frames, height, cfg["lift_pull"], instance.extras["bag_pose"][3:])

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
