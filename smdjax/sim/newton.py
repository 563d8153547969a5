"""Newton/Warp backend: differentiable cloth rollouts as a JAX function.

This is the only module of smdjax that touches Warp arrays or ``wp.Tape``. It builds one Newton
``Model`` holding ``B`` independent worlds (``ModelBuilder.replicate``), advances it with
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

import jax
import jax.numpy as jnp
import newton
import numpy as np
import warp as wp

from ..kernels import contacts as contact_kernels
from .base import SceneSpec, SimState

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


def _build_model(scene: SceneSpec, num_worlds: int, device: str) -> newton.Model:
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
    builder = newton.ModelBuilder(gravity=(0.0, 0.0, -scene.gravity))
    builder.replicate(world, num_worlds)
    model = builder.finalize(device=device, requires_grad=True)
    # Uniform particle masses: Newton's area-weighted masses make boundary particles several times
    # lighter, which breaks the stability margin of contact springs (k dt^2 / m) on exactly those
    # particles; the forward pass survives (force clamps) but reverse-mode gradients explode.
    mass = np.full(model.particle_count, cloth.particle_mass, np.float32)
    if scene.loose_particles.shape[0]:
        per_world = scene.num_particles
        loose = (np.arange(model.particle_count) % per_world) >= cloth.num_particles
        mass[loose] = scene.loose_mass
    model.particle_mass.assign(mass)
    model.particle_inv_mass.assign(1.0 / mass)
    # Newton's hash-grid particle contact pairs particles across worlds (identical copies at distance
    # 0 give NaN normals with B > 1) and its defaults explode with gram-scale pieces; scenes with loose
    # pieces use kernels.contacts.world_particle_contact instead (same force law, per world, the scene's
    # contact parameters; like the grid it also keeps cloth particles apart).
    model.particle_grid = None
    return model


class _WarpRollout:
    """Owns the Warp model, the states of every substep, the tape and the captured graphs."""

    def __init__(self, scene: SceneSpec, num_worlds: int, num_frames: int, device: str, capture: bool):
        self.scene = scene
        self.num_worlds = num_worlds
        self.num_frames = num_frames
        self.device = device
        self.lock = threading.Lock()
        with wp.ScopedDevice(device):
            self.model = _build_model(scene, num_worlds, device)
            self.particles_per_world = scene.num_particles
            if self.model.particle_count != num_worlds * self.particles_per_world:
                raise RuntimeError("Newton reordered particles across worlds; the backend relies on blocks")
            self.solver = newton.solvers.SolverSemiImplicit(self.model, enable_tri_contact=False)
            self.control = self.model.control()
            steps = num_frames * scene.substeps
            self.states = [self.model.state(requires_grad=True) for _ in range(steps + 1)]
            f1 = num_frames + 1
            grasps = int(np.asarray(scene.grasp_indices).shape[0])
            self.num_grasps = grasps
            self.poses = wp.zeros(num_worlds * f1, dtype=wp.transform, requires_grad=True)
            self.targets = wp.zeros(max(num_worlds * f1 * grasps, 1), dtype=wp.vec4, requires_grad=True)
            self.grasp_index = wp.array(np.asarray(scene.grasp_indices, np.int32).reshape(-1), dtype=int)
            self.trajectory = wp.zeros(num_worlds * f1 * self.particles_per_world, dtype=wp.vec3, requires_grad=True)
            self.trajectory_seed = wp.zeros_like(self.trajectory)
            self.final_qd_seed = wp.zeros(num_worlds * self.particles_per_world, dtype=wp.vec3)
            rigid = scene.rigid
            capsules = np.asarray(rigid.capsules, np.float32).reshape(-1, contact_kernels.CAPSULE_ROW)
            boxes = np.asarray(rigid.boxes, np.float32).reshape(-1, contact_kernels.BOX_ROW)
            self.num_capsules, self.num_boxes = capsules.shape[0], boxes.shape[0]
            # Warp needs non-empty arrays; the counts say how many rows are real.
            self.capsules = wp.array(capsules if len(capsules) else np.zeros((1, 7), np.float32), dtype=float)
            self.boxes = wp.array(boxes if len(boxes) else np.zeros((1, 10), np.float32), dtype=float)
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
        scene = self.scene
        state_in, state_out = self.states[s], self.states[s + 1]
        state_in.clear_forces()
        n = self.model.particle_count
        contact = (scene.contact_stiffness, scene.contact_damping, scene.friction, scene.friction_stiffness)
        wp.launch(
            contact_kernels.ground_contact,
            dim=n,
            inputs=[
                state_in.particle_q,
                state_in.particle_qd,
                self.model.particle_radius,
                scene.ground_height,
                *contact,
            ],
            outputs=[state_in.particle_f],
        )
        for kernel, prims, count in (
            (contact_kernels.capsule_contact, self.capsules, self.num_capsules),
            (contact_kernels.box_contact, self.boxes, self.num_boxes),
        ):
            if count == 0:
                continue
            wp.launch(
                kernel,
                dim=(n, count),
                inputs=[
                    state_in.particle_q,
                    state_in.particle_qd,
                    self.model.particle_radius,
                    self.poses,
                    prims,
                    self.particles_per_world,
                    self.num_frames + 1,
                    frame,
                    alpha,
                    scene.frame_dt,
                    *contact,
                ],
                outputs=[state_in.particle_f],
            )
        if scene.loose_particles.shape[0]:
            wp.launch(
                contact_kernels.world_particle_contact,
                dim=(n, self.particles_per_world),
                inputs=[
                    state_in.particle_q,
                    state_in.particle_qd,
                    self.model.particle_radius,
                    self.particles_per_world,
                    *contact,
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
                    self.particles_per_world,
                    self.num_frames + 1,
                    frame,
                    alpha,
                    scene.grasp_stiffness,
                    2.0 * np.sqrt(scene.grasp_stiffness * scene.cloth.particle_mass),
                ],
                outputs=[state_in.particle_f],
            )
        self.solver.step(state_in, state_out, self.control, None, scene.substep_dt)

    def _copy_frame(self, frame: int):
        wp.launch(
            contact_kernels.copy_frame,
            dim=self.model.particle_count,
            inputs=[
                self.states[frame * self.scene.substeps].particle_q,
                self.particles_per_world,
                self.num_frames + 1,
                frame,
            ],
            outputs=[self.trajectory],
        )

    def _forward_launches(self):
        substeps = self.scene.substeps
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


@dataclasses.dataclass(frozen=True, eq=False)
class NewtonRollout:
    """Differentiable batched rollout of a scene (see :mod:`smdjax.sim.base` for shapes).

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
        b, p, f1 = self.num_worlds, self.scene.num_particles, self.num_frames + 1
        g = self._sim.num_grasps
        expected = {
            "particle_q": (state.particle_q.shape, (b, p, 3)),
            "particle_qd": (state.particle_qd.shape, (b, p, 3)),
            "rigid_poses": (rigid_poses.shape, (b, f1, 7)),
            "grasp_targets": (grasp_targets.shape, (b, f1, g, 4)),
        }
        for name, (got, want) in expected.items():
            if tuple(got) != want:
                raise ValueError(f"{name} has shape {tuple(got)}, expected {want}")
        trajectory, final_qd = self._fn(
            state.particle_q.astype(jnp.float32),
            state.particle_qd.astype(jnp.float32),
            rigid_poses.astype(jnp.float32),
            grasp_targets.astype(jnp.float32),
        )
        return SimState(trajectory[:, -1], final_qd), trajectory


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
    """

    device: str | None = None
    graph_capture: bool = True
    name: str = "newton"

    def make_rollout(self, scene: SceneSpec, num_worlds: int, num_frames: int) -> NewtonRollout:
        return _cached_rollout(scene, num_worlds, num_frames, self.device or _device_for_jax(), self.graph_capture)

    def native(self, scene: SceneSpec, num_worlds: int, num_frames: int) -> _WarpRollout:
        """The underlying Warp simulation (benchmarks compare against it); not for general use."""
        return _WarpRollout(scene, num_worlds, num_frames, self.device or _device_for_jax(), self.graph_capture)


@functools.lru_cache(maxsize=16)
def _cached_rollout(scene, num_worlds, num_frames, device, capture) -> NewtonRollout:
    # Scenes hash by identity (eq=False), so each scene object compiles once per shape.
    wp.init()
    sim = _WarpRollout(scene, num_worlds, num_frames, device, capture)
    return NewtonRollout(scene, num_worlds, num_frames, sim, _make_jax_function(sim))


def make_backend(**options) -> NewtonBackend:
    return NewtonBackend(**options)
