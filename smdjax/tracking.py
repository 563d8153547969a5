"""State estimation of the deformable from observed point clouds (the closed loop's eyes).

The closed loop may use only what the depth cameras see (:mod:`smdjax.observe`) and the robots'
own end-effector poses. The optimiser, however, rolls a *full* particle state forward through
the simulator. This module closes that gap with a model-based observer:

* **predict**: the belief (a particle state of the known cloth mesh) is advanced by the same
  simulator with the commands that were actually executed (the robots know their own commands);
* **correct**: the belief's particle positions are registered to the observed, segmented
  deformable cloud by minimising

      E(q) = w_data * mean_i rho(min_s |o_i - s(q)|^2)       observed point -> nearest surface sample
           + w_model * mean_{s visible} rho(min_i |s(q) - o_i|^2) surface the cameras should see -> nearest point
           + w_edge * mean_e ((|q_a - q_b| - L_e) / L_e)^2     the cloth does not stretch (rest lengths)
           + w_prior * mean_p |q_p - q_prior_p|^2              stay near the prediction
           + w_anchor * sum_k c_k |q_{a_k} - t_k|^2           optional keypoint matches (dense model)

  by Adam over a fixed number of iterations inside one ``jax.lax.scan`` (nearest samples are
  re-assigned every iteration: non-rigid ICP). ``s(q)`` are points on the cloth's triangles at
  fixed barycentric coordinates; ``rho`` is a truncated quadratic so points of other objects that
  leak through segmentation do not drag the cloth.

The observed cloud is padded to ``max_points`` with a mask and the anchors to
:func:`anchor_capacity` zero-weight rows, so one compiled program serves every frame. The
innovation gate is evaluated first (one energy evaluation); the iterations run (and compile) only
when the prediction does not already explain the cloud. The deformable keypoints the optimiser
needs are then rows of the belief (skeleton particles), and the tracking error against the
simulator's ground truth is reported by the pipeline, never used by it.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

# Barycentric coordinates of the surface samples on every triangle (centroid + three inner points).
SAMPLE_BARYCENTRIC = np.array(
    [[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]], np.float32
)


# Prefix of the timing parts that run on the dense report's worker thread (off the closed loop's path).
BACKGROUND = "background_"
# Anchor rows of the compiled registration are padded (zero weight) to at least this many.
MIN_ANCHOR_CAPACITY = 8


class TrackingError(RuntimeError):
    """The observation cannot support a state estimate (for instance: no deformable points seen)."""


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Static options of the observer.

    Attributes:
      iterations: Adam iterations per correction.
      learning_rate: Adam step [m].
      w_data, w_model, w_edge, w_prior, w_anchor: weights of the energy terms (see module docstring).
        ``w_model`` is off by default: on the racket demonstration it reduced large in-plane
        errors by only ~3% and added ~4 mm of error where the prediction was already right.
        ``w_prior = 0.2``, ``w_edge = 0.5``: on the racket bag (full and 0.1 m cells) a correct
        prediction moves by <= 0.5 mm, a 15 mm lift of the top layer is reduced to 3-5 mm
        (weaker priors let the cloth slide in-plane by 2-4 cm, which the clouds cannot see).
      tangential_weight: weight of the in-plane part of the residual (point-to-plane ICP is 0).
      outlier_distance: observed points farther than this from the cloth surface [m] stop pulling
        (truncated quadratic).
      innovation_gate: [m] when the prediction's RMS residual to the cloud is below this (sensor
        noise: 2 mm depth noise gives ~2.3 mm), the prediction is kept unchanged; 0 always corrects.
      max_points: observed deformable points used per correction (random subset, seeded).
      min_points: fewer observed deformable points than this raise :class:`TrackingError`.
      dense: what the dense model (:mod:`smdjax.dense`) does in the closed loop: ``"anchor"``
        (default, the paper's tracking with C_dense) matches the C_sparse deformable keypoints from the
        first observed cloud into each new one and pulls the belief's keypoint particles towards the
        confident matches; ``"report"`` computes the matches without using them (on a worker thread:
        ``estimate`` returns a ``dense_pending`` future and :meth:`Observer.finish` waits for it);
        ``"off"``.
      w_dense: anchor weight of a dense match (times its confidence) in ``"anchor"`` mode.
      keypoints: the keypoint tracker of ``dense`` modes: ``"dense"`` (C_dense,
        :class:`smdjax.dense.KeypointTracker`) or ``"generic"`` (frame-to-frame FPFH matching,
        :class:`smdjax.features.GenericKeypointTracker`, the ablation without C_dense).
    """

    iterations: int = 80
    learning_rate: float = 0.002
    w_data: float = 1.0
    w_model: float = 0.0
    w_edge: float = 0.5
    w_prior: float = 0.2
    w_anchor: float = 1.0
    outlier_distance: float = 0.03
    tangential_weight: float = 0.05
    innovation_gate: float = 0.003
    max_points: int = 1024
    min_points: int = 20
    dense: str = "anchor"
    w_dense: float = 1.0
    keypoints: str = "dense"


@dataclasses.dataclass(frozen=True, eq=False)
class ClothModel:
    """What the observer knows about the cloth: its mesh and rest edge lengths.

    Attributes:
      faces: ``(F, 3)`` int32 triangles.
      edges: ``(E, 2)`` int32 particle pairs (mesh edges and seams).
      rest_lengths: ``(E,)`` [m].
    """

    faces: np.ndarray
    edges: np.ndarray
    rest_lengths: np.ndarray

    @classmethod
    def from_cloth(cls, cloth) -> ClothModel:
        """Build from a :class:`smdjax.sim.base.ClothSpec` (rest shape = its ``vertices``)."""
        faces = np.asarray(cloth.faces, np.int32)
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        e = np.unique(np.sort(e, axis=1), axis=0)
        seams = np.asarray(cloth.seams, np.int32).reshape(-1, 2)
        if seams.size:
            e = np.unique(np.concatenate([e, np.sort(seams, axis=1)]), axis=0)
        v = np.asarray(cloth.vertices, np.float64)
        rest = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
        keep = rest > 1e-9  # coincident stitched particles carry no length information
        return cls(faces=faces, edges=e[keep].astype(np.int32), rest_lengths=rest[keep].astype(np.float32))


@dataclasses.dataclass(frozen=True)
class Correction:
    """Result of one correction: ``positions (P, 3)`` [m] and diagnostics."""

    positions: np.ndarray
    num_observed: int
    energy_before: float
    energy_after: float
    mean_surface_distance_m: float  # RMS observed point -> estimated surface [m], after the correction
    prior_surface_distance_m: float  # the same for the prediction, before it
    prediction_accepted: bool  # the prediction passed the innovation gate and was kept


def _surface_samples(q: jax.Array, faces: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Samples ``(4F, 3)`` on the triangles and the unit normal ``(4F, 3)`` of each sample's triangle."""
    tri = q[faces]  # (F, 3, 3)
    samples = jnp.einsum("sk,fkd->fsd", jnp.asarray(SAMPLE_BARYCENTRIC), tri).reshape(-1, 3)
    n = jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = n / (jnp.linalg.norm(n, axis=-1, keepdims=True) + 1e-12)
    return samples, jnp.repeat(n, SAMPLE_BARYCENTRIC.shape[0], axis=0)


def _data_term(q, obs, obs_mask, faces, cfg: TrackerConfig):
    """Observed point -> nearest surface sample residual (the ``w_data`` term, [m^2]) and what the other
    terms reuse: the ``(N, S)`` squared-distance table and the samples ``(S, 3)``."""
    samples, normals = _surface_samples(q, faces)
    # |o|^2 - 2 o.s + |s|^2 as one matrix product: the (N, S) distance table is the hot spot
    d2 = jnp.sum(obs**2, -1)[:, None] - 2.0 * obs @ samples.T + jnp.sum(samples**2, -1)[None]
    # nearest-sample assignment is a discrete choice: the gradient flows through the chosen sample only
    nearest = jax.lax.stop_gradient(jnp.argmin(d2, axis=1))
    delta = obs - samples[nearest]
    # point-to-plane residual (plus a little tangential pull): samples are ~1 cm apart, so a
    # point-to-point residual would bias the surface towards the samples instead of the plane
    normal = normals[nearest]
    along = jnp.sum(delta * normal, axis=-1)
    tangential = jnp.sum(delta**2, axis=-1) - along**2
    r2 = along**2 + cfg.tangential_weight * tangential
    r2 = jnp.minimum(r2, cfg.outlier_distance**2)
    n = jnp.maximum(jnp.sum(obs_mask), 1.0)
    return jnp.sum(obs_mask * r2) / n, d2, samples


def _energy(
    q, prior, obs, obs_mask, visible, anchors, anchor_targets, anchor_weights, model_arrays, cfg: TrackerConfig
):
    faces, edges, rest, edge_mask, particle_mask = model_arrays
    data, d2, samples = _data_term(q, obs, obs_mask, faces, cfg)
    # model -> observation: samples on faces the cameras should see (rendered from the prior) must
    # have an observed point nearby; this is what pins the in-plane position (the outline)
    far = jnp.where(obs_mask[:, None] > 0, d2, jnp.inf)
    back = jax.lax.stop_gradient(jnp.argmin(far, axis=0))
    s2 = jnp.minimum(jnp.sum((samples - obs[back]) ** 2, axis=-1), cfg.outlier_distance**2)
    sample_visible = jnp.repeat(visible, SAMPLE_BARYCENTRIC.shape[0])
    model_term = jnp.sum(sample_visible * s2) / jnp.maximum(jnp.sum(sample_visible), 1.0)
    # padded edges and particles (mesh-size buckets, see :func:`correct`) are masked out of the means
    lengths = jnp.linalg.norm(q[edges[:, 0]] - q[edges[:, 1]] + 1e-12, axis=-1)
    num_edges = jnp.sum(edge_mask)
    edge = jnp.sum(edge_mask * ((lengths - rest) / rest) ** 2) / num_edges
    prior_term = jnp.sum(particle_mask * jnp.sum((q - prior) ** 2, axis=-1)) / jnp.sum(particle_mask)
    anchor = jnp.sum(anchor_weights * jnp.sum((q[anchors] - anchor_targets) ** 2, axis=-1))
    # edge strain is dimensionless: scale it by a squared length so all terms are in m^2
    scale2 = (jnp.sum(edge_mask * rest) / num_edges) ** 2
    total = (
        cfg.w_data * data
        + cfg.w_model * model_term
        + cfg.w_edge * scale2 * edge
        + cfg.w_prior * prior_term
        + cfg.w_anchor * anchor
    )
    return total, data


@functools.partial(jax.jit, static_argnames=("cfg",))
def _prior_energy(prior, obs, obs_mask, visible, anchors, anchor_targets, anchor_weights, model_arrays, cfg):
    """``(total, data)`` energy of the prediction itself: the innovation gate's input (no iterations)."""
    return _energy(prior, prior, obs, obs_mask, visible, anchors, anchor_targets, anchor_weights, model_arrays, cfg)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _correct(prior, obs, obs_mask, visible, anchors, anchor_targets, anchor_weights, model_arrays, cfg: TrackerConfig):
    opt = optax.adam(cfg.learning_rate)

    def energy(q):
        return _energy(q, prior, obs, obs_mask, visible, anchors, anchor_targets, anchor_weights, model_arrays, cfg)

    def step(carry, _):
        q, state = carry
        (value, _), grad = jax.value_and_grad(energy, has_aux=True)(q)
        updates, state = opt.update(grad, state, q)
        return (optax.apply_updates(q, updates), state), value

    (q, _), values = jax.lax.scan(step, (prior, opt.init(prior)), None, length=cfg.iterations)
    final, data = energy(q)
    return q, values[0], final, data


#: Particle, face and edge counts of the compiled registration are padded up to multiples of this,
#: so cloth models of similar sizes (the instances of a sweep) share one compiled program.
MESH_BUCKET = 64


def _bucket(n: int) -> int:
    return MESH_BUCKET * max(1, -(-int(n) // MESH_BUCKET))


def _padded_model(prior_positions: np.ndarray, model: ClothModel, visible: np.ndarray):
    """The registration's mesh arrays padded to :data:`MESH_BUCKET` multiples: ``(prior (P', 3),
    visible (F',), (faces (F', 3), edges (E', 2), rest (E',), edge_mask (E',), particle_mask (P',)))``.
    Padded particles sit at the origin and belong to nothing; padded faces repeat face 0 (their
    samples duplicate its own) and are invisible; padded edges join particle 0 to itself, masked out."""
    p, f, e = prior_positions.shape[0], model.faces.shape[0], model.edges.shape[0]
    prior = np.zeros((_bucket(p), 3), np.float32)
    prior[:p] = prior_positions
    faces = np.repeat(np.asarray(model.faces[:1], np.int32), _bucket(f), axis=0)
    faces[:f] = model.faces
    vis = np.zeros(_bucket(f), np.float32)
    vis[:f] = visible
    edges = np.zeros((_bucket(e), 2), np.int32)
    edges[:e] = model.edges
    rest = np.ones(_bucket(e), np.float32)
    rest[:e] = model.rest_lengths
    edge_mask = np.zeros(_bucket(e), np.float32)
    edge_mask[:e] = 1.0
    particle_mask = np.zeros(_bucket(p), np.float32)
    particle_mask[:p] = 1.0
    arrays = tuple(jnp.asarray(a) for a in (faces, edges, rest, edge_mask, particle_mask))
    return jnp.asarray(prior), jnp.asarray(vis), arrays


def anchor_capacity(num_anchors: int) -> int:
    """Padded anchor count of the compiled registration: the next power of two >= ``num_anchors``,
    at least :data:`MIN_ANCHOR_CAPACITY` (so grasp anchors, dense anchors or none share one program)."""
    return max(MIN_ANCHOR_CAPACITY, 1 << max(int(num_anchors) - 1, 0).bit_length())


def correct(
    prior_positions: np.ndarray,
    observed_points: np.ndarray,
    model: ClothModel,
    config: TrackerConfig = TrackerConfig(),
    rng: np.random.Generator | None = None,
    anchors: np.ndarray | None = None,
    anchor_targets: np.ndarray | None = None,
    anchor_weights: np.ndarray | None = None,
    visible_faces: np.ndarray | None = None,
) -> Correction:
    """Register the belief ``prior_positions (P, 3)`` [m] to ``observed_points (N, 3)`` [m].

    Args:
      prior_positions: predicted cloth particle positions (the belief before the correction).
      observed_points: the segmented deformable cloud of this frame (world frame).
      model: the cloth's mesh and rest lengths.
      config: observer options.
      rng: picks the ``max_points`` subset when more points are observed (seeded by the caller).
      anchors, anchor_targets, anchor_weights: optional ``(K,)`` particle ids, ``(K, 3)`` [m]
        matched positions (for instance from the dense model) and ``(K,)`` confidences in [0, 1].
      visible_faces: ``(F,)`` bool, the faces the cameras should see on the prior (see
        :func:`visible_faces`); ``None`` switches the model -> observation term off.

    Returns:
      A :class:`Correction`. Raises :class:`TrackingError` when fewer than ``config.min_points``
      points are observed or the result is not finite.
    """
    obs = np.asarray(observed_points, np.float32).reshape(-1, 3)
    obs = obs[np.all(np.isfinite(obs), axis=1)]
    if obs.shape[0] < config.min_points:
        raise TrackingError(
            f"only {obs.shape[0]} deformable points observed (need {config.min_points}): "
            "is the cloth out of view or fully occluded?"
        )
    if obs.shape[0] > config.max_points:
        rng = rng or np.random.default_rng(0)
        obs = obs[rng.choice(obs.shape[0], config.max_points, replace=False)]
    n = obs.shape[0]
    padded = np.zeros((config.max_points, 3), np.float32)
    padded[:n] = obs
    mask = np.zeros(config.max_points, np.float32)
    mask[:n] = 1.0
    # anchors padded with zero-weight rows to a fixed capacity: one compiled program for any count
    num_anchors = 0 if anchors is None else len(anchors)
    capacity = anchor_capacity(num_anchors)
    padded_anchors = np.zeros(capacity, np.int32)
    padded_targets = np.zeros((capacity, 3), np.float32)
    padded_weights = np.zeros(capacity, np.float32)
    if num_anchors:
        padded_anchors[:num_anchors] = np.asarray(anchors, np.int32).reshape(-1)
        padded_targets[:num_anchors] = np.asarray(anchor_targets, np.float32).reshape(-1, 3)
        padded_weights[:num_anchors] = np.asarray(anchor_weights, np.float32).reshape(-1)
    if visible_faces is None:
        visible_faces = np.zeros(model.faces.shape[0], bool)
    visible_faces = np.asarray(visible_faces, bool)
    if visible_faces.shape != (model.faces.shape[0],):
        raise ValueError(f"visible_faces must have shape ({model.faces.shape[0]},), got {visible_faces.shape}")
    # the compiled registration depends on the energy's options only: one program for every caller
    config = dataclasses.replace(config, dense="off", w_dense=0.0, keypoints="dense")
    prior_positions = np.asarray(prior_positions, np.float32)
    num_particles = prior_positions.shape[0]
    prior, visible, model_arrays = _padded_model(prior_positions, model, visible_faces)
    args = (
        prior,
        jnp.asarray(padded),
        jnp.asarray(mask),
        visible,
        jnp.asarray(padded_anchors),
        jnp.asarray(padded_targets),
        jnp.asarray(padded_weights),
        model_arrays,
    )
    e0, data_prior = _prior_energy(*args, config)
    prior_distance = float(np.sqrt(max(float(data_prior), 0.0)))
    # innovation gate: a prediction that already explains the cloud within the sensor noise is kept
    # (re-fitting it would only move particles by noise and push the cloth out of equilibrium); the
    # iterations run only when it does not
    if prior_distance <= config.innovation_gate:
        return Correction(
            positions=np.asarray(prior_positions, np.float32),
            num_observed=int(n),
            energy_before=float(e0),
            energy_after=float(e0),
            mean_surface_distance_m=prior_distance,
            prior_surface_distance_m=prior_distance,
            prediction_accepted=True,
        )
    q, e0, e1, data = _correct(*args, config)
    q = np.asarray(q)[:num_particles]
    if not np.all(np.isfinite(q)):
        raise TrackingError("state estimate is not finite (diverged); lower tracker.learning_rate")
    return Correction(
        positions=q,
        num_observed=int(n),
        energy_before=float(e0),
        energy_after=float(e1),
        mean_surface_distance_m=float(np.sqrt(max(float(data), 0.0))),
        prior_surface_distance_m=prior_distance,
        prediction_accepted=False,
    )


def visible_faces(cameras, cloth_positions: np.ndarray, faces: np.ndarray, occluders=()) -> np.ndarray:
    """``(F,)`` bool: cloth faces hit by at least one camera pixel when the cloth is at
    ``cloth_positions (P, 3)`` [m], with ``occluders`` (:class:`smdjax.observe.SceneMesh`, for instance
    the rigid body at the robot's own pose) in front of it.

    Only faces whose outward normal faces a camera can be seen by it (back faces are culled): the
    two layers of a flat bag coincide in the simulator, and the lower layer's faces (normals down)
    must not count as seen where a ray happens to hit them first."""
    from . import observe

    q = np.asarray(cloth_positions, np.float64)
    faces = np.asarray(faces)
    tri = q[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centroids = tri.mean(axis=1)
    seen = np.zeros(len(faces), bool)
    for cam in cameras:
        front = np.flatnonzero(np.sum(normals * (np.asarray(cam.position) - centroids), axis=1) > 0.0)
        if not front.size:
            continue
        cloth = observe.SceneMesh(q, faces[front], observe.DEFORMABLE_ID, "belief")
        r = observe.render(dataclasses.replace(cam, depth_noise_std=0.0), [cloth, *occluders])
        hit = (r.mesh_index == 0) & (r.object_id == observe.DEFORMABLE_ID)
        seen[front[np.unique(r.triangle_id[hit])]] = True
    return seen


def visible_particles(cameras, cloth_positions: np.ndarray, faces: np.ndarray, occluders=()) -> np.ndarray:
    """``(P,)`` bool: particles of at least one face the cameras see (:func:`visible_faces`)."""
    faces = np.asarray(faces)
    seen = np.zeros(np.asarray(cloth_positions).shape[0], bool)
    seen[faces[visible_faces(cameras, cloth_positions, faces, occluders)].ravel()] = True
    return seen


def fit_loose_particles(
    prior_centres: np.ndarray, observed_points: np.ndarray, radius: float, iterations: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """Re-estimate loose spherical pieces (peanuts) from their observed surface points.

    Each piece's centre starts at its predicted position ``prior_centres (L, 3)`` [m] and is moved by
    Gauss-Newton on ``sum_i (|p_i - c| - radius)^2`` over the observed points ``(N, 3)`` within
    ``2 * radius`` of the prediction. Pieces with fewer than 3 such points keep the prediction.

    Returns:
      ``(centres (L, 3) [m], observed (L,) bool)``: which pieces were corrected.
    """
    c = np.asarray(prior_centres, np.float64).copy()
    pts = np.asarray(observed_points, np.float64).reshape(-1, 3)
    if c.shape[0] == 0 or pts.shape[0] == 0:
        return c, np.zeros(c.shape[0], bool)
    near = np.linalg.norm(pts[None] - c[:, None], axis=-1) < 2.0 * radius  # (L, N), fixed at the prior
    observed = near.sum(1) >= 3
    for _ in range(iterations):
        diff = c[:, None] - pts[None]  # (L, N, 3)
        dist = np.linalg.norm(diff, axis=-1) + 1e-12
        r = (dist - radius) * near
        jac = diff / dist[..., None] * near[..., None]  # d|c - p| / dc
        jtj = np.einsum("lni,lnj->lij", jac, jac) + 1e-9 * np.eye(3)
        jtr = np.einsum("lni,ln->li", jac, r)
        step = np.linalg.solve(jtj, jtr[..., None])[..., 0]
        c = np.where(observed[:, None], c - step, c)
    return c, observed


@dataclasses.dataclass
class Observer:
    """The agent's registration of its belief to percepts: cameras + its cloth model + seeded subsampling.

    ``estimate(prior_q, clouds, rigid_pose, anchors...)`` turns the belief's prediction
    ``prior_q (P_total, 3)`` into a corrected belief using the observed clouds only
    (``{"deformable": (N, 3), "loose": (M, 3), ...}``, e.g. :attr:`smdjax.interface.Percept.clouds`).
    Loose pieces (peanuts) are re-fitted as spheres. ``timing`` accumulates the wall time of each
    part (:meth:`timing_report`); call :meth:`finish` at the end of an episode.
    """

    scene: object
    cameras: tuple
    config: TrackerConfig
    seed: int = 0
    # the C_dense model for ``dense != "off"``: a function returning it (default: the committed checkpoint)
    dense_model: object = None

    def __post_init__(self):
        if self.config.dense not in ("off", "report", "anchor"):
            raise ValueError(f"tracker.dense must be 'off', 'report' or 'anchor', got {self.config.dense!r}")
        if self.config.keypoints not in ("dense", "generic"):
            raise ValueError(f"tracker.keypoints must be 'dense' or 'generic', got {self.config.keypoints!r}")
        self.model = ClothModel.from_cloth(self.scene.cloth)
        self.rng = np.random.default_rng(self.seed)
        self.dense_tracker = None
        self.dense_particles = np.zeros(0, np.int32)
        self.dense_visible = np.zeros(0, bool)
        self._dense_worker = None
        self._dense_started = None
        self.timing: dict[str, float] = {}  # wall time [s] per part (see :meth:`timed`), for the summary
        self.timing_calls: dict[str, int] = {}

    @contextlib.contextmanager
    def timed(self, part: str):
        """Add the wall time of the ``with`` block to ``timing[part]`` [s] (results must be synchronous)."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.timing[part] = self.timing.get(part, 0.0) + time.perf_counter() - start
            self.timing_calls[part] = self.timing_calls.get(part, 0) + 1

    def timing_report(self) -> dict:
        """``{part: seconds, ..., "total": seconds, "calls": {part: count}, "background": {part: seconds}}``
        of the observer's work so far. ``total`` is the closed loop's wait for the observer (parts
        ``visibility``, ``registration``, ``dense_load``, ``dense_embed``, ``dense_wait``,
        ``loose_fit``, and the pipeline's ``belief_rollout``); ``background`` is the work of the dense
        report's worker thread, overlapped with the closed loop."""
        fore = {k: v for k, v in self.timing.items() if not k.startswith(BACKGROUND)}
        report: dict = {k: round(v, 3) for k, v in sorted(fore.items())}
        report["total"] = round(sum(fore.values()), 3)
        report["calls"] = dict(sorted(self.timing_calls.items()))
        report["background"] = {
            k[len(BACKGROUND) :]: round(v, 3) for k, v in sorted(self.timing.items()) if k.startswith(BACKGROUND)
        }
        return report

    def start_dense(self, clouds: dict, keypoint_particles: np.ndarray, belief_q: np.ndarray) -> None:
        """Embed the first observed deformable cloud with the keypoints' belief positions on it.

        Only keypoints on faces the cameras see at that moment, and see again later, anchor the
        belief (a hidden keypoint's embedding is the visible surface's in front of it)."""
        if self.config.dense == "off":
            return
        self.dense_particles = np.asarray(keypoint_particles, np.int32)
        n_cloth = self.scene.cloth.num_particles
        with self.timed("visibility"):
            on_seen = visible_particles(self.cameras, belief_q[:n_cloth], self.model.faces)
        self.dense_visible = on_seen[self.dense_particles]
        reference = (np.array(clouds["deformable"], np.float32), np.array(belief_q[self.dense_particles], np.float32))
        if self.config.dense == "report":
            # The report never feeds back into the belief: the model is loaded, compiled (~5-10 s of
            # XLA, which runs without the GIL) and run on one worker thread, in call order, while the
            # closed loop goes on; :meth:`finish` waits for it.
            self._dense_worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="smdjax-dense-report")
            self._dense_started = self._dense_worker.submit(self._make_dense_tracker, *reference, BACKGROUND)
        else:
            self._make_dense_tracker(*reference)

    def _make_dense_tracker(self, points: np.ndarray, keypoints: np.ndarray, prefix: str = "") -> None:
        if self.config.keypoints == "generic":
            from .features import GenericKeypointTracker

            with self.timed(prefix + "dense_embed"):
                self.dense_tracker = GenericKeypointTracker(points, keypoints)
            return
        from .dense import KeypointTracker, load_model

        with self.timed(prefix + "dense_load"):
            model = self.dense_model() if self.dense_model is not None else load_model()
        with self.timed(prefix + "dense_embed"):
            self.dense_tracker = KeypointTracker(model, points, keypoints)

    def _dense_report(self, points: np.ndarray, prefix: str = ""):
        """``({"dense_positions": (K, 3) [m], "dense_low_confidence": int}, KeypointMatch)`` on ``points``."""
        with self.timed(prefix + "dense_embed"):
            match = self.dense_tracker(points)
        return {
            "dense_positions": np.asarray(match.positions),
            "dense_low_confidence": int(match.low_confidence.sum()),
        }, match

    def finish(self) -> None:
        """Wait for the dense reports still running in the background (``tracker.dense = report``)."""
        if self._dense_worker is not None:
            with self.timed("dense_wait"):
                self._dense_worker.shutdown(wait=True)
            self._dense_worker = None
            self._dense_started.result()  # a failure to build the tracker is raised here, with its cause

    def estimate(
        self,
        prior_q: np.ndarray,
        clouds: dict,
        rigid_pose: np.ndarray,
        anchors: np.ndarray | None = None,
        anchor_targets: np.ndarray | None = None,
        anchor_weights: np.ndarray | None = None,
    ) -> tuple[np.ndarray, dict]:
        """Corrected belief ``(P_total, 3)`` [m] and diagnostics from the prediction and the clouds."""
        from . import observe

        n_cloth = self.scene.cloth.num_particles
        prior_q = np.asarray(prior_q, np.float32)
        dense_info = {}
        if self._dense_worker is not None:  # report mode: computed in the background, see :meth:`finish`
            cloud = np.array(clouds["deformable"], np.float32)
            dense_info = {"dense_pending": self._dense_worker.submit(lambda: self._dense_report(cloud, BACKGROUND)[0])}
        elif self.dense_tracker is not None:
            dense_info, match = self._dense_report(clouds["deformable"])
            if self.config.dense == "anchor":
                # only keypoints the cameras see now can be matched by their appearance (a hidden one's
                # match is the visible surface in front of it)
                with self.timed("visibility"):
                    rigid = observe.rigid_mesh(self.scene, rigid_pose)
                    seen = visible_particles(self.cameras, prior_q[:n_cloth], self.model.faces, occluders=[rigid])
                visible = self.dense_visible & seen[self.dense_particles]  # seen at the start and now
                weights = self.config.w_dense * np.clip(match.confidence, 0, 1) * (~match.low_confidence) * visible
                anchors = np.concatenate([np.zeros(0, np.int32) if anchors is None else anchors, self.dense_particles])
                anchor_targets = np.concatenate(
                    [np.zeros((0, 3)) if anchor_targets is None else anchor_targets, match.positions]
                )
                anchor_weights = np.concatenate([np.zeros(0) if anchor_weights is None else anchor_weights, weights])
        visible = None  # the model -> observation term is off (w_model = 0): its ray casts are not needed
        if self.config.w_model > 0:
            with self.timed("visibility"):
                rigid = observe.rigid_mesh(self.scene, rigid_pose)  # own tool at the robot's own pose
                visible = visible_faces(self.cameras, prior_q[:n_cloth], self.model.faces, occluders=[rigid])
        with self.timed("registration"):
            corr = correct(
                prior_q[:n_cloth],
                clouds["deformable"],
                self.model,
                self.config,
                rng=self.rng,
                anchors=anchors,
                anchor_targets=anchor_targets,
                anchor_weights=anchor_weights,
                visible_faces=visible,
            )
        q = prior_q.copy()
        q[:n_cloth] = corr.positions
        info = {
            "observed_deformable_points": corr.num_observed,
            "prior_surface_distance_m": corr.prior_surface_distance_m,
            "surface_distance_m": corr.mean_surface_distance_m,
            "prediction_accepted": corr.prediction_accepted,
            **dense_info,
        }
        if q.shape[0] > n_cloth:
            with self.timed("loose_fit"):
                loose, seen = fit_loose_particles(q[n_cloth:], clouds["loose"], float(self.scene.loose_radius))
            q[n_cloth:] = loose
            info["loose_pieces_observed"] = int(seen.sum())
        return q, info
