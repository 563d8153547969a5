"""Backend-neutral scene description and the rollout protocol every simulator backend implements.

A *scene* is static data (numpy arrays, floats): one deformable cloth, one kinematic rigid body
held by robot B, a set of cloth particles held by robot A, and physics options. A backend turns
it into a :class:`Rollout`: a pure JAX function

    rollout(state, rigid_poses, grasp_targets) -> (final_state, particle_trajectory)

that is jit-able and differentiable with ``jax.grad`` with respect to ``rigid_poses`` (and the
other array inputs). ``B`` independent worlds run side by side: every array carries a leading
world axis. The Newton backend (:mod:`smdjax.sim.newton`) and the MJX backend
(:mod:`smdjax.sim.mjx`) both implement this; nothing outside them sees simulator objects.

Shapes (``B`` worlds, ``P`` particles, ``F`` frames, ``G`` grasped particles):

* ``SimState.particle_q``, ``SimState.particle_qd``: ``(B, P, 3)`` [m], [m/s].
* ``rigid_poses``: ``(B, F + 1, 7)`` poses of the rigid body at frame boundaries (see
  :mod:`smdjax.geometry` for the pose layout); the backend interpolates inside a frame.
* ``grasp_targets``: ``(B, F + 1, G, 4)``: ``[x, y, z]`` [m] target of each grasped particle and
  a hold weight in ``[0, 1]`` (1 = held by the gripper, 0 = released).
* ``particle_trajectory``: ``(B, F + 1, P, 3)`` [m], the particle positions at frame boundaries
  (index 0 is the input state).

Heterogeneous batches (:class:`BatchLayout`, :class:`BatchedRollout`): ``B`` *different* scenes (meshes,
rigid bodies, grasp sets, physics, initial states) as the ``B`` worlds of one rollout. Arrays are
padded to the largest world: ``P = max_particles``, ``G = max_grasps``; ``particle_mask (B, P)`` and
``grasp_mask (B, G)`` say which entries are real. Padding particles never move and touch nothing;
padding grasp rows hold nothing whatever their weight.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import jax
import numpy as np


class SimulationError(RuntimeError):
    """A rollout blew up (NaN, runaway velocity, particles far outside the scene)."""


#: Damping of robot A's grasp springs as a fraction of critical damping ``2 sqrt(k m)`` (both
#: backends). Below critical because the grasp damper and a contact's damper act on the same particle
#: when the rigid body touches a grasped particle; at 1.0 their sum leaves the stability region of
#: the explicit integrator for the tasks' contact parameters (see smdjax.sim.health.check_integration_stability).
GRASP_DAMPING_RATIO = 0.5


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SimState:
    """Dynamic state of the deformable: ``particle_q``, ``particle_qd`` ``(B, P, 3)`` [m], [m/s]."""

    particle_q: jax.Array
    particle_qd: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class ClothSpec:
    """A triangle-mesh cloth simulated as particles + FEM triangles + bending edges.

    Attributes:
      vertices: ``(P, 3)`` rest and initial positions [m], world frame.
      faces: ``(F, 3)`` int triangle indices.
      particle_mass: mass of each particle [kg].
      particle_radius: contact radius of a particle [m].
      stretch_stiffness: FEM triangle stiffness ``tri_ke`` / ``tri_ka`` [N/m].
      stretch_damping: FEM triangle damping ``tri_kd`` [N s/m].
      bend_stiffness: bending edge stiffness ``edge_ke`` [N m/rad].
      bend_damping: bending damping ``edge_kd``.
      seams: ``(S, 2)`` int pairs of particles joined by stiff springs at their rest distance
        (stitches between layers, padding).
    """

    vertices: np.ndarray
    faces: np.ndarray
    particle_mass: float = 0.002
    particle_radius: float = 0.006
    stretch_stiffness: float = 60.0
    stretch_damping: float = 0.05
    bend_stiffness: float = 1e-3
    bend_damping: float = 1e-4
    seams: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2), np.int32))

    @property
    def num_particles(self) -> int:
        return int(self.vertices.shape[0])


@dataclasses.dataclass(frozen=True, eq=False)
class RigidSpec:
    """A kinematic rigid body: collision primitives and surface samples in the body frame.

    Attributes:
      capsules: ``(C, 7)`` rows ``[ax, ay, az, bx, by, bz, radius]`` [m]: segment end points and
        radius, body frame.
      boxes: ``(K, 10)`` rows ``[cx, cy, cz, qx, qy, qz, qw, hx, hy, hz]``: box centre [m],
        orientation (xyzw) and half extents [m], body frame.
      surface_points: ``(N, 3)`` [m] samples of the surface (keypoints, observation, success).
      mesh_vertices, mesh_faces: a triangle mesh of the body for rendering and depth cameras.
      box_radii: ``(K,)`` [m] rounding radius of each box's four edges along its own x axis (its
        cross-section a rounded rectangle, its ends flat), at most its smaller y / z half extent;
        None for sharp boxes.
    """

    capsules: np.ndarray
    boxes: np.ndarray
    surface_points: np.ndarray
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    box_radii: np.ndarray | None = None

    def box_rows(self) -> np.ndarray:
        """``(K, 11)`` rows ``[box (10), rounding radius]`` of :attr:`boxes` and :attr:`box_radii`."""
        boxes = np.asarray(self.boxes, np.float64).reshape(-1, 10)
        radii = np.zeros(len(boxes)) if self.box_radii is None else np.asarray(self.box_radii, np.float64)
        if (
            radii.shape != (len(boxes),)
            or np.any(radii < 0)
            or np.any(radii > boxes[:, 8:10].min(axis=1, initial=np.inf))
        ):
            raise ValueError(
                f"RigidSpec.box_radii must be {len(boxes)} radii in [0, each box's smaller y / z half extent] [m], "
                f"got {radii}"
            )
        return np.concatenate([boxes, radii[:, None]], axis=1)


@dataclasses.dataclass(frozen=True, eq=False)
class SceneSpec:
    """Everything a backend needs to simulate one world (replicated ``B`` times).

    Attributes:
      cloth: the deformable.
      rigid: the kinematic rigid body (robot B's tool).
      grasp_indices: ``(G,)`` particles held by robot A (driven to ``grasp_targets`` by stiff
        springs so gradients stay well defined).
      frame_dt: time of one frame [s]; substeps: integrator substeps per frame.
      gravity: [m/s^2] along -z.
      ground_height: z of the table plane [m].
      contact_stiffness: particle-rigid and particle-ground normal stiffness [N/m].
      contact_damping: normal damping [N s/m].
      friction: Coulomb coefficient; friction_stiffness: regularised friction slope [N s/m].
      grasp_stiffness: spring stiffness pulling grasped particles to their targets [N/m]; its damping is
        ``GRASP_DAMPING_RATIO * 2 sqrt(grasp_stiffness * particle_mass)`` [N s/m].
      max_speed: velocity above which a particle counts as blown up [m/s].
      max_extent: distance from the origin beyond which a particle counts as blown up [m].
      loose_particles: ``(L, 3)`` [m] initial positions of free particles that are not part of the
        cloth (peanuts); appended after the cloth particles, they collide with each other, the
        rigid body, the cloth and the ground.
      loose_radius: [m]; loose_mass: [kg] per loose particle.
      initial_particle_q: ``(P_total, 3)`` [m] initial positions of all particles (cloth then
        loose) when the world does not start at the rest shape (a random initial deformation);
        ``None``: the cloth starts at ``cloth.vertices`` and loose particles at ``loose_particles``.
    """

    cloth: ClothSpec
    rigid: RigidSpec
    grasp_indices: np.ndarray
    frame_dt: float = 1.0 / 30.0
    substeps: int = 16
    gravity: float = 9.81
    ground_height: float = 0.0
    contact_stiffness: float = 400.0
    contact_damping: float = 0.5
    friction: float = 0.4
    friction_stiffness: float = 0.5
    grasp_stiffness: float = 60.0
    max_speed: float = 20.0
    max_extent: float = 10.0
    loose_particles: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    loose_radius: float = 0.01
    loose_mass: float = 0.003
    initial_particle_q: np.ndarray | None = None

    @property
    def num_particles(self) -> int:
        """Cloth particles followed by loose particles."""
        return self.cloth.num_particles + int(self.loose_particles.shape[0])

    def initial_positions(self) -> np.ndarray:
        """``(P_total, 3)`` [m] initial positions of all particles (see ``initial_particle_q``)."""
        if self.initial_particle_q is not None:
            q = np.asarray(self.initial_particle_q, np.float32)
            if q.shape != (self.num_particles, 3):
                raise ValueError(f"initial_particle_q must have shape ({self.num_particles}, 3), got {q.shape}")
            return q
        return self.rest_positions()

    def rest_positions(self) -> np.ndarray:
        """``(P_total, 3)`` [m]: the cloth's rest shape followed by the loose particles' nominal places."""
        q = np.asarray(self.cloth.vertices, np.float32)
        if self.loose_particles.shape[0]:
            q = np.concatenate([q, np.asarray(self.loose_particles, np.float32)])
        return q

    @property
    def substep_dt(self) -> float:
        return self.frame_dt / self.substeps


@dataclasses.dataclass(frozen=True, eq=False)
class BatchLayout:
    """How ``B`` scenes share the padded arrays of one batched rollout.

    Worlds advance in lockstep, so every scene must have the same ``frame_dt`` and ``substeps``;
    everything else may differ. World ``b`` owns particles ``[0, particle_counts[b])`` of its row
    (cloth then loose, as in :meth:`SceneSpec.initial_positions`) and grasp rows
    ``[0, grasp_counts[b])`` (in the order of its ``grasp_indices``).

    Attributes:
      scenes: the ``B`` scenes, one per world.
    """

    scenes: tuple[SceneSpec, ...]

    def __post_init__(self):
        scenes = tuple(self.scenes)
        object.__setattr__(self, "scenes", scenes)
        if not scenes:
            raise ValueError("a batch needs at least one scene")
        for name in ("frame_dt", "substeps"):
            values = sorted({getattr(s, name) for s in scenes})
            if len(values) > 1:
                raise ValueError(f"all scenes of a batch must share {name} (worlds advance in lockstep), got {values}")

    @property
    def num_worlds(self) -> int:
        return len(self.scenes)

    @property
    def particle_counts(self) -> np.ndarray:
        """``(B,)`` int: real particles of each world."""
        return np.array([s.num_particles for s in self.scenes], np.int64)

    @property
    def grasp_counts(self) -> np.ndarray:
        """``(B,)`` int: grasped particles of each world."""
        return np.array([np.asarray(s.grasp_indices).shape[0] for s in self.scenes], np.int64)

    @property
    def max_particles(self) -> int:
        return int(self.particle_counts.max())

    @property
    def max_grasps(self) -> int:
        return int(self.grasp_counts.max())

    @property
    def homogeneous(self) -> bool:
        """All worlds are the same scene object (copies)."""
        return all(s is self.scenes[0] for s in self.scenes)

    @property
    def particle_mask(self) -> np.ndarray:
        """``(B, P)`` bool: real particles."""
        return np.arange(self.max_particles)[None, :] < self.particle_counts[:, None]

    @property
    def grasp_mask(self) -> np.ndarray:
        """``(B, G)`` bool: real grasp rows."""
        return np.arange(self.max_grasps)[None, :] < self.grasp_counts[:, None]

    def pad_particles(self, per_world: Sequence[np.ndarray]) -> np.ndarray:
        """``B`` arrays ``(P_b, 3)`` -> ``(B, P, 3)`` float32, zeros in the padding."""
        return _pad_rows(per_world, self.particle_counts, self.max_particles, "particle array", axis=0)

    def pad_grasp_targets(self, per_world: Sequence[np.ndarray]) -> np.ndarray:
        """``B`` arrays ``(F + 1, G_b, 4)`` -> ``(B, F + 1, G, 4)`` float32, weight 0 in the padding."""
        return _pad_rows(per_world, self.grasp_counts, self.max_grasps, "grasp targets", axis=1)

    def unpad_particles(self, array, world: int):
        """World ``world``'s real particles of ``array (B, ..., P, 3)``: ``(..., P_b, 3)``."""
        return array[world, ..., : int(self.particle_counts[world]), :]

    def initial_positions(self) -> np.ndarray:
        """``(B, P, 3)`` [m]: each scene's :meth:`SceneSpec.initial_positions`, zeros in the padding."""
        return self.pad_particles([s.initial_positions() for s in self.scenes])


def _pad_rows(per_world: Sequence[np.ndarray], counts: np.ndarray, size: int, what: str, axis: int) -> np.ndarray:
    if len(per_world) != len(counts):
        raise ValueError(f"{what}: expected one array per world ({len(counts)}), got {len(per_world)}")
    first = np.asarray(per_world[0])
    shape = list(first.shape)
    shape[axis] = size
    out = np.zeros((len(counts), *shape), np.float32)
    for b, (a, n) in enumerate(zip(per_world, counts)):
        a = np.asarray(a, np.float32)
        want = list(first.shape)
        want[axis] = int(n)
        if list(a.shape) != want:
            raise ValueError(f"{what} of world {b} has shape {a.shape}, expected {tuple(want)}")
        index = (b,) + (slice(None),) * axis + (slice(0, int(n)),)
        out[index] = a
    return out


@runtime_checkable
class Rollout(Protocol):
    """A differentiable, batched rollout of one scene (see module docstring for shapes)."""

    scene: SceneSpec
    num_worlds: int
    num_frames: int

    def initial_state(self) -> SimState:
        """The scene's initial state replicated over the ``B`` worlds."""

    def __call__(self, state: SimState, rigid_poses: jax.Array, grasp_targets: jax.Array) -> tuple[SimState, jax.Array]:
        """Run ``num_frames`` frames; returns ``(final_state, particle_trajectory)``."""


@runtime_checkable
class Backend(Protocol):
    """Factory of rollouts; registered by name in :mod:`smdjax.sim`."""

    name: str

    def make_rollout(self, scene: SceneSpec, num_worlds: int, num_frames: int) -> Rollout:
        """Build (and compile) a rollout for ``num_worlds`` copies of ``scene``."""


@runtime_checkable
class BatchedRollout(Protocol):
    """A differentiable rollout of ``B`` different scenes as ``B`` worlds (padded arrays, see
    :class:`BatchLayout`); called exactly like :class:`Rollout`."""

    layout: BatchLayout
    num_frames: int

    @property
    def num_worlds(self) -> int: ...

    def initial_state(self) -> SimState:
        """Each scene's initial state, padded: ``(B, P, 3)``."""

    def __call__(self, state: SimState, rigid_poses: jax.Array, grasp_targets: jax.Array) -> tuple[SimState, jax.Array]:
        """Run ``num_frames`` frames; returns ``(final_state, particle_trajectory (B, F + 1, P, 3))``."""


@runtime_checkable
class BatchedBackend(Protocol):
    """A backend that also runs heterogeneous batches."""

    def make_batched_rollout(self, scenes: Sequence[SceneSpec], num_frames: int) -> BatchedRollout:
        """Build (and compile) one rollout whose world ``b`` simulates ``scenes[b]``."""
