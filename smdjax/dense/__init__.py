"""Dense correspondences (C_dense): a Flax NNX PointNet++ giving per-point unit-norm embeddings.

The correspondence score of two points is the dot product of their embeddings, in ``[-1, 1]``.
Trained by the project's own script (``experiments/train_dense.py``): a planar teacher on XY
projections of near-flat states, a 3D student distilled from it, then fine-tuned with the paper's
L_CD, L_CO and L_C2F (see ``docs/dense.md``). A small checkpoint ships with the package.

API used by the rest of smdjax::

    model = load_model()                                   # committed checkpoint
    emb = embed(model, points)                             # (N, 3) [m] -> (N, 64)
    embs = embed_batch(model, [points_a, points_b])        # one network call for several clouds
    idx, score = match(query_emb, target_points, target_emb)
    positions, confidence = track_keypoints(model, demo_points, demo_kp_idx, current_points)
    positions, confidence = transfer_keypoints(model, src_points, src_kp_xyz, target_points)
    tracker = KeypointTracker(model, ref_points, ref_kp_xyz)   # closed loop: embed the reference once
    positions, confidence = tracker(current_points)
    rigid.transfer_rigid_keypoints(src_tool_body, src_kp_body, tool_body)   # C_dense^r (scaled ICP)

The keypoint functions return a :class:`KeypointMatch` (it unpacks as ``positions, confidence``)
that also holds ``low_confidence`` flags (calibrated: see :mod:`smdjax.dense.calibration`); a
:class:`LowConfidenceWarning` is issued when any keypoint is flagged. Every function takes an
optional ``camera_centres (C, 3)`` [m] (orientation of the normals the model sees).
Importing this package does no work (no JAX compilation, no file access).
"""

from smdjax.dense.checkpoint import CheckpointError, load_model, save_model
from smdjax.dense.matching import (
    CYCLE_TOLERANCE,
    LOW_CONFIDENCE_THRESHOLD,
    KeypointMatch,
    KeypointTracker,
    LowConfidenceWarning,
    embed,
    embed_batch,
    match,
    track_keypoints,
    transfer_keypoints,
)
from smdjax.dense.network import NetworkConfig, PointNet2, make_network

__all__ = [
    "CYCLE_TOLERANCE",
    "LOW_CONFIDENCE_THRESHOLD",
    "CheckpointError",
    "KeypointMatch",
    "KeypointTracker",
    "LowConfidenceWarning",
    "NetworkConfig",
    "PointNet2",
    "embed",
    "embed_batch",
    "load_model",
    "make_network",
    "match",
    "save_model",
    "track_keypoints",
    "transfer_keypoints",
]
