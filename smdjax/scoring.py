"""After the episode: the truth judges what the agent believed (world side only).

:func:`score_episode` runs the task's success check on the world's final state and measures, with
the truth, how far the agent's keypoints were from where they should have been:

* **deformable keypoints**: a demonstration keypoint is a point on the demonstration object's
  surface. Its true counterpart on the execution object is the surface point with the same family
  template coordinates (the procedural families share a parametrisation, ``template`` of
  :class:`smdjax.scenes.cloth.ClothMesh``): the agent's belief at each logged frame is compared with
  that surface point's true position then. ``transfer_keypoint_error_mean_m`` is the error at the
  first frame (where the transfer put the keypoints), ``tracking_keypoint_error_mean_m`` the mean over
  the later frames (where the belief followed them).
* **rigid keypoints**: the counterpart of a demonstration tool keypoint is the point at the same
  normalised coordinates of the tools' true surface bounding boxes, on the new tool's surface; the
  agent's belief (its hand pose times its keypoint in the tool frame) is compared with that point
  at the tool's true pose.

:func:`failure_module` attributes a failed episode to the first module (in the pipeline's order)
whose error exceeds its threshold (:data:`DENSE_ERROR_THRESHOLD_M`, :data:`RIGID_ERROR_THRESHOLD_M`).
"""

from __future__ import annotations

import numpy as np

from .boundary import world_only
from .geometry_np import transform_points

#: A failed episode whose deformable keypoints (transferred at the start, or tracked at the end) are
#: off by more than this mean distance [m] is attributed to C_dense (module ``dense``).
DENSE_ERROR_THRESHOLD_M = 0.03
#: ... whose rigid keypoints at the end are off by more than this [m] to the rigid tracking.
RIGID_ERROR_THRESHOLD_M = 0.02
#: The error breakdown's modules, in the pipeline's order (the paper's appendix).
ERROR_MODULES = ("plan", "sparse", "dense", "rigid_tracking", "optimization", "other")


def closest_surface_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray):
    """Closest points on a triangle mesh: ``(triangle (K,), barycentric (K, 3), distance (K,) [m])``
    for ``points (K, 3)`` on the mesh ``vertices (V, 3)``, ``faces (F, 3)`` (exact point-triangle distance)."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]  # (F, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    out_t, out_b, out_d = [], [], []
    for p in np.asarray(points, np.float64).reshape(-1, 3):
        # project onto each triangle's plane, clamp the barycentric coordinates into the triangle
        ap = p - a
        d00, d01, d11 = (ab * ab).sum(1), (ab * ac).sum(1), (ac * ac).sum(1)
        d20, d21 = (ap * ab).sum(1), (ap * ac).sum(1)
        den = np.maximum(d00 * d11 - d01 * d01, 1e-18)
        v = (d11 * d20 - d01 * d21) / den
        w = (d00 * d21 - d01 * d20) / den
        bary = np.stack([1.0 - v - w, v, w], axis=1)
        inside = np.all(bary >= 0.0, axis=1)
        q = np.where(inside[:, None], bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c, np.nan)
        # outside: the closest point lies on an edge
        best_d = np.where(inside, np.linalg.norm(q - p, axis=1), np.inf)
        best_bary = bary.copy()
        for i, j in ((0, 1), (1, 2), (2, 0)):
            e0, e1 = tri[:, i], tri[:, j]
            seg = e1 - e0
            s = np.clip(((p - e0) * seg).sum(1) / np.maximum((seg * seg).sum(1), 1e-18), 0.0, 1.0)
            d = np.linalg.norm(e0 + s[:, None] * seg - p, axis=1)
            better = (d < best_d) & ~inside
            edge = np.zeros((tri.shape[0], 3))
            edge[:, i], edge[:, j] = 1.0 - s, s
            best_bary = np.where(better[:, None], edge, best_bary)
            best_d = np.where(better, d, best_d)
        k = int(np.argmin(best_d))
        out_t.append(k)
        out_b.append(best_bary[k])
        out_d.append(best_d[k])
    return np.asarray(out_t, np.int64), np.asarray(out_b), np.asarray(out_d)


def surface_positions(vertices: np.ndarray, faces: np.ndarray, triangles: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """``(K, 3)`` [m] the surface points ``(triangle, barycentric)`` on the mesh at ``vertices (V, 3)``."""
    corners = np.asarray(vertices, np.float64)[np.asarray(faces)[triangles]]  # (K, 3, 3)
    return np.einsum("kc,kcd->kd", bary, corners)


def _layer_faces(template: np.ndarray, faces: np.ndarray, layer: float) -> np.ndarray:
    """Face ids whose mean template depth coordinate is within 0.5 of ``layer`` (a bag's top or bottom)."""
    mean_w = np.asarray(template)[np.asarray(faces), 2].mean(axis=1)
    ids = np.flatnonzero(np.abs(mean_w - layer) < 0.5)
    return ids if ids.size else np.arange(len(faces))


def template_counterparts(demo, demo_q, novel, points: np.ndarray, layers: np.ndarray):
    """The execution object's surface points ``(triangle (K,), barycentric (K, 3))`` with the family
    template coordinates of the demonstration object's surface points nearest to ``points (K, 3)``
    [m] (on the layer ``layers (K,)``), the demonstration object at ``demo_q (P, 3)``."""
    d_faces, n_faces = np.asarray(demo.scene.cloth.faces), np.asarray(novel.scene.cloth.faces)
    d_tmpl, n_tmpl = np.asarray(demo.deformable_template), np.asarray(novel.deformable_template)
    uvw = []
    for p, layer in zip(np.asarray(points), np.asarray(layers)):
        ids = _layer_faces(d_tmpl, d_faces, layer)
        t, b, _ = closest_surface_points(demo_q, d_faces[ids], p[None])
        uvw.append(surface_positions(d_tmpl, d_faces[ids], t, b)[0])
    return template_surface_points(n_tmpl, n_faces, np.asarray(uvw).reshape(-1, 3), layers)


def template_surface_points(template: np.ndarray, faces: np.ndarray, coords: np.ndarray, layers: np.ndarray):
    """The surface points ``(triangle (K,), barycentric (K, 3))`` of a mesh with vertex template
    coordinates ``template (V, 3)`` and ``faces (F, 3)`` whose template coordinates are nearest (in the
    template's space) to ``coords (K, 3)``, each searched on the faces of its layer ``layers (K,)``."""
    tris, barys = [], []
    for uvw, layer in zip(np.asarray(coords), np.asarray(layers)):
        ids = _layer_faces(template, faces, layer)
        t, b, _ = closest_surface_points(template, np.asarray(faces)[ids], uvw[None])
        tris.append(ids[t[0]])
        barys.append(b[0])
    return np.asarray(tris, np.int64), np.asarray(barys).reshape(-1, 3)


def rigid_counterparts(demo_surface: np.ndarray, novel_surface: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(K, 3)`` [m] the new tool's surface samples at the normalised bounding-box coordinates of the
    demonstration tool's keypoints ``points (K, 3)`` (both in their tool frames)."""
    lo_s, hi_s = demo_surface.min(0), demo_surface.max(0)
    lo_t, hi_t = novel_surface.min(0), novel_surface.max(0)
    mapped = lo_t + (np.asarray(points) - lo_s) / np.maximum(hi_s - lo_s, 1e-9) * (hi_t - lo_t)
    d2 = ((mapped[:, None] - novel_surface[None]) ** 2).sum(-1)
    return novel_surface[np.argmin(d2, axis=1)]


def failure_module(success: bool, errors: dict, raised: str | None = None) -> str | None:
    """The module a failure is attributed to (``None`` on success); see the module docstring."""
    if raised is not None:
        return raised
    if success:
        return None
    dense = max(
        errors.get("transfer_keypoint_error_mean_m") or 0.0, errors.get("deformable_keypoint_error_final_m") or 0.0
    )
    if dense > DENSE_ERROR_THRESHOLD_M:
        return "dense"
    if (errors.get("rigid_keypoint_error_final_m") or 0.0) > RIGID_ERROR_THRESHOLD_M:
        return "rigid_tracking"
    return "optimization"


@world_only
def score_episode(world, demo_world, report: dict) -> dict:
    """The success check and the truth-scored keypoint errors of an episode (see the module docstring).

    Args:
      world: the execution :class:`~smdjax.world.World` after the episode.
      demo_world: the demonstration's world (its truth: the demonstration object at its first frame).
      report: the agent's report (:meth:`smdjax.agent.Agent.finish`): its keypoint log and the
        demonstration keypoints it believed.
    """
    truth, demo = world._truth, demo_world._truth
    instance, demo_inst = truth.instance, demo.instance
    trajectory = np.asarray(truth.trajectory)
    poses = np.asarray(truth.rigid_poses)
    final = truth.task.success(instance, trajectory[-1], poses[-1])
    n_cloth = instance.scene.cloth.num_particles
    faces = np.asarray(instance.scene.cloth.faces)
    demo_q0 = np.asarray(demo.demonstration.particle_trajectory[0])[: demo_inst.scene.cloth.num_particles]
    tris, barys = template_counterparts(
        demo_inst, demo_q0, instance, report["demo_deformable_start"], report["demo_deformable_layer"]
    )
    rigid_truth = rigid_counterparts(
        np.asarray(demo_inst.scene.rigid.surface_points), np.asarray(instance.scene.rigid.surface_points),
        report["demo_rigid_body"],
    )  # fmt: skip
    deform_err, rigid_err = [], []
    for entry in report["log"]:
        f = int(entry["frame"])
        true_kd = surface_positions(trajectory[f, :n_cloth], faces, tris, barys)
        deform_err.append(np.linalg.norm(entry["deformable"] - true_kd, axis=1))
        true_kr = transform_points(poses[f].astype(np.float64), rigid_truth)
        believed_kr = transform_points(entry["tool_pose"], entry["rigid_body"])
        rigid_err.append(np.linalg.norm(believed_kr - true_kr, axis=1))
    deform_err, rigid_err = np.asarray(deform_err), np.asarray(rigid_err)
    errors = {
        "transfer_keypoint_error_mean_m": float(deform_err[0].mean()),
        "tracking_keypoint_error_mean_m": float(deform_err[1:].mean()) if len(deform_err) > 1 else None,
        "deformable_keypoint_error_final_m": float(deform_err[-1].mean()),
        "rigid_keypoint_error_mean_m": float(rigid_err.mean()),
        "rigid_keypoint_error_final_m": float(rigid_err[-1].mean()),
        "keypoint_errors_per_frame": [
            {"frame": int(e["frame"]), "deformable_m": float(d.mean()), "rigid_m": float(r.mean())}
            for e, d, r in zip(report["log"], deform_err, rigid_err)
        ],
    }
    return {
        "success": bool(final.success),
        "success_reason": final.reason,
        "success_metrics": final.metrics,
        "physics_mismatch": {k: round(v - 1.0, 4) for k, v in truth.physics_factors.items()},
        "initial_deformation": instance.extras.get("initial_deformation"),
        **errors,
        "executed_trajectory": trajectory,
        "executed_poses": poses,
        "instance": instance,
    }
