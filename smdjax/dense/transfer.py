"""One-shot transfer of the demonstration's deformable keypoints to a novel object through C_dense.

The demonstration's keypoints are positions on the demonstration object's observed cloud; on a
novel object (another shape of the family, or a user mesh) they are found by matching dense
embeddings (:func:`smdjax.dense.transfer_keypoints`) against the novel object's observed cloud,
then snapped to the novel object's particles (its known mesh, as the closed loop believes it).
A keypoint whose match has low confidence (score or cycle check, :class:`~smdjax.dense.KeypointMatch`)
falls back to the template particle when one is given, and that is reported::

    result = transfer_particles(model, demo_cloud, demo_keypoints, novel_cloud, novel_q, template)
    result.particles       # (K,) particle ids on the novel object
    result.record()        # JSON: confidences, fallbacks, error against a reference if given
"""

from __future__ import annotations

import dataclasses

import numpy as np

from smdjax.dense.matching import CYCLE_TOLERANCE, LOW_CONFIDENCE_THRESHOLD, KeypointMatch, transfer_keypoints

#: A transferred keypoint counts as correct within this fraction of the novel object's bounding-box
#: diagonal (the same criterion as the dense evaluation, docs/dense.md).
CORRECT_FRACTION_OF_DIAGONAL = 0.05
#: With a calibrated model, a keypoint falls back to the template when its confidence (probability
#: of being within 5% of the diagonal) is below this: more likely wrong than right. (The anchor
#: threshold of the calibration, which asks for 90% precision, is meant for the tracker.)
FALLBACK_CONFIDENCE = 0.5


class TransferError(ValueError):
    """The transfer's inputs cannot give a transfer (empty cloud, no keypoints, shape mismatch)."""


@dataclasses.dataclass(frozen=True)
class TransferResult:
    """Deformable keypoints transferred to a novel object.

    Attributes:
      particles: ``(K,)`` int32 particle ids on the novel object (after fallback).
      dense_particles: ``(K,)`` int32 the particles the dense match alone gave.
      match: the :class:`~smdjax.dense.KeypointMatch` on the novel cloud.
      used_fallback: ``(K,)`` bool, low-confidence keypoints replaced by the template particle.
      diagonal_m: bounding-box diagonal [m] of the novel object's particles.
    """

    particles: np.ndarray
    dense_particles: np.ndarray
    match: KeypointMatch
    used_fallback: np.ndarray
    diagonal_m: float

    def record(self, particle_q=None, reference_particles=None) -> dict:
        """JSON-serialisable summary; with ``particle_q (P, 3)`` [m] and ``reference_particles (K,)``
        (e.g. the template's ground-truth correspondences) also the dense keypoints' errors [m]."""
        out = {
            "method": "dense",
            "keypoints": int(self.particles.shape[0]),
            "low_confidence": int(self.match.low_confidence.sum()),
            "fallback_to_template": int(self.used_fallback.sum()),
            "confidence_min": float(self.match.confidence.min()),
            "confidence_mean": float(self.match.confidence.mean()),
        }
        if particle_q is not None and reference_particles is not None:
            q = np.asarray(particle_q, np.float64)
            ref = np.asarray(reference_particles, np.int64)
            dense_err = np.linalg.norm(q[self.dense_particles] - q[ref], axis=-1)
            used_err = np.linalg.norm(q[self.particles] - q[ref], axis=-1)
            tol = CORRECT_FRACTION_OF_DIAGONAL * self.diagonal_m
            out.update(
                dense_error_mean_m=float(dense_err.mean()),
                dense_error_max_m=float(dense_err.max()),
                dense_within_5pct_diagonal=float(np.mean(dense_err <= tol)),
                used_error_mean_m=float(used_err.mean()),
                diagonal_m=self.diagonal_m,
            )
        return out


def transfer_particles(
    model,
    source_cloud,
    source_keypoints,
    target_cloud,
    target_particle_q,
    fallback_particles=None,
    source_visible=None,
    target_visible=None,
    threshold: float = LOW_CONFIDENCE_THRESHOLD,
    cycle_tol: float = CYCLE_TOLERANCE,
    camera_centres=None,
) -> TransferResult:
    """Transfer keypoints from the demonstration object to the particles of a novel object.

    Args:
      model: dense model (:func:`smdjax.dense.load_model`).
      source_cloud: ``(N, 3)`` [m] observed cloud of the demonstration object.
      source_keypoints: ``(K, 3)`` [m] keypoint positions on the demonstration object.
      target_cloud: ``(M, 3)`` [m] observed cloud of the novel object.
      target_particle_q: ``(P, 3)`` [m] the novel object's particles (known mesh, believed state),
        onto which the matched points are snapped (nearest particle).
      fallback_particles: optional ``(K,)`` particle ids used where the match has low confidence
        (calibrated model: confidence below :data:`FALLBACK_CONFIDENCE` or score below ``threshold``).
      source_visible: optional ``(K,)`` bool, keypoint on a surface the cameras saw on the source.
      target_visible: optional ``(P,)`` bool, particle on a face the cameras see on the target.
        With both, a keypoint snaps only to particles of the same visibility: a cloud point lies
        on the seen surface, and a flat two-layer object (a bag) has a hidden particle under every
        seen one, millimetres away, so plain nearest-particle snapping picks a layer at random.
      threshold, cycle_tol: low-confidence criteria (:func:`smdjax.dense.transfer_keypoints`).
      camera_centres: optional ``(C, 3)`` [m] camera centres (world frame) for the model's normals.

    Returns:
      :class:`TransferResult`.
    """
    source_cloud = np.asarray(source_cloud, np.float32).reshape(-1, 3)
    target_cloud = np.asarray(target_cloud, np.float32).reshape(-1, 3)
    kps = np.asarray(source_keypoints, np.float32).reshape(-1, 3)
    q = np.asarray(target_particle_q, np.float32).reshape(-1, 3)
    for name, arr in (("source cloud", source_cloud), ("target cloud", target_cloud), ("keypoints", kps)):
        if arr.shape[0] == 0:
            raise TransferError(f"dense transfer: the {name} is empty")
        if not np.all(np.isfinite(arr)):
            raise TransferError(f"dense transfer: the {name} has non-finite values")
    if q.shape[0] == 0:
        raise TransferError("dense transfer: the novel object has no particles")
    match = transfer_keypoints(
        model, source_cloud, kps, target_cloud, threshold, cycle_tol, warn=False, camera_centres=camera_centres
    )
    d2 = ((match.positions[:, None, :] - q[None]) ** 2).sum(-1)
    if source_visible is not None and target_visible is not None:
        src_vis = np.asarray(source_visible, bool).reshape(-1)
        tgt_vis = np.asarray(target_visible, bool).reshape(-1)
        if src_vis.shape[0] != kps.shape[0] or tgt_vis.shape[0] != q.shape[0]:
            raise TransferError(
                f"dense transfer: visibility masks of shape {src_vis.shape} / {tgt_vis.shape} for "
                f"{kps.shape[0]} keypoints / {q.shape[0]} particles"
            )
        same = src_vis[:, None] == tgt_vis[None, :]
        same[~same.any(axis=1)] = True  # no particle of that visibility: any particle
        d2 = np.where(same, d2, np.inf)
    dense_particles = np.argmin(d2, axis=1).astype(np.int32)
    used_fallback = np.zeros(kps.shape[0], bool)
    particles = dense_particles.copy()
    if fallback_particles is not None:
        fallback = np.asarray(fallback_particles, np.int32).reshape(-1)
        if fallback.shape[0] != kps.shape[0]:
            raise TransferError(f"dense transfer: {fallback.shape[0]} fallback particles for {kps.shape[0]} keypoints")
        if getattr(model, "calibration", None) is None:
            used_fallback = np.asarray(match.low_confidence, bool)
        else:
            used_fallback = (match.confidence < FALLBACK_CONFIDENCE) | (match.score < threshold)
        particles = np.where(used_fallback, fallback, dense_particles).astype(np.int32)
    diagonal = float(np.linalg.norm(np.ptp(q, axis=0)))
    return TransferResult(particles, dense_particles, match, used_fallback, diagonal)
