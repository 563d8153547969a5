"""NumPy twin of :mod:`smdjax.geometry`: the same SE(3) pose math for host-side code.

Scene generators, scripted demonstrations, success checks and the camera model run on the host
in float64 and must not pull JAX into their import; they use these functions. Names, layouts
and conventions are those of :mod:`smdjax.geometry` (poses ``[px, py, pz, qx, qy, qz, qw]``,
``x_w = R(q) x_b + p``, xyzw Hamilton quaternions), so a function here and its JAX namesake agree
to rounding. Differences, where host code needs them:

* :func:`pose_from` (and so :func:`pose_compose`, :func:`pose_inverse`) renormalises the
  quaternion, so long chains of scripted poses do not drift off the unit sphere;
* :func:`quat_from_axis_angle` normalises its axis;
* :func:`matrix_to_quat` does not fix the sign of ``w`` (``q`` and ``-q`` are the same rotation);
* :func:`kabsch` returns the rotation matrix and translation (fits that reuse the residuals need
  them); :func:`fit_rigid_transform` returns the pose like its JAX namesake.

Host-only: :func:`ray_triangle_distances` (the first hit of rays on a triangle soup).
"""

from __future__ import annotations

import numpy as np


def quat_multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product ``q1 * q2`` of ``(..., 4)`` xyzw quaternions (apply ``q2`` first)."""
    x1, y1, z1, w1 = np.moveaxis(np.asarray(q1), -1, 0)
    x2, y2, z2, w2 = np.moveaxis(np.asarray(q2), -1, 0)
    return np.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of unit quaternions ``(..., 4)``."""
    return np.asarray(q) * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)`` (float64, broadcasting)."""
    q = np.asarray(q, np.float64)
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_from_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """xyzw quaternion ``(4,)`` of a rotation of ``angle`` [rad] about ``axis (3,)`` (any length > 0)."""
    axis = np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([np.sin(0.5 * angle) * axis, [np.cos(0.5 * angle)]])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation matrix of one xyzw unit quaternion ``(4,)`` (columns: rotated axes)."""
    return np.stack([quat_rotate(q, e) for e in np.eye(3)], axis=1)


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit xyzw quaternion ``(4,)`` of a rotation matrix ``(3, 3)`` (Shepperd's branches)."""
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, (m[k, j] - m[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def pose_from(position: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Pose ``(7,)`` (float64) from a position ``(3,)`` [m] and an xyzw quaternion (renormalised)."""
    q = np.asarray(quat, np.float64)
    return np.concatenate([np.asarray(position, np.float64), q / np.linalg.norm(q)])


def pose_compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a * b`` for poses ``(7,)``: apply ``b`` then ``a``."""
    return pose_from(quat_rotate(a[3:], b[:3]) + a[:3], quat_multiply(a[3:], b[3:]))


def pose_inverse(a: np.ndarray) -> np.ndarray:
    """Inverse of a pose ``(7,)``."""
    q_inv = quat_conjugate(a[3:])
    return pose_from(-quat_rotate(q_inv, a[:3]), q_inv)


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World points ``(..., 3)`` [m] (float64) of body-frame ``points`` under ``pose (7,)``."""
    pose = np.asarray(pose, np.float64)
    return quat_rotate(pose[3:], np.asarray(points, np.float64)) + pose[:3]


def kabsch(body_points: np.ndarray, world_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid map ``x_w = R x_b + t`` of ``body_points (N, 3)`` onto ``world_points (N, 3)``.

    Returns ``(R (3, 3), t (3,) [m])``; reflections are excluded. Needs ``N >= 3`` non-collinear points.
    """
    a, b = np.asarray(body_points), np.asarray(world_points)
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cb - r @ ca


def fit_rigid_transform(body_points: np.ndarray, world_points: np.ndarray) -> np.ndarray:
    """Least-squares pose ``(7,)`` mapping ``body_points (N, 3)`` onto ``world_points (N, 3)`` (Kabsch)."""
    r, t = kabsch(body_points, world_points)
    return pose_from(t, matrix_to_quat(r))


def ray_triangle_distances(
    origins: np.ndarray, directions: np.ndarray, triangles: np.ndarray, chunk: int = 64
) -> np.ndarray:
    """Distance ``(N,)`` [m] along each ray ``origins (N, 3) + t directions (N, 3)`` (unit) to the
    nearest triangle of ``triangles (F, 3, 3)`` with t > 0 (Moeller-Trumbore); inf where none is hit."""
    a, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    out = np.full(len(origins), np.inf)
    for start in range(0, len(origins), chunk):
        o, d = origins[start : start + chunk, None, :], directions[start : start + chunk, None, :]
        p = np.cross(d, e2[None])
        det = np.einsum("nfk,fk->nf", p, e1)
        ok = np.abs(det) > 1e-18
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o - a[None]
        u = np.einsum("nfk,nfk->nf", s, p) * inv
        q = np.cross(s, e1[None])
        v = np.einsum("nk,nfk->nf", d[:, 0], q) * inv
        t = np.einsum("fk,nfk->nf", e2, q) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        out[start : start + chunk] = np.where(hit, t, np.inf).min(axis=1)
    return out


def voxel_downsample(points: np.ndarray, size: float) -> np.ndarray:
    """The centroid of the points in each occupied cube of edge ``size`` [m] (grid at the origin).

    Makes a fused cloud's density independent of the cameras that saw it (a close, fine view
    would otherwise put many times more points on its part of the object).

    Args:
      points: ``(N, 3)`` [m]; size: voxel edge [m], > 0.

    Returns:
      ``(M, 3)`` [m], ``M <= N``, in the order of the voxels' first points.
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if not size > 0:
        raise ValueError(f"voxel_downsample: size must be > 0 [m], got {size}")
    if points.shape[0] == 0:
        return points.copy()
    key = np.floor(points / size).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((first.size, 3))
    np.add.at(sums, inverse, points)
    centroids = sums / np.bincount(inverse, minlength=first.size)[:, None]
    return centroids[np.argsort(first)]


def voxel_representatives(points: np.ndarray, size: float) -> np.ndarray:
    """Indices of one point per occupied cube of edge ``size`` [m], the one nearest its cube's
    centroid (a voxel filter that keeps real, labelled points; :func:`voxel_downsample` returns the
    centroids themselves).

    Args:
      points: ``(N, 3)`` [m]; size: voxel edge [m], > 0.

    Returns:
      ``(M,)`` int indices into ``points``, increasing.
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if not size > 0:
        raise ValueError(f"voxel_representatives: size must be > 0 [m], got {size}")
    if points.shape[0] == 0:
        return np.zeros(0, np.int64)
    key = np.floor(points / size).astype(np.int64)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((counts.size, 3))
    np.add.at(sums, inverse, points)
    dist = np.linalg.norm(points - (sums / counts[:, None])[inverse], axis=1)
    order = np.lexsort((dist, inverse))  # by voxel, nearest first
    first = order[np.r_[True, inverse[order][1:] != inverse[order][:-1]]]
    return np.sort(first)
