"""MuJoCo MJX backend: the rollout protocol of :mod:`smdjax.sim.base` in pure JAX.

MJX's JAX implementation has no flex (deformable) support, so the scene is built as MuJoCo
models were before flex existed:

* **Cloth** particles: one body each, three slide joints (x, y, z) and a sphere geom of
  ``cloth.particle_radius``. Cloth edges become spatial tendons between particle sites with
  ``stiffness = cloth.stretch_stiffness`` [N/m], ``damping = cloth.stretch_damping`` [N s/m] and
  an explicit ``springlength`` (the rest length). Bending: a tendon across every interior edge
  (between the two opposite vertices) with stiffness ``bend_stiffness / L^2`` [N/m] (the
  small-angle equivalent of a hinge spring of ``bend_stiffness`` [N m/rad] over length ``L``).
  Seams: tendons of stiffness ``SEAM_STIFFNESS_FACTOR * stretch_stiffness`` at their initial
  length. Cloth-cloth contacts are switched off with contype/conaffinity (MJX allocates a contact
  for every allowed geom pair, so they would grow as P^2).
* **Loose particles** (peanuts): spheres with three slide joints (translational free bodies;
  rotation is not modelled, so :class:`~smdjax.sim.base.SimState` is the whole state). They
  collide with each other, the cloth, the rigid body and the ground.
* **Kinematic rigid body**: one mocap body with the scene's capsule and box geoms, posed at every
  substep from ``rigid_poses`` (linear in position, geodesic in rotation, reaching the frame's end
  pose at its last substep).
* **Grasp**: each grasped particle feels ``w * (k (target - x) - c v)`` through ``qfrc_applied``
  with ``k = scene.grasp_stiffness`` [N/m], ``c = GRASP_DAMPING_RATIO * 2 sqrt(k m)`` and the
  hold weight ``w`` in [0, 1]; targets and weights are linear across a frame's substeps.
* **Contacts** are MuJoCo soft constraints with ``solref`` from :func:`contact_solref` (time
  constant ``sqrt(m/k)`` and damping ratio of the scene's penalty ``k = contact_stiffness``,
  ``c = contact_damping`` on a particle of mass ``m``, clamped for stability), friction
  ``scene.friction``.

Reverse mode: every substep runs :func:`smdjax.sim.mjx_solver.step` (fixed solver iteration
count instead of MJX's ``while_loop``) inside ``jax.checkpoint``; substeps and frames are
``lax.scan`` loops, worlds are ``vmap``-ed, and the whole rollout is one module-level ``jax.jit``
keyed on the model's structure and the shapes (rollouts of scenes of equal structure share one
compilation). Only ``(qpos, qvel, qacc_warmstart)`` is carried between
substeps, so reverse-mode memory is ``O(F * substeps * P)``, not the full MJX ``Data``.

Limits: :data:`MAX_PARTICLES` particles and :data:`MAX_CONTACT_PAIRS` candidate contact pairs per
world (measured on CPU: 6x6 cloth ~3.3 ms a step, 10x10 ~25 ms); beyond them
:func:`build_mjcf` raises :class:`MjxSceneTooLarge`. Use the Newton backend for large cloths.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry
from .base import GRASP_DAMPING_RATIO, SceneSpec, SimState, SimulationError

# ---------------------------------------------------------------------------------------------
# Named constants
# ---------------------------------------------------------------------------------------------
#: Most particles (cloth + loose) one MJX world may hold.
MAX_PARTICLES = 256
#: Most candidate contact pairs (MJX has no broadphase: every allowed pair is evaluated).
MAX_CONTACT_PAIRS = 4096
#: Default contact cap (:func:`default_max_contact_points`): contacts per particle, and the least cap.
CONTACTS_PER_PARTICLE = 1.5
MIN_CONTACT_POINTS = 64
#: Seam tendon stiffness relative to ``cloth.stretch_stiffness`` (as the Newton backend).
SEAM_STIFFNESS_FACTOR = 4.0
#: Contact time constant at least this many substeps, and damping ratio at least this (stability).
CONTACT_MIN_TIMECONST_STEPS = 2.0
CONTACT_MIN_DAMPRATIO = 1.0
#: MuJoCo contact impedance ``solimp = (d0, dwidth, width [m])``.
CONTACT_SOLIMP = (0.9, 0.95, 0.001)
#: Contact-geom bit masks: cloth particles, loose particles, static/kinematic geoms.
_CLOTH_CONTYPE, _CLOTH_CONAFF = 1, 4
_LOOSE_CONTYPE, _LOOSE_CONAFF = 5, 5
_WORLD_CONTYPE, _WORLD_CONAFF = 0, 1


class MjxSceneTooLarge(ValueError):
    """The scene exceeds what the MJX backend handles (see :data:`MAX_PARTICLES`)."""


@dataclasses.dataclass(frozen=True)
class MjxOptions:
    """Static (hashable) options of the MJX backend.

    Attributes:
      solver: ``"newton"``, ``"cg"`` (MuJoCo constraint solver) or ``"auto"`` (:func:`solver_for`:
        Newton, whose reverse-mode gradient is stable; CG's explodes on large scenes).
      solver_iterations: fixed solver iteration count (reverse mode needs it fixed).
      ls_iterations: line-search iterations per solver iteration.
      contact_solref: ``None`` to derive it from the scene (:func:`contact_solref`), else a MuJoCo ``solref``
        pair (for instance ``(0.02, 1.0)``: time constant [s], damping ratio; smoother gradients).
      cone: ``"pyramidal"`` or ``"elliptic"`` friction cone.
      integrator: ``"Euler"`` or ``"implicitfast"`` (MJCF spelling).
      max_particles, max_contact_pairs: the size limits (see module docstring).
      checkpoint: wrap each substep in ``jax.checkpoint`` (reverse-mode memory O(F * substeps)).
      solver_early_exit: keep MJX's solver tolerance test (see :func:`smdjax.sim.mjx_solver.solve`;
        off by default so gradients match finite differences).
      max_contact_points: MJX's ``max_contact_points`` (an MJCF ``<numeric>``): after the collision
        functions, only this many contacts (the most penetrating) enter the constraint solver.
        ``None``: :func:`default_max_contact_points` of the scene; ``0``: no cap (every candidate pair
        is a constraint row). The solver's cost grows with the contact count (dense ``nefc x nv``
        Jacobian, ``nv x nv`` Hessian), and in a resting scene most candidate pairs are far apart.
      max_geom_pairs: MJX's ``max_geom_pairs``: per geom-type group only the pairs whose bounding
        spheres are nearest are collided (a top-k broadphase). ``None`` or ``0``: no cap.
    """

    solver: str = "auto"
    solver_iterations: int = 8
    ls_iterations: int = 8
    contact_solref: tuple[float, float] | None = None
    cone: str = "pyramidal"
    integrator: str = "Euler"
    max_particles: int = MAX_PARTICLES
    max_contact_pairs: int = MAX_CONTACT_PAIRS
    checkpoint: bool = True
    solver_early_exit: bool = False
    max_contact_points: int | None = None
    max_geom_pairs: int | None = None


# ---------------------------------------------------------------------------------------------
# Scene -> MJCF
# ---------------------------------------------------------------------------------------------
def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def cloth_springs(scene: SceneSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Spring network of the cloth.

    Returns:
      ``(pairs (S, 2) int, rest_length (S,) [m], stiffness (S,) [N/m], damping (S,) [N s/m])``:
      stretch springs on every mesh edge, bending springs across interior edges, seam springs.
    """
    cloth = scene.cloth
    x = np.asarray(cloth.vertices, np.float64)
    faces = np.asarray(cloth.faces, np.int64).reshape(-1, 3)
    edge_opposite: dict[tuple[int, int], list[int]] = {}
    for tri in faces:
        for k in range(3):
            a, b, c = int(tri[k]), int(tri[(k + 1) % 3]), int(tri[(k + 2) % 3])
            edge_opposite.setdefault((min(a, b), max(a, b)), []).append(c)
    stretch = np.array(sorted(edge_opposite), np.int64).reshape(-1, 2)
    bend = np.array(
        [sorted(opp[:2]) for opp in edge_opposite.values() if len(opp) >= 2 and opp[0] != opp[1]], np.int64
    ).reshape(-1, 2)
    seams = np.asarray(cloth.seams, np.int64).reshape(-1, 2)
    pairs = np.concatenate([stretch, bend, seams], axis=0)
    rest = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=-1) if len(pairs) else np.zeros(0)
    stiffness = np.concatenate(
        [
            np.full(len(stretch), cloth.stretch_stiffness),
            cloth.bend_stiffness / np.maximum(rest[len(stretch) : len(stretch) + len(bend)], 1e-6) ** 2,
            np.full(len(seams), SEAM_STIFFNESS_FACTOR * cloth.stretch_stiffness),
        ]
    )
    damping = np.concatenate(
        [
            np.full(len(stretch), cloth.stretch_damping),
            np.full(len(bend), cloth.bend_damping),
            np.full(len(seams), cloth.stretch_damping),
        ]
    )
    return pairs, rest, stiffness, damping


def contact_pair_count(scene: SceneSpec) -> int:
    """Candidate contact pairs MJX evaluates each substep (ground and rigid geoms included)."""
    n_cloth = scene.cloth.num_particles
    n_loose = int(np.asarray(scene.loose_particles).reshape(-1, 3).shape[0])
    n_world = (
        1 + len(np.asarray(scene.rigid.capsules).reshape(-1, 7)) + len(np.asarray(scene.rigid.boxes).reshape(-1, 10))
    )
    return n_cloth * n_world + n_loose * (n_world + n_cloth) + n_loose * (n_loose - 1) // 2


def check_scene_size(scene: SceneSpec, options: MjxOptions = MjxOptions()) -> None:
    """Raise :class:`MjxSceneTooLarge` if ``scene`` exceeds the MJX backend's limits."""
    if scene.num_particles > options.max_particles:
        raise MjxSceneTooLarge(
            f"MJX backend: scene has {scene.num_particles} particles, the limit is "
            f"{options.max_particles} (each particle is a MuJoCo body with 3 dofs; cost grows "
            "faster than linearly). Lower the cloth resolution or use sim.backend=newton."
        )
    pairs = contact_pair_count(scene)
    if pairs > options.max_contact_pairs:
        raise MjxSceneTooLarge(
            f"MJX backend: scene needs {pairs} candidate contact pairs, the limit is "
            f"{options.max_contact_pairs} (MJX has no broadphase). Use fewer loose particles or "
            "sim.backend=newton."
        )


def contact_solref(scene: SceneSpec, mass: float) -> tuple[float, float]:
    """MuJoCo ``solref = (timeconst [s], dampratio)`` of a particle of ``mass`` [kg] in contact.

    The scene's penalty ``k = contact_stiffness`` [N/m] and ``c = contact_damping`` [N s/m] give
    ``timeconst = sqrt(m / k)`` and ``dampratio = c / (2 sqrt(k m))``. MuJoCo's contacts are explicit
    in position, so the time constant is kept at least ``CONTACT_MIN_TIMECONST_STEPS`` substeps
    (a particle squeezed between the tool and the ground otherwise gains energy) and the damping
    ratio at least ``CONTACT_MIN_DAMPRATIO`` (no bouncing).
    """
    k, c = scene.contact_stiffness, scene.contact_damping
    timeconst = max(float(np.sqrt(mass / k)), CONTACT_MIN_TIMECONST_STEPS * scene.substep_dt)
    dampratio = max(float(c / (2.0 * np.sqrt(k * mass))), CONTACT_MIN_DAMPRATIO)
    return timeconst, dampratio


def solver_for(scene: SceneSpec, options: MjxOptions = MjxOptions()) -> str:
    """The constraint solver used for ``scene``: ``options.solver``, ``"auto"`` meaning Newton.

    Rollouts are differentiated in reverse mode through the solver's fixed iterations
    (:mod:`smdjax.sim.mjx_solver`), so the solver must be one whose iterations have a stable
    derivative. Newton converges in a few iterations and its backward pass contracts (gradient
    growth ~0.9 per substep on the peanuts bag, 294 dofs); CG is not converged after 8 iterations
    there and the derivative of its iterations grows ~3e3 per substep backwards, overflowing float32
    within a frame (the NaN gradients of the MJX peanuts episode). CG stays available by name for
    forward-only rollouts: it is cheaper there (~14 ms a substep against Newton's ~124 ms, measured
    on 2 shared CPU cores: Newton factorises the dense ``nv x nv`` Hessian each iteration).
    """
    solver = options.solver.lower()
    if solver == "auto":
        return "newton"
    if solver not in ("newton", "cg"):
        raise ValueError(f"MJX backend: solver must be 'newton', 'cg' or 'auto', not {options.solver!r}")
    return solver


def default_max_contact_points(scene: SceneSpec) -> int:
    """Contacts kept for the solver when :attr:`MjxOptions.max_contact_points` is ``None``.

    ``CONTACTS_PER_PARTICLE`` per particle (at least :data:`MIN_CONTACT_POINTS`), never more than the
    candidate pairs: a particle resting on the table and touched by the tool and a neighbour has
    a few contacts; a cap the scene cannot exceed costs nothing (the same rows as no cap).
    """
    cap = max(MIN_CONTACT_POINTS, int(np.ceil(CONTACTS_PER_PARTICLE * scene.num_particles)))
    return min(cap, contact_pair_count(scene))


def contact_limit(scene: SceneSpec, options: MjxOptions = MjxOptions()) -> int | None:
    """The ``max_contact_points`` written into the model (``None``: no cap)."""
    if options.max_contact_points is None:
        cap = default_max_contact_points(scene)
    else:
        cap = int(options.max_contact_points)
    if cap <= 0 or cap >= contact_pair_count(scene):
        return None
    return cap


def build_mjcf(scene: SceneSpec, options: MjxOptions = MjxOptions()) -> str:
    """MJCF text of one world of ``scene`` (see module docstring for the mapping)."""
    check_scene_size(scene, options)
    cloth = scene.cloth
    verts = np.asarray(cloth.vertices, np.float64).reshape(-1, 3)
    loose = np.asarray(scene.loose_particles, np.float64).reshape(-1, 3)
    if options.contact_solref is None:
        solref = contact_solref(scene, cloth.particle_mass)
        loose_solref = contact_solref(scene, scene.loose_mass)
    else:
        solref = loose_solref = tuple(options.contact_solref)
    friction = f"{scene.friction:.6g} 0.005 0.0001"
    solimp = _fmt(CONTACT_SOLIMP)

    lines = [
        '<mujoco model="smdjax_scene">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{scene.substep_dt:.9g}" gravity="0 0 {-scene.gravity:.9g}" '
        f'iterations="{options.solver_iterations}" ls_iterations="{options.ls_iterations}" '
        f'solver="{"CG" if solver_for(scene, options) == "cg" else "Newton"}" '
        f'cone="{options.cone}" integrator="{options.integrator}">',
        '    <flag eulerdamp="disable"/>',
        "  </option>",
        "  <worldbody>",
        f'    <geom name="ground" type="plane" size="0 0 1" pos="0 0 {scene.ground_height:.9g}" '
        f'contype="{_WORLD_CONTYPE}" conaffinity="{_WORLD_CONAFF}" friction="{friction}" '
        f'solref="{_fmt(solref)}" solimp="{solimp}"/>',
        '    <body name="tool" mocap="true">',
    ]
    for i, c in enumerate(np.asarray(scene.rigid.capsules, np.float64).reshape(-1, 7)):
        lines.append(
            f'      <geom name="tool_capsule{i}" type="capsule" fromto="{_fmt(c[:6])}" size="{c[6]:.9g}" '
            f'contype="{_WORLD_CONTYPE}" conaffinity="{_WORLD_CONAFF}" friction="{friction}" '
            f'solref="{_fmt(solref)}" solimp="{solimp}"/>'
        )
    rows = scene.rigid.box_rows()
    if np.any(rows[:, 10] > 0):
        warnings.warn(
            "the MJX backend collides rounded boxes (RigidSpec.box_radii, a user mesh's collision model) as their "
            "sharp outer boxes: MuJoCo has no rounded box; the Newton backend rounds them",
            stacklevel=2,
        )
    for i, b in enumerate(rows[:, :10]):
        quat_wxyz = np.array([b[6], b[3], b[4], b[5]])
        lines.append(
            f'      <geom name="tool_box{i}" type="box" pos="{_fmt(b[:3])}" quat="{_fmt(quat_wxyz)}" '
            f'size="{_fmt(b[7:10])}" contype="{_WORLD_CONTYPE}" conaffinity="{_WORLD_CONAFF}" '
            f'friction="{friction}" solref="{_fmt(solref)}" solimp="{solimp}"/>'
        )
    lines.append("    </body>")

    def particle(name, pos, radius, mass, contype, conaff, sref):
        return [
            f'    <body name="{name}" pos="{_fmt(pos)}">',
            f'      <joint name="{name}_x" type="slide" axis="1 0 0"/>',
            f'      <joint name="{name}_y" type="slide" axis="0 1 0"/>',
            f'      <joint name="{name}_z" type="slide" axis="0 0 1"/>',
            f'      <geom type="sphere" size="{radius:.9g}" mass="{mass:.9g}" contype="{contype}" '
            f'conaffinity="{conaff}" friction="{friction}" solref="{_fmt(sref)}" solimp="{solimp}"/>',
            f'      <site name="{name}_s"/>',
            "    </body>",
        ]

    for i, v in enumerate(verts):
        lines += particle(f"p{i}", v, cloth.particle_radius, cloth.particle_mass, _CLOTH_CONTYPE, _CLOTH_CONAFF, solref)
    for i, v in enumerate(loose):
        lines += particle(f"l{i}", v, scene.loose_radius, scene.loose_mass, _LOOSE_CONTYPE, _LOOSE_CONAFF, loose_solref)
    lines.append("  </worldbody>")

    pairs, rest, stiffness, damping = cloth_springs(scene)
    if len(pairs):
        lines.append("  <tendon>")
        for (a, b), length, k, c in zip(pairs, rest, stiffness, damping):
            lines.append(
                f'    <spatial stiffness="{k:.9g}" damping="{c:.9g}" springlength="{length:.9g}">'
                f'<site site="p{a}_s"/><site site="p{b}_s"/></spatial>'
            )
        lines.append("  </tendon>")
    cap = contact_limit(scene, options)
    numerics = {"max_contact_points": cap, "max_geom_pairs": options.max_geom_pairs or None}
    numerics = {k: v for k, v in numerics.items() if v is not None}
    if numerics:
        lines.append("  <custom>")
        lines += [f'    <numeric name="{k}" data="{int(v)}"/>' for k, v in numerics.items()]
        lines.append("  </custom>")
    lines.append("</mujoco>")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Rollout
# ---------------------------------------------------------------------------------------------
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _Carry:
    """What one substep hands the next: generalised positions/velocities and the warm start."""

    qpos: jax.Array  # (nq,) [m] displacement of each particle from its rest position
    qvel: jax.Array  # (nv,) [m/s]
    qacc_warmstart: jax.Array  # (nv,) [m/s^2]


def _xyzw_to_wxyz(q: jax.Array) -> jax.Array:
    return jnp.concatenate([q[..., 3:], q[..., :3]], axis=-1)


@dataclasses.dataclass(frozen=True)
class _Statics:
    """Hashable, shape-defining rollout settings (the jit's static argument)."""

    substeps: int
    grasp_indices: tuple[int, ...]
    grasp_stiffness: float
    grasp_damping: tuple[float, ...]
    checkpoint: bool
    solver_early_exit: bool


def _world_rollout(statics: _Statics, model, data0, rest, q, qd, rigid_poses, grasp_targets):
    """One world: ``rest, q, qd (P, 3)``, ``rigid_poses (F+1, 7)``, ``grasp_targets (F+1, G, 4)``.

    Returns ``(q_final (P, 3), qd_final (P, 3), trajectory (F+1, P, 3))``.
    """
    from . import mjx_solver

    grasp = np.asarray(statics.grasp_indices, np.int64)
    grasp_dofs = jnp.asarray((3 * grasp[:, None] + np.arange(3)[None, :]).reshape(-1), jnp.int32)
    grasp_idx = jnp.asarray(grasp, jnp.int32)
    grasp_c = jnp.asarray(statics.grasp_damping, q.dtype)[:, None]
    grasp_k = statics.grasp_stiffness

    def substep(carry: _Carry, inputs):
        pose, target = inputs  # (7,), (G, 4)
        x = (carry.qpos.reshape(-1, 3) + rest)[grasp_idx]
        v = carry.qvel.reshape(-1, 3)[grasp_idx]
        force = target[:, 3:4] * (grasp_k * (target[:, :3] - x) - grasp_c * v)
        qfrc = jnp.zeros_like(carry.qvel).at[grasp_dofs].add(force.reshape(-1))
        d = data0.replace(
            qpos=carry.qpos,
            qvel=carry.qvel,
            qacc_warmstart=carry.qacc_warmstart,
            mocap_pos=pose[None, :3],
            mocap_quat=_xyzw_to_wxyz(pose[None, 3:]),
            qfrc_applied=qfrc,
        )
        d = mjx_solver.step(model, d, statics.solver_early_exit)
        return _Carry(d.qpos, d.qvel, d.qacc_warmstart), None

    if statics.checkpoint:
        substep = jax.checkpoint(substep)
    fractions = (jnp.arange(statics.substeps, dtype=q.dtype) + 1.0) / statics.substeps

    def frame(carry: _Carry, inputs):
        pose_a, pose_b, target_a, target_b = inputs
        poses = geometry.pose_interpolate(pose_a[None], pose_b[None], fractions)
        targets = target_a[None] + fractions[:, None, None] * (target_b - target_a)[None]
        carry, _ = jax.lax.scan(substep, carry, (poses, targets))
        return carry, carry.qpos.reshape(-1, 3) + rest

    init = _Carry(qpos=(q - rest).reshape(-1), qvel=qd.reshape(-1), qacc_warmstart=jnp.zeros_like(qd.reshape(-1)))
    xs = (rigid_poses[:-1], rigid_poses[1:], grasp_targets[:-1], grasp_targets[1:])
    final, traj = jax.lax.scan(frame, init, xs)
    traj = jnp.concatenate([q[None], traj], axis=0)
    return final.qpos.reshape(-1, 3) + rest, final.qvel.reshape(-1, 3), traj


@functools.partial(jax.jit, static_argnums=0)
def _batched_rollout(statics: _Statics, model, data0, rest, q, qd, rigid_poses, grasp_targets):
    """``vmap`` of :func:`_world_rollout` over the leading world axis of ``q .. grasp_targets``.

    Jitted once per (statics, model structure, shapes): scenes of equal structure share it.
    """
    fn = functools.partial(_world_rollout, statics, model, data0, rest)
    q_final, qd_final, traj = jax.vmap(fn)(q, qd, rigid_poses, grasp_targets)
    return SimState(particle_q=q_final, particle_qd=qd_final), traj


class MjxRollout:
    """A compiled, batched, differentiable MJX rollout of one scene (protocol :class:`Rollout`).

    Call: ``rollout(state, rigid_poses (B, F+1, 7), grasp_targets (B, F+1, G, 4))`` returns
    ``(final_state, particle_trajectory (B, F+1, P, 3) [m])``.

    Attributes:
      mjcf: the generated model text; mj_model: the compiled ``mujoco.MjModel``; model: its
      ``mjx.Model``; rest_positions: ``(P, 3)`` [m] cloth vertices then loose particles.
    """

    def __init__(self, scene: SceneSpec, num_worlds: int, num_frames: int, options: MjxOptions):
        import mujoco
        from mujoco import mjx

        from . import mjx_solver

        mjx_solver.check_supported()
        grasp = np.asarray(scene.grasp_indices, np.int64).reshape(-1)
        if np.any((grasp < 0) | (grasp >= scene.cloth.num_particles)):
            raise ValueError(f"grasp_indices must index cloth particles in [0, {scene.cloth.num_particles})")
        self.scene = scene
        self.num_worlds = int(num_worlds)
        self.num_frames = int(num_frames)
        self.options = options
        self.num_particles = scene.num_particles
        self.mjcf = build_mjcf(scene, options)
        self.mj_model = mujoco.MjModel.from_xml_string(self.mjcf)
        # impl="jax": the differentiable implementation, also where Warp is installed.
        self.model = mjx.put_model(self.mj_model, impl="jax")
        self.data0 = mjx.make_data(self.model, impl="jax")
        dtype = self.data0.qpos.dtype
        self.rest_positions = jnp.asarray(scene.rest_positions(), dtype)
        mass = np.where(grasp < scene.cloth.num_particles, scene.cloth.particle_mass, scene.loose_mass)
        damping = GRASP_DAMPING_RATIO * 2.0 * np.sqrt(scene.grasp_stiffness * mass)
        self._statics = _Statics(
            substeps=int(scene.substeps),
            grasp_indices=tuple(int(i) for i in grasp),
            grasp_stiffness=float(scene.grasp_stiffness),
            grasp_damping=tuple(float(c) for c in damping),
            checkpoint=bool(options.checkpoint),
            solver_early_exit=bool(options.solver_early_exit),
        )

    def initial_state(self) -> SimState:
        """The scene's initial positions (``scene.initial_positions()``: the rest shape unless a random
        initial deformation was applied), zero velocities, replicated over the ``B`` worlds."""
        q0 = jnp.asarray(self.scene.initial_positions(), self.rest_positions.dtype)
        q = jnp.broadcast_to(q0, (self.num_worlds,) + q0.shape)
        return SimState(particle_q=q, particle_qd=jnp.zeros_like(q))

    def __call__(self, state: SimState, rigid_poses: jax.Array, grasp_targets: jax.Array) -> tuple[SimState, jax.Array]:
        """Run ``num_frames`` frames for every world (shapes in the class docstring)."""
        b, f, p = self.num_worlds, self.num_frames, self.num_particles
        g = len(self._statics.grasp_indices)
        dtype = self.data0.qpos.dtype
        rigid_poses = jnp.asarray(rigid_poses, dtype)
        grasp_targets = jnp.asarray(grasp_targets, dtype)
        expect = {
            "state.particle_q": ((b, p, 3), jnp.shape(state.particle_q)),
            "state.particle_qd": ((b, p, 3), jnp.shape(state.particle_qd)),
            "rigid_poses": ((b, f + 1, 7), rigid_poses.shape),
            "grasp_targets": ((b, f + 1, g, 4), grasp_targets.shape),
        }
        for name, (want, got) in expect.items():
            if tuple(want) != tuple(got):
                raise ValueError(f"MJX rollout: {name} has shape {tuple(got)}, expected {want}")
        return _batched_rollout(
            self._statics,
            self.model,
            self.data0,
            self.rest_positions,
            jnp.asarray(state.particle_q, dtype),
            jnp.asarray(state.particle_qd, dtype),
            rigid_poses,
            grasp_targets,
        )


def check_trajectory(scene: SceneSpec, particle_trajectory, particle_qd=None) -> None:
    """Raise :class:`SimulationError` (outside ``jit``) if a rollout blew up.

    ``particle_trajectory (B, F+1, P, 3)`` [m]; ``particle_qd (B, P, 3)`` [m/s] optional.
    """
    traj = np.asarray(particle_trajectory)
    if not np.all(np.isfinite(traj)):
        raise SimulationError("MJX rollout produced non-finite particle positions")
    if np.max(np.abs(traj)) > scene.max_extent:
        raise SimulationError(f"MJX rollout: particles left the scene (|x| > {scene.max_extent} m)")
    if particle_qd is not None and np.max(np.linalg.norm(np.asarray(particle_qd), axis=-1)) > scene.max_speed:
        raise SimulationError(f"MJX rollout: particle speed above {scene.max_speed} m/s")


@dataclasses.dataclass(frozen=True)
class MjxBackend:
    """Factory of :class:`MjxRollout` (registered as ``"mjx"`` in :mod:`smdjax.sim`)."""

    options: MjxOptions = MjxOptions()
    name: str = "mjx"

    def make_rollout(self, scene: SceneSpec, num_worlds: int, num_frames: int) -> MjxRollout:
        """Build a rollout for ``num_worlds`` copies of ``scene`` over ``num_frames`` frames."""
        return MjxRollout(scene, num_worlds, num_frames, self.options)


def make_backend(**options) -> MjxBackend:
    """``get_backend("mjx", **options)``: ``options`` are :class:`MjxOptions` fields."""
    known = {f.name for f in dataclasses.fields(MjxOptions)}
    unknown = set(options) - known
    if unknown:
        raise ValueError(f"unknown MJX backend options {sorted(unknown)}; known: {sorted(known)}")
    if "contact_solref" in options and options["contact_solref"] is not None:
        options["contact_solref"] = tuple(float(v) for v in options["contact_solref"])
    return MjxBackend(options=MjxOptions(**options))


# ---------------------------------------------------------------------------------------------
# Small backend-neutral scenes (tests, cross-backend check, benchmarks)
# ---------------------------------------------------------------------------------------------
#: Pusher of :func:`patch_scene`: a vertical capsule beyond the patch edge (offset [m], radius [m],
#: half height [m]) and the initial gap between it and the sphere [m]. A capsule, not a box: the
#: sphere-box collision (MJX's convex path) roughly doubles compile time of the gradient on CPU.
PUSHER_OFFSET = 0.05
PUSHER_RADIUS = 0.01
PUSHER_HALF_HEIGHT = 0.015
PUSHER_GAP = 0.005


def patch_scene(
    resolution: int = 4,
    size: float = 0.1,
    height: float = 0.02,
    tool_radius: float = 0.015,
    num_loose: int = 0,
    substeps: int = 8,
    frame_dt: float = 1.0 / 60.0,
    grasp_corner: bool = True,
    pusher: bool = False,
) -> SceneSpec:
    """A square cloth patch above the ground and a capsule tool: the small scene MJX is made for.

    Args:
      resolution: particles per side (``resolution^2`` cloth particles).
      size: side length [m]; height: initial z of the patch [m].
      tool_radius: radius of the capsule tool [m] (body frame: along x, length ``size``).
      num_loose: loose spheres on a line above the patch (0 for none).
      substeps, frame_dt: integration settings [-], [s].
      grasp_corner: hold particle 0 (else an empty grasp set).
      pusher: add a vertical capsule to the tool at body-frame ``x = size/2 + PUSHER_OFFSET`` and one loose sphere
        (``loose_radius``) just beyond it in +x, dropped from ``height + 0.02`` (the "rigid body
        dropped and pushed" of the cross-backend check; it comes after any ``num_loose`` spheres).

    Returns:
      A :class:`SceneSpec` with the patch centred at the origin.
    """
    from .base import ClothSpec, RigidSpec

    n = int(resolution)
    u = (np.arange(n) / max(n - 1, 1) - 0.5) * size
    gx, gy = np.meshgrid(u, u, indexing="ij")
    vertices = np.stack([gx.ravel(), gy.ravel(), np.full(n * n, height)], axis=-1)
    index = np.arange(n * n).reshape(n, n)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = index[i, j], index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]
            faces += [(a, b, c), (a, c, d)] if (i + j) % 2 == 0 else [(a, b, d), (b, c, d)]
    half = 0.5 * size
    capsule = np.array([[-half, 0.0, 0.0, half, 0.0, 0.0, tool_radius]])
    t = np.linspace(0.0, 2.0 * np.pi, 9)[:-1]
    surface = np.concatenate(
        [np.stack([np.full_like(t, x), tool_radius * np.cos(t), tool_radius * np.sin(t)], -1) for x in u]
    )
    loose = np.stack(
        [
            np.linspace(-0.3, 0.3, max(num_loose, 1))[:num_loose] * size,
            np.zeros(num_loose),
            np.full(num_loose, height + 0.03),
        ],
        axis=-1,
    ).reshape(-1, 3)
    loose_radius = 0.01
    if pusher:
        px, pr, ph = half + PUSHER_OFFSET, PUSHER_RADIUS, PUSHER_HALF_HEIGHT
        capsule = np.concatenate([capsule, [[px, 0.0, -ph, px, 0.0, ph, pr]]], axis=0)
        sphere_x = px + pr + loose_radius + PUSHER_GAP
        loose = np.concatenate([loose, [[sphere_x, 0.0, height + 0.02]]], axis=0)
    return SceneSpec(
        cloth=ClothSpec(vertices=vertices, faces=np.asarray(faces, np.int32).reshape(-1, 3)),
        loose_radius=loose_radius,
        rigid=RigidSpec(
            capsules=capsule,
            boxes=np.zeros((0, 10)),
            surface_points=surface,
            mesh_vertices=surface,
            mesh_faces=np.zeros((0, 3), np.int32),
        ),
        grasp_indices=np.array([0] if grasp_corner else [], np.int32),
        substeps=int(substeps),
        frame_dt=float(frame_dt),
        loose_particles=loose,
    )
