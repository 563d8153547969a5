"""Newton/Warp backend: differentiable cloth rollouts as a JAX function.

This is the only module of smdjax that touches Warp arrays or ``wp.Tape`` (besides the depth camera of
:mod:`smdjax.sim.newton_camera`). It builds one Newton ``Model`` holding ``B`` independent worlds:
``B`` copies of one scene (:meth:`NewtonBackend.make_rollout`, ``ModelBuilder.replicate``) or ``B``
different scenes (:meth:`NewtonBackend.make_batched_rollout`, one ``add_world`` each, every world padded
with inert particles to the largest one, per-world physics in the contact kernels' tables). It advances it with
``SolverSemiImplicit`` (FEM triangles, bending edges, seam springs), adds particle contacts with the
kinematic rigid body and the table and robot A's grasp springs from :mod:`smdjax.kernels.contacts`,
records everything on a ``wp.Tape`` and (by default) captures the forward and the backward pass as
Warp graphs, on CPU as well as CUDA.

The rollout is exposed as a JAX function with ``jax.custom_vjp`` over two ``wp.jax_callable``s
(forward; backward), so ``jax.jit(jax.grad(loss))`` differentiates through the simulation.
The backward callable checks that the tape holds the forward pass of the same inputs and re-runs
the forward pass if it does not (for example when several rollouts are differentiated in one
jitted function), so gradients are never taken against a stale trajectory.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import newton
import numpy as np
import warp as wp

from ..kernels import contacts as contact_kernels
from .base import GRASP_DAMPING_RATIO, BatchLayout, SceneSpec, SimState
from .health import check_integration_stability

# Seam springs are much stiffer than the cloth so stitched layers stay together.
_SEAM_STIFFNESS_FACTOR = 4.0


def _device_for_jax() -> str:
    """The Warp device matching JAX's default backend ("cuda:0" on GPU, else "cpu")."""
    try:
        platform = jax.devices()[0].platform
    except RuntimeError:  # pragma: no cover - no JAX devices at all
        platform = "cpu"
    if platform == "gpu" and wp.is_cuda_available():
        return "cuda:0"
    return "cpu"


def _world_builder(scene: SceneSpec, num_particles: int) -> newton.ModelBuilder:
    """One world: the scene's cloth, seams and loose particles, padded to ``num_particles`` particles
    by inactive zero-mass, zero-radius particles (Newton keeps them in place; every contact skips them)."""
    cloth = scene.cloth
    world = newton.ModelBuilder(gravity=(0.0, 0.0, -scene.gravity))
    vertices = np.asarray(cloth.vertices, np.float32)
    faces = np.asarray(cloth.faces, np.int32)
    tri = vertices[faces]
    total_area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    if not np.isfinite(total_area) or total_area <= 0.0:
        raise ValueError("cloth mesh has zero total area: check its vertices and faces")
    # Newton spreads area density over vertices; choose it so the mean particle mass is as requested.
    density = cloth.particle_mass * cloth.num_particles / total_area
    world.add_cloth_mesh(
        pos=wp.vec3(0.0, 0.0, 0.0),
        rot=wp.quat_identity(),
        scale=1.0,
        vel=wp.vec3(0.0, 0.0, 0.0),
        vertices=[wp.vec3(*v) for v in vertices],
        indices=faces.reshape(-1).tolist(),
        density=float(density),
        tri_ke=cloth.stretch_stiffness,
        tri_ka=cloth.stretch_stiffness,
        tri_kd=cloth.stretch_damping,
        tri_drag=0.0,
        tri_lift=0.0,
        edge_ke=cloth.bend_stiffness,
        edge_kd=cloth.bend_damping,
        particle_radius=cloth.particle_radius,
    )
    for i, j in np.asarray(cloth.seams, np.int64).reshape(-1, 2):
        world.add_spring(
            int(i),
            int(j),
            cloth.stretch_stiffness * _SEAM_STIFFNESS_FACTOR,
            cloth.stretch_damping,
            0.0,
        )
    for p in np.asarray(scene.loose_particles, np.float32).reshape(-1, 3):
        world.add_particle(wp.vec3(*p), wp.vec3(0.0, 0.0, 0.0), scene.loose_mass, scene.loose_radius)
    for _ in range(num_particles - scene.num_particles):
        world.add_particle(wp.vec3(0.0, 0.0, 0.0), wp.vec3(0.0, 0.0, 0.0), 0.0, 0.0, flags=0)
    return world


def _particle_masses(layout: BatchLayout) -> np.ndarray:
    """``(B * P,)`` [kg]: each world's uniform cloth mass, its loose mass, 0 for padding."""
    mass = np.zeros((layout.num_worlds, layout.max_particles), np.float32)
    for b, scene in enumerate(layout.scenes):
        n_cloth = scene.cloth.num_particles
        mass[b, :n_cloth] = scene.cloth.particle_mass
        mass[b, n_cloth : scene.num_particles] = scene.loose_mass
    return mass.reshape(-1)


def _build_model(layout: BatchLayout, device: str) -> newton.Model:
    scenes = layout.scenes
    builder = newton.ModelBuilder(gravity=(0.0, 0.0, -scenes[0].gravity))
    if layout.homogeneous:
        builder.replicate(_world_builder(scenes[0], layout.max_particles), layout.num_worlds)
    else:
        worlds: dict[int, newton.ModelBuilder] = {}  # one builder per distinct scene object
        for scene in scenes:
            if id(scene) not in worlds:
                worlds[id(scene)] = _world_builder(scene, layout.max_particles)
            builder.add_world(worlds[id(scene)])  # a world's own gravity comes with it
    model = builder.finalize(device=device, requires_grad=True)
    # Uniform particle masses: Newton's area-weighted masses make boundary particles several times
    # lighter, which breaks the stability margin of contact springs (k dt^2 / m) on exactly those
    # particles; the forward pass survives (force clamps) but reverse-mode gradients explode.
    mass = _particle_masses(layout)
    model.particle_mass.assign(mass)
    model.particle_inv_mass.assign(np.divide(1.0, mass, out=np.zeros_like(mass), where=mass > 0))
    # Newton's hash-grid particle contact pairs particles across worlds (identical copies at distance
    # 0 give NaN normals with B > 1) and its defaults explode with gram-scale pieces; scenes with loose
    # pieces use kernels.contacts.world_particle_contact instead (same force law, per world, the scene's
    # contact parameters; like the grid it also keeps cloth particles apart).
    model.particle_grid = None
    return model


@dataclasses.dataclass(frozen=True)
class _WorldTables:
    """Per-world parameters of the contact kernels, as numpy arrays (``B`` worlds).

    contact ``(B, 4)`` ``(ke [N/m], kd [N s/m], mu, kf [N s/m])``; ground_height ``(B,)`` [m];
    grasp_gains ``(B, 2)`` ``(ke [N/m], kd [N s/m])``; grasp_index ``(B * G,)`` particle of each grasp
    row, -1 for padding; capsules ``(B * C, 7)`` and boxes ``(B * K, 10)`` body-frame primitives with
    their counts ``(B,)``; pair_contact ``(B * P,)`` 1 for particles in particle-particle contact.
    """

    contact: np.ndarray
    ground_height: np.ndarray
    grasp_gains: np.ndarray
    grasp_index: np.ndarray
    capsules: np.ndarray
    capsule_count: np.ndarray
    boxes: np.ndarray
    box_count: np.ndarray
    pair_contact: np.ndarray

    @staticmethod
    def from_layout(layout: BatchLayout) -> _WorldTables:
        scenes = layout.scenes
        contact = np.array(
            [[s.contact_stiffness, s.contact_damping, s.friction, s.friction_stiffness] for s in scenes], np.float32
        )
        gains = np.array(
            [
                [s.grasp_stiffness, GRASP_DAMPING_RATIO * 2.0 * np.sqrt(s.grasp_stiffness * s.cloth.particle_mass)]
                for s in scenes
            ],
            np.float32,
        )
        grasp_index = np.full((layout.num_worlds, layout.max_grasps), -1, np.int32)
        pair_contact = np.zeros((layout.num_worlds, layout.max_particles), np.int32)
        for b, s in enumerate(scenes):
            g = np.asarray(s.grasp_indices, np.int32).reshape(-1)
            if g.size and (g.min() < 0 or g.max() >= s.num_particles):
                raise ValueError(f"scene {b}: grasp_indices must lie in [0, {s.num_particles}), got {g.tolist()}")
            grasp_index[b, : g.size] = g
            if s.loose_particles.shape[0]:
                pair_contact[b, : s.num_particles] = 1
        capsules, capsule_count = _stack_primitives([s.rigid.capsules for s in scenes], contact_kernels.CAPSULE_ROW)
        boxes, box_count = _stack_primitives([s.rigid.box_rows() for s in scenes], contact_kernels.BOX_ROW)
        return _WorldTables(
            contact=contact,
            ground_height=np.array([s.ground_height for s in scenes], np.float32),
            grasp_gains=gains,
            grasp_index=grasp_index.reshape(-1),
            capsules=capsules,
            capsule_count=capsule_count,
            boxes=boxes,
            box_count=box_count,
            pair_contact=pair_contact.reshape(-1),
        )


def _stack_primitives(per_world: list[np.ndarray], row: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows of every world padded to the largest count: ``((B * max(count, 1), row), counts (B,))``."""
    rows = [np.asarray(a, np.float32).reshape(-1, row) for a in per_world]
    counts = np.array([r.shape[0] for r in rows], np.int32)
    width = max(int(counts.max()), 1)  # Warp needs non-empty arrays; the counts say which rows are real
    out = np.zeros((len(rows), width, row), np.float32)
    for b, r in enumerate(rows):
        out[b, : r.shape[0]] = r
    return out.reshape(-1, row), counts


class _WarpRollout:
    """Owns the Warp model, the states of every substep, the tape and the captured graphs."""

    def __init__(self, layout: BatchLayout, num_frames: int, device: str, capture: bool):
        self.layout = layout
        self.num_worlds = layout.num_worlds
        self.num_frames = num_frames
        self.substeps = layout.scenes[0].substeps
        self.frame_dt = layout.scenes[0].frame_dt
        self.device = device
        self.lock = threading.Lock()
        with wp.ScopedDevice(device):
            self.model = _build_model(layout, device)
            self.particles_per_world = layout.max_particles
            if self.model.particle_count != self.num_worlds * self.particles_per_world:
                raise RuntimeError("Newton reordered particles across worlds; the backend relies on blocks")
            self.solver = newton.solvers.SolverSemiImplicit(self.model, enable_tri_contact=False)
            self.control = self.model.control()
            steps = num_frames * self.substeps
            self.states = [self.model.state(requires_grad=True) for _ in range(steps + 1)]
            f1 = num_frames + 1
            self.num_grasps = layout.max_grasps
            self.poses = wp.zeros(self.num_worlds * f1, dtype=wp.transform, requires_grad=True)
            self.targets = wp.zeros(max(self.num_worlds * f1 * self.num_grasps, 1), dtype=wp.vec4, requires_grad=True)
            n_frames_total = self.num_worlds * f1 * self.particles_per_world
            self.trajectory = wp.zeros(n_frames_total, dtype=wp.vec3, requires_grad=True)
            self.trajectory_seed = wp.zeros_like(self.trajectory)
            self.final_qd_seed = wp.zeros(self.num_worlds * self.particles_per_world, dtype=wp.vec3)
            tables = _WorldTables.from_layout(layout)
            self.contact = wp.array(tables.contact, dtype=wp.vec4)
            self.ground_height = wp.array(tables.ground_height, dtype=float)
            self.grasp_gains = wp.array(tables.grasp_gains, dtype=wp.vec2)
            self.grasp_index = wp.array(tables.grasp_index if tables.grasp_index.size else np.full(1, -1), dtype=int)
            self.capsules = wp.array(tables.capsules, dtype=float)
            self.capsule_count = wp.array(tables.capsule_count, dtype=int)
            self.boxes = wp.array(tables.boxes, dtype=float)
            self.box_count = wp.array(tables.box_count, dtype=int)
            self.max_capsules = int(tables.capsule_count.max())
            self.max_boxes = int(tables.box_count.max())
            self.pair_contact = wp.array(tables.pair_contact, dtype=int)
            self.any_pair_contact = bool(tables.pair_contact.any())
            self.tape = wp.Tape()
            self.capture = capture
            self.forward_graph = None
            self.backward_graph = None
            self.last_inputs: tuple[np.ndarray, ...] | None = None
            with self.tape:
                self._forward_launches()
            if capture:
                self._backward_launches()  # one eager pass so the tape knows every gradient array
                with wp.ScopedCapture(device=device) as cap:
                    self._forward_launches()
                self.forward_graph = cap.graph
                with wp.ScopedCapture(device=device) as cap:
                    self._backward_launches()
                self.backward_graph = cap.graph

    # -- launches (recorded once on the tape, then replayed through graphs) ------------------
    def _substep(self, s: int, frame: int, alpha: float):
        state_in, state_out = self.states[s], self.states[s + 1]
        state_in.clear_forces()
        n = self.model.particle_count
        ppw = self.particles_per_world
        wp.launch(
            contact_kernels.ground_contact,
            dim=n,
            inputs=[
                state_in.particle_q,
                state_in.particle_qd,
                self.model.particle_radius,
                ppw,
                self.ground_height,
                self.contact,
            ],
            outputs=[state_in.particle_f],
        )
        for kernel, prims, counts, width in (
            (contact_kernels.capsule_contact, self.capsules, self.capsule_count, self.max_capsules),
            (contact_kernels.box_contact, self.boxes, self.box_count, self.max_boxes),
        ):
            if width == 0:
                continue
            wp.launch(
                kernel,
                dim=(n, width),
                inputs=[
                    state_in.particle_q,
                    state_in.particle_qd,
                    self.model.particle_radius,
                    self.poses,
                    prims,
                    counts,
                    width,
                    ppw,
                    self.num_frames + 1,
                    frame,
                    alpha,
                    self.frame_dt,
                    self.contact,
                ],
                outputs=[state_in.particle_f],
            )
        if self.any_pair_contact:
            wp.launch(
                contact_kernels.world_particle_contact,
                dim=(n, ppw),
                inputs=[
                    state_in.particle_q,
                    state_in.particle_qd,
                    self.model.particle_radius,
                    self.pair_contact,
                    ppw,
                    self.contact,
                ],
                outputs=[state_in.particle_f],
            )
        if self.num_grasps:
            wp.launch(
                contact_kernels.grasp_springs,
                dim=self.num_worlds * self.num_grasps,
                inputs=[
                    state_in.particle_q,
                    state_in.particle_qd,
                    self.grasp_index,
                    self.targets,
                    self.num_grasps,
                    ppw,
                    self.num_frames + 1,
                    frame,
                    alpha,
                    self.grasp_gains,
                ],
                outputs=[state_in.particle_f],
            )
        self.solver.step(state_in, state_out, self.control, None, self.frame_dt / self.substeps)

    def _copy_frame(self, frame: int):
        wp.launch(
            contact_kernels.copy_frame,
            dim=self.model.particle_count,
            inputs=[
                self.states[frame * self.substeps].particle_q,
                self.particles_per_world,
                self.num_frames + 1,
                frame,
            ],
            outputs=[self.trajectory],
        )

    def _forward_launches(self):
        substeps = self.substeps
        self._copy_frame(0)
        for frame in range(self.num_frames):
            for i in range(substeps):
                self._substep(frame * substeps + i, frame, i / substeps)
            self._copy_frame(frame + 1)

    def _zero_gradients(self):
        # Explicit zeroing: a graph captured before the first backward pass would otherwise miss
        # arrays the tape only learns about during backward, and gradients would accumulate.
        for state in self.states:
            for name in ("particle_q", "particle_qd", "particle_f"):
                arr = getattr(state, name)
                if arr is not None and arr.grad is not None:
                    arr.grad.zero_()
        for arr in (self.poses, self.targets, self.trajectory):
            arr.grad.zero_()
        self.tape.zero()

    def _backward_launches(self):
        self._zero_gradients()
        wp.copy(self.trajectory.grad, self.trajectory_seed)
        wp.copy(self.states[-1].particle_qd.grad, self.final_qd_seed)
        self.tape.backward()

    # -- host entry points (called from the jax_callable callbacks) ------------------------
    def run_forward(self, q0, qd0, poses, targets):
        wp.copy(self.states[0].particle_q, q0)
        wp.copy(self.states[0].particle_qd, qd0)
        wp.copy(self.poses, poses)
        if self.num_grasps:
            wp.copy(self.targets, targets)
        if self.forward_graph is not None:
            wp.capture_launch(self.forward_graph)
        else:
            self._forward_launches()
        self.last_inputs = tuple(a.numpy().copy() for a in (q0, qd0, poses, targets))

    def ensure_forward(self, q0, qd0, poses, targets):
        current = tuple(a.numpy() for a in (q0, qd0, poses, targets))
        if self.last_inputs is None or not all(np.array_equal(a, b) for a, b in zip(current, self.last_inputs)):
            self.run_forward(q0, qd0, poses, targets)

    def run_backward(self, trajectory_grad, final_qd_grad):
        wp.copy(self.trajectory_seed, trajectory_grad)
        wp.copy(self.final_qd_seed, final_qd_grad)
        if self.backward_graph is not None:
            wp.capture_launch(self.backward_graph)
        else:
            self._backward_launches()


def _call_rollout(sim: _WarpRollout, fn, state: SimState, rigid_poses: jax.Array, grasp_targets: jax.Array):
    """Check shapes, run the differentiable rollout: ``(final SimState, trajectory (B, F + 1, P, 3))``."""
    b, p, f1, g = sim.num_worlds, sim.particles_per_world, sim.num_frames + 1, sim.num_grasps
    expected = {
        "particle_q": (state.particle_q.shape, (b, p, 3)),
        "particle_qd": (state.particle_qd.shape, (b, p, 3)),
        "rigid_poses": (rigid_poses.shape, (b, f1, 7)),
        "grasp_targets": (grasp_targets.shape, (b, f1, g, 4)),
    }
    for name, (got, want) in expected.items():
        if tuple(got) != want:
            raise ValueError(f"{name} has shape {tuple(got)}, expected {want}")
    trajectory, final_qd = fn(
        state.particle_q.astype(jnp.float32),
        state.particle_qd.astype(jnp.float32),
        rigid_poses.astype(jnp.float32),
        grasp_targets.astype(jnp.float32),
    )
    return SimState(trajectory[:, -1], final_qd), trajectory


@dataclasses.dataclass(frozen=True, eq=False)
class NewtonRollout:
    """Differentiable batched rollout of ``num_worlds`` copies of a scene (see :mod:`smdjax.sim.base`).

    Call it like a function: ``final_state, trajectory = rollout(state, rigid_poses, grasp_targets)``.
    """

    scene: SceneSpec
    num_worlds: int
    num_frames: int
    _sim: _WarpRollout
    _fn: object

    def initial_state(self) -> SimState:
        q = self.scene.initial_positions()
        q = np.broadcast_to(q, (self.num_worlds,) + q.shape)
        return SimState(jnp.asarray(q), jnp.zeros_like(jnp.asarray(q)))

    def __call__(self, state: SimState, rigid_poses: jax.Array, grasp_targets: jax.Array):
        return _call_rollout(self._sim, self._fn, state, rigid_poses, grasp_targets)


@dataclasses.dataclass(frozen=True, eq=False)
class BatchedNewtonRollout:
    """Differentiable rollout of ``B`` different scenes as the ``B`` worlds of one Newton model.

    Shapes are padded (:class:`smdjax.sim.base.BatchLayout`): ``state`` ``(B, P, 3)`` with
    ``P = layout.max_particles``, ``rigid_poses`` ``(B, F + 1, 7)``, ``grasp_targets``
    ``(B, F + 1, G, 4)`` with ``G = layout.max_grasps``; the trajectory is ``(B, F + 1, P, 3)``.
    Padding particles keep their input position and get zero gradients from every contact; padding
    grasp rows exert no force. World ``b`` gives the same trajectory and gradients as ``scenes[b]``
    rolled out alone (up to float32 summation order on CUDA).
    """

    layout: BatchLayout
    num_frames: int
    _sim: _WarpRollout
    _fn: object

    @property
    def scenes(self) -> tuple[SceneSpec, ...]:
        return self.layout.scenes

    @property
    def num_worlds(self) -> int:
        return self.layout.num_worlds

    @property
    def particle_mask(self) -> np.ndarray:
        """``(B, P)`` bool: real particles."""
        return self.layout.particle_mask

    @property
    def grasp_mask(self) -> np.ndarray:
        """``(B, G)`` bool: real grasp rows."""
        return self.layout.grasp_mask

    def initial_state(self) -> SimState:
        q = jnp.asarray(self.layout.initial_positions())
        return SimState(q, jnp.zeros_like(q))

    def __call__(self, state: SimState, rigid_poses: jax.Array, grasp_targets: jax.Array):
        return _call_rollout(self._sim, self._fn, state, rigid_poses, grasp_targets)


def _make_jax_function(sim: _WarpRollout):
    b, p, f1 = sim.num_worlds, sim.particles_per_world, sim.num_frames + 1
    g = sim.num_grasps
    n_particles = b * p

    def forward_callback(
        q0: wp.array[wp.vec3],
        qd0: wp.array[wp.vec3],
        poses: wp.array[wp.transform],
        targets: wp.array[wp.vec4],
        trajectory: wp.array[wp.vec3],
        final_qd: wp.array[wp.vec3],
    ):
        with sim.lock:
            sim.run_forward(q0, qd0, poses, targets)
            wp.copy(trajectory, sim.trajectory)
            wp.copy(final_qd, sim.states[-1].particle_qd)

    def backward_callback(
        q0: wp.array[wp.vec3],
        qd0: wp.array[wp.vec3],
        poses: wp.array[wp.transform],
        targets: wp.array[wp.vec4],
        trajectory_grad: wp.array[wp.vec3],
        final_qd_grad: wp.array[wp.vec3],
        q0_grad: wp.array[wp.vec3],
        qd0_grad: wp.array[wp.vec3],
        poses_grad: wp.array[wp.transform],
        targets_grad: wp.array[wp.vec4],
    ):
        with sim.lock:
            sim.ensure_forward(q0, qd0, poses, targets)
            sim.run_backward(trajectory_grad, final_qd_grad)
            # Read gradients where the tape hands them over (the inputs of the recorded launches).
            wp.copy(q0_grad, sim.states[0].particle_q.grad)
            wp.copy(qd0_grad, sim.states[0].particle_qd.grad)
            wp.copy(poses_grad, sim.poses.grad)
            if sim.num_grasps:
                wp.copy(targets_grad, sim.targets.grad)
            else:
                targets_grad.zero_()

    forward_call = wp.jax_callable(forward_callback, num_outputs=2)
    backward_call = wp.jax_callable(backward_callback, num_outputs=4)
    n_targets = max(b * f1 * g, 1)

    def flat(q0, qd0, poses, targets):
        q0 = q0.reshape(n_particles, 3)
        qd0 = qd0.reshape(n_particles, 3)
        poses = poses.reshape(b * f1, 7)
        targets = targets.reshape(-1, 4)
        if targets.shape[0] == 0:
            targets = jnp.zeros((1, 4), jnp.float32)
        return q0, qd0, poses, targets

    @jax.custom_vjp
    def rollout(q0, qd0, poses, targets):
        trajectory, final_qd = forward_call(
            *flat(q0, qd0, poses, targets),
            output_dims={"trajectory": b * f1 * p, "final_qd": n_particles},
        )
        return trajectory.reshape(b, f1, p, 3), final_qd.reshape(b, p, 3)

    def rollout_fwd(q0, qd0, poses, targets):
        return rollout(q0, qd0, poses, targets), (q0, qd0, poses, targets)

    def rollout_bwd(residuals, cotangents):
        q0, qd0, poses, targets = residuals
        trajectory_bar, final_qd_bar = cotangents
        q0_bar, qd0_bar, poses_bar, targets_bar = backward_call(
            *flat(q0, qd0, poses, targets),
            trajectory_bar.reshape(-1, 3).astype(jnp.float32),
            final_qd_bar.reshape(-1, 3).astype(jnp.float32),
            output_dims={
                "q0_grad": n_particles,
                "qd0_grad": n_particles,
                "poses_grad": b * f1,
                "targets_grad": n_targets,
            },
        )
        targets_bar = targets_bar[: targets.size // 4].reshape(targets.shape)
        return (
            q0_bar.reshape(q0.shape),
            qd0_bar.reshape(qd0.shape),
            poses_bar.reshape(poses.shape),
            targets_bar,
        )

    rollout.defvjp(rollout_fwd, rollout_bwd)
    return rollout


@dataclasses.dataclass(frozen=True)
class NewtonBackend:
    """Factory of Newton rollouts.

    Attributes:
      device: Warp device ("cpu", "cuda:0"); ``None`` follows JAX's default backend.
      graph_capture: capture forward and backward as Warp graphs (CPU and CUDA).
      check_stability: refuse scenes whose contact and grasp spring-dampers are outside the explicit
        integrator's stability region (:func:`smdjax.sim.health.check_integration_stability`);
        ``False`` only to study unstable settings.
    """

    device: str | None = None
    graph_capture: bool = True
    name: str = "newton"
    check_stability: bool = True

    def make_rollout(self, scene: SceneSpec, num_worlds: int, num_frames: int) -> NewtonRollout:
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        if self.check_stability:
            check_integration_stability(scene, GRASP_DAMPING_RATIO)
        sim, fn = _cached_simulation((scene,) * num_worlds, num_frames, self._device(), self.graph_capture)
        return NewtonRollout(scene, num_worlds, num_frames, sim, fn)

    def make_batched_rollout(self, scenes: Sequence[SceneSpec], num_frames: int) -> BatchedNewtonRollout:
        """One rollout whose world ``b`` simulates ``scenes[b]`` (see :class:`BatchedNewtonRollout`).

        The scenes may differ in everything but ``frame_dt`` and ``substeps``.
        """
        scenes = tuple(scenes)
        sim, fn = _cached_simulation(scenes, num_frames, self._device(), self.graph_capture)  # checks the batch
        if self.check_stability:
            for scene in scenes:
                check_integration_stability(scene, GRASP_DAMPING_RATIO)
        return BatchedNewtonRollout(sim.layout, num_frames, sim, fn)

    def native(self, scene: SceneSpec, num_worlds: int, num_frames: int) -> _WarpRollout:
        """The underlying Warp simulation (benchmarks compare against it); not for general use."""
        return _WarpRollout(BatchLayout((scene,) * num_worlds), num_frames, self._device(), self.graph_capture)

    def _device(self) -> str:
        return self.device or _device_for_jax()


@functools.lru_cache(maxsize=16)
def _cached_simulation(scenes: tuple[SceneSpec, ...], num_frames, device, capture):
    # Scenes hash by identity (eq=False), so each tuple of scene objects compiles once per horizon.
    wp.init()
    sim = _WarpRollout(BatchLayout(scenes), num_frames, device, capture)
    return sim, _make_jax_function(sim)


def make_backend(**options) -> NewtonBackend:
    return NewtonBackend(**options)
