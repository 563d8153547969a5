"""Estimators the agent builds its model of the scene with, from observed clouds only.

The agent knows the task family (a racket bag is a two-layer pocket, a scoop a tray with walls) and
the family's layout prior (the nominal heading of the deformable), never the instance. These
functions turn segmented partial clouds into the quantities its own model is assembled from:

* :func:`planar_box`: centre, heading and extents of a flat object on the table (minimum-area
  rectangle of the cloud's footprint, headings searched around the family's nominal heading);
* :func:`body_cloud`: a held tool's observed points in the tool's frame, accumulated over percepts;
* :func:`extent_box`: robust bounding box of a cloud;
* :func:`register_rigid`: the pose of a known point set in a partial cloud (point-to-point ICP from
  the observed points to the model, a few initial headings);
* :func:`sphere_centres`: the centres of loose spheres (peanuts) of a known radius;
* :func:`fit_cloth`: a cloth model placed at its estimated pose and registered non-rigidly to the
  observed cloud (the tracker's registration, :func:`smdjax.tracking.correct`, with more iterations
  and a weaker prior, since the placed template is a coarse guess).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import geometry_np
from .geometry_np import pose_compose, pose_inverse


def _yaw_quat(yaw: float) -> np.ndarray:
    """xyzw quaternion of a rotation by ``yaw`` [rad] about +z."""
    return geometry_np.quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), float(yaw))


class PerceptionError(ValueError):
    """The clouds cannot support the estimate (too few points of an object)."""


def _require(points: np.ndarray, minimum: int, what: str) -> np.ndarray:
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] < minimum:
        raise PerceptionError(f"{what}: {pts.shape[0]} points observed, need at least {minimum}")
    return pts


@dataclasses.dataclass(frozen=True)
class PlanarBox:
    """A flat object's footprint: ``centre (2,)`` [m], ``yaw`` [rad] of its +x axis, ``extent (2,)``
    [m] along its own x and y, and ``top`` [m] the height of its observed top surface."""

    centre: np.ndarray
    yaw: float
    extent: np.ndarray
    top: float

    def pose(self, z: float = 0.0) -> np.ndarray:
        """``(7,)`` pose of the box's centre at height ``z``, +x along the heading."""
        return np.concatenate([[self.centre[0], self.centre[1], z], _yaw_quat(self.yaw)])

    def back_pose(self) -> np.ndarray:
        """``(7,)`` pose at the middle of the box's -x edge on the table, +x along the heading (the
        frame of a family whose object starts at x = 0: a bag's closed end, a shirt's hem)."""
        back = self.centre - 0.5 * self.extent[0] * np.array([np.cos(self.yaw), np.sin(self.yaw)])
        return np.concatenate([[back[0], back[1], 0.0], _yaw_quat(self.yaw)])


def planar_box(
    points: np.ndarray,
    prior_yaw: float = 0.0,
    window_deg: float = 25.0,
    step_deg: float = 0.5,
    trim: float = 0.01,
) -> PlanarBox:
    """Minimum-area rectangle of the footprint of ``points (N, 3)`` [m], heading within
    ``window_deg`` of ``prior_yaw`` [rad] (the family's nominal heading resolves the rectangle's
    90-degree ambiguity and which end is +x). ``trim`` is the share of points dropped at each side
    (noise and stray points)."""
    pts = _require(points, 20, "planar_box")
    xy = pts[:, :2]
    best = None
    for deg in np.arange(-window_deg, window_deg + 1e-9, step_deg):
        yaw = prior_yaw + np.deg2rad(deg)
        c, s = np.cos(yaw), np.sin(yaw)
        local = xy @ np.array([[c, -s], [s, c]])  # coordinates along (x', y')
        lo, hi = np.quantile(local, trim, axis=0), np.quantile(local, 1.0 - trim, axis=0)
        area = float(np.prod(hi - lo))
        if best is None or area < best[0] - 1e-12:
            best = (area, yaw, lo, hi)
    _, yaw, lo, hi = best
    c, s = np.cos(yaw), np.sin(yaw)
    mid = 0.5 * (lo + hi)
    centre = np.array([c * mid[0] - s * mid[1], s * mid[0] + c * mid[1]])
    return PlanarBox(centre=centre, yaw=float(yaw), extent=hi - lo, top=float(np.quantile(pts[:, 2], 0.95)))


def extent_box(points: np.ndarray, trim: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """Robust axis-aligned bounds ``(lo (3,), hi (3,))`` [m] of ``points (N, 3)``."""
    pts = _require(points, 10, "extent_box")
    return np.quantile(pts, trim, axis=0), np.quantile(pts, 1.0 - trim, axis=0)


def body_cloud(percepts, poses=None, max_points: int = 4000, seed: int = 0) -> np.ndarray:
    """The tool's observed points in its own frame, ``(N, 3)`` [m], accumulated over ``percepts``.

    Args:
      percepts: :class:`smdjax.world.Percept` records.
      poses: ``(len(percepts), 7)`` the tool's pose at each percept; default: each percept's
        ``tool_pose`` (robot B's hand, i.e. the tool's frame while held).
      max_points: random subset size (seeded) of the accumulated cloud.
    """
    chunks = []
    for i, p in enumerate(percepts):
        pose = np.asarray(p.tool_pose if poses is None else poses[i], np.float64)
        pts = np.asarray(p.clouds["rigid"], np.float64).reshape(-1, 3)
        if pts.shape[0]:
            chunks.append(geometry_np.transform_points(pose_inverse(pose), pts))
    cloud = _require(np.concatenate(chunks) if chunks else np.zeros((0, 3)), 20, "tool cloud")
    if cloud.shape[0] > max_points:
        cloud = cloud[np.random.default_rng(seed).choice(cloud.shape[0], max_points, replace=False)]
    return cloud


def nearest_points(query: np.ndarray, points: np.ndarray, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """``(index (Q,), distance (Q,) [m])`` of the nearest row of ``points (N, 3)`` for each row of ``query (Q, 3)``."""
    idx = np.empty(query.shape[0], np.int64)
    dist = np.empty(query.shape[0])
    p2 = (points**2).sum(1)
    for s in range(0, query.shape[0], chunk):
        q = query[s : s + chunk]
        d2 = (q**2).sum(1)[:, None] - 2.0 * q @ points.T + p2[None]
        idx[s : s + chunk] = np.argmin(d2, axis=1)
        dist[s : s + chunk] = np.sqrt(np.maximum(d2[np.arange(q.shape[0]), idx[s : s + chunk]], 0.0))
    return idx, dist


@dataclasses.dataclass(frozen=True)
class Registration:
    """Result of :func:`register_rigid`: ``pose (7,)`` of the model in the world, ``rms`` [m] of the
    observed points to the placed model (after trimming), ``inlier_share`` of points within
    ``inlier_distance``."""

    pose: np.ndarray
    rms: float
    inlier_share: float


def register_rigid(
    model_points: np.ndarray,
    observed: np.ndarray,
    initial_pose: np.ndarray,
    yaw_candidates_deg=(0.0,),
    iterations: int = 40,
    trim: float = 0.1,
    inlier_distance: float = 0.01,
) -> Registration:
    """Pose of ``model_points (N, 3)`` (body frame) that explains the partial cloud ``observed (M, 3)``.

    Point-to-point ICP from each observed point to its nearest model point (a partial view is a
    subset of the model, not the reverse), dropping the ``trim`` share of worst matches each
    iteration. Started from ``initial_pose`` turned about the world z axis through the cloud's
    centroid by each of ``yaw_candidates_deg``; the best final fit wins.
    """
    model = _require(model_points, 10, "register_rigid model")
    obs = _require(observed, 10, "register_rigid observation")
    centroid = obs.mean(0)
    best = None
    for deg in yaw_candidates_deg:
        turn = np.concatenate([[0.0, 0.0, 0.0], _yaw_quat(np.deg2rad(deg))])
        shift = np.concatenate([centroid, [0.0, 0.0, 0.0, 1.0]])
        pose = pose_compose(pose_compose(shift, turn), pose_compose(pose_inverse(shift), np.asarray(initial_pose)))
        # put the model's centroid where the observed one is before the first iteration
        placed = geometry_np.transform_points(pose, model)
        pose = pose_compose(np.concatenate([centroid - placed.mean(0), [0, 0, 0, 1.0]]), pose)
        for _ in range(iterations):
            world_model = geometry_np.transform_points(pose, model)
            idx, dist = nearest_points(obs, world_model)
            keep = dist <= np.quantile(dist, 1.0 - trim)
            pose = pose_compose(geometry_np.fit_rigid_transform(world_model[idx[keep]], obs[keep]), pose)
        _, dist = nearest_points(obs, geometry_np.transform_points(pose, model))
        keep = dist <= np.quantile(dist, 1.0 - trim)
        rms = float(np.sqrt(np.mean(dist[keep] ** 2)))
        # a clearly better fit only: a symmetric tool (a book) fits equally well turned by 180 degrees,
        # and the first candidate (the prior's heading) should win such ties
        if best is None or rms < 0.9 * best.rms:
            best = Registration(
                pose=pose.astype(np.float64), rms=rms, inlier_share=float(np.mean(dist <= inlier_distance))
            )
    return best


def sphere_centres(points: np.ndarray, radius: float, min_support: int = 4) -> np.ndarray:
    """Centres ``(L, 3)`` [m] of loose spheres of ``radius`` [m] seen as ``points (N, 3)``.

    Greedy: the highest unexplained point is the top of a sphere; its centre is fitted to the
    points within two radii (Gauss-Newton, :func:`smdjax.tracking.fit_loose_particles`) and the points
    it explains are removed; spheres supported by fewer than ``min_support`` points are dropped."""
    from .tracking import fit_loose_particles

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    remaining = np.ones(pts.shape[0], bool)
    centres = []
    while remaining.sum() >= min_support:
        cand = np.flatnonzero(remaining)
        top = cand[np.argmax(pts[cand, 2])]
        guess = pts[top] - np.array([0.0, 0.0, radius])
        centre, seen = fit_loose_particles(guess[None], pts[remaining], radius)
        centre = centre[0]
        explained = remaining & (np.linalg.norm(pts - centre, axis=1) <= 1.6 * radius)
        explained[top] = True
        if seen[0] and explained.sum() >= min_support:
            centres.append(centre)
        remaining &= ~explained
    return np.asarray(centres, np.float64).reshape(-1, 3)


def with_registered_cloth(model, observed: np.ndarray):
    """``model`` (a :class:`smdjax.tasks.base.TaskInstance`) with its cloth registered to the observed
    deformable cloud ``observed (N, 3)`` (:func:`fit_cloth` from its rest shape) as its initial state;
    loose particles keep their places."""
    import dataclasses

    scene = model.scene
    n = scene.cloth.num_particles
    fitted = fit_cloth(scene.cloth, scene.cloth.vertices, observed)
    q = np.concatenate([fitted, scene.rest_positions()[n:]]).astype(np.float32)
    return dataclasses.replace(model, scene=dataclasses.replace(scene, initial_particle_q=q))


def fit_cloth(cloth_spec, placed_q: np.ndarray, observed: np.ndarray, config=None, rounds: int = 3, rng=None):
    """A cloth model placed at its estimated pose (``placed_q (P, 3)`` [m], the model's rest shape
    moved there) registered non-rigidly to the observed deformable cloud ``observed (N, 3)``.

    ``rounds`` registrations with the tracker's options (``config``, a
    :class:`smdjax.tracking.TrackerConfig`), each one's result the next one's prior: the placed
    template is a coarse guess, so the prior that holds a prediction in place is relaxed this way
    (and the tracker's compiled registration is reused). Returns the particles ``(P, 3)`` [m]."""
    from .tracking import ClothModel, TrackerConfig, correct

    cfg = config or TrackerConfig()
    model = ClothModel.from_cloth(cloth_spec)
    q = np.asarray(placed_q, np.float32)
    for _ in range(int(rounds)):
        q = np.asarray(correct(q, observed, model, cfg, rng=rng).positions, np.float32)
    return q
