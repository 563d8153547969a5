"""Keypoint tracking error of the dense model along the racket task's demonstration rollout.

Input: rollouts saved by ``experiments/dense_racket_rollout.py`` (Newton simulation of the
scripted demonstration: the opening's top layer lifted 12 cm, then the racket inserted). Every
frame is observed by the task cameras (:func:`smdjax.observe.default_cameras`, 96x72, 2 mm depth
noise, the racket occluding the bag) and only the bag's points are kept. The skeleton keypoints
(``instance.deformable_skeleton``, 2 layers x 5 x 4) are placed on frame 0 at their true positions;
:class:`smdjax.dense.KeypointTracker` tracks them into every later frame, and the error is the
distance [m] to their true simulated positions. Reported: all keypoints, the keypoints visible
in that frame (a noise-free observed point within 1 cm), the "static" baseline (keypoints left
at their frame-0 positions) and the lower bound "nearest observed point" (distance of the true
keypoint to the closest observed point). With ``--transfer`` the reference is frame 0 of another
seed's rollout (another racket and bag size): transfer to a novel object.

    python experiments/eval_dense_tracking.py ROLLOUT.npz [--transfer OTHER.npz] [--checkpoint DIR]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def quat_rotate(q, v):
    u, w = q[:3], q[3]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def observe_frame(roll, f: int, seed: int):
    """Observed bag points ``(M, 3)`` and their noise-free positions at frame ``f``."""
    from smdjax import observe as obs

    q = roll["particle_trajectory"][f]
    pose = roll["rigid_poses"][f]
    rigid = quat_rotate(pose[3:], roll["rigid_vertices"]) + pose[:3]
    meshes = [
        obs.SceneMesh(rigid, roll["rigid_faces"], obs.RIGID_ID, "rigid"),
        obs.SceneMesh(q, roll["faces"], obs.DEFORMABLE_ID, "bag"),
    ]
    ob = obs.observe(obs.default_cameras(), meshes, np.random.default_rng([seed, f])).object_cloud(obs.DEFORMABLE_ID)
    return ob.points.astype(np.float32), ob.true_points(meshes).astype(np.float32)


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("rollout", type=Path)
    p.add_argument("--transfer", type=Path, default=None, help="reference rollout (frame 0) of another object")
    p.add_argument("--checkpoint", default="default")
    p.add_argument("--refine-k", type=int, nargs="*", default=[1, 8])
    p.add_argument("--output", type=Path, default=None)
    p.add_argument("--no-hidden-offset", action="store_true", help="put hidden keypoints on the visible surface")
    args = p.parse_args()
    from smdjax.dense import KeypointTracker, load_model

    model = load_model(args.checkpoint)
    roll = dict(np.load(args.rollout))
    ref_roll = dict(np.load(args.transfer)) if args.transfer else roll
    sk = roll["skeleton"]
    ref_pts, _ = observe_frame(ref_roll, 0, 1000)
    ref_kp = ref_roll["particle_trajectory"][0][ref_roll["skeleton"]]
    frames = range(roll["particle_trajectory"].shape[0])
    obs_frames = [observe_frame(roll, f, 0) for f in frames]
    out = {"rollout": str(args.rollout), "reference": str(args.transfer or args.rollout), "points": []}
    for k in args.refine_k:
        tracker = KeypointTracker(model, ref_pts, ref_kp, refine_k=k, hidden_offset=not args.no_hidden_offset)
        errs, vis, static, lower, conf, times = [], [], [], [], [], []
        for f in frames:
            pts, true_pts = obs_frames[f]
            gt = roll["particle_trajectory"][f][sk]
            t = time.perf_counter()
            res = tracker(pts)
            times.append(time.perf_counter() - t)
            errs.append(np.linalg.norm(res.positions - gt, axis=1))
            d = np.linalg.norm(true_pts[None] - gt[:, None], axis=-1).min(axis=1)
            vis.append(d < 0.01)
            lower.append(np.linalg.norm(pts[None] - gt[:, None], axis=-1).min(axis=1))
            static.append(np.linalg.norm(roll["particle_trajectory"][0][sk] - gt, axis=1))
            conf.append(res.confidence)
        e, v, s, lb = (np.stack(x) for x in (errs, vis, static, lower))
        later = slice(1, None)
        row = {
            "refine_k": k,
            "hidden_offset": not args.no_hidden_offset,
            "hidden_in_reference": int(tracker.hidden.sum()),
            "mean_error_m": float(e[later].mean()),
            "median_error_m": float(np.median(e[later])),
            "mean_error_visible_m": float(e[later][v[later]].mean()),
            "final_frame_mean_error_m": float(e[-1].mean()),
            "final_frame_visible_error_m": float(e[-1][v[-1]].mean()) if v[-1].any() else float("nan"),
            "static_baseline_mean_m": float(s[later].mean()),
            "static_baseline_visible_m": float(s[later][v[later]].mean()),
            "nearest_observed_point_mean_m": float(lb[later].mean()),
            "visible_share": float(v[later].mean()),
            "mean_confidence": float(np.mean(conf)),
            "median_call_ms": 1000 * float(np.median(times[1:])),
            "cloud_points": int(np.median([o[0].shape[0] for o in obs_frames])),
            "per_frame_mean_error_m": [float(x) for x in e.mean(axis=1)],
        }
        out["points"].append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "per_frame_mean_error_m"}))
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
