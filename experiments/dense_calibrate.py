"""Fit the keypoint-confidence calibration of a dense checkpoint on development seeds and store it.

    python experiments/dense_calibrate.py --checkpoint smdjax/dense/checkpoints/default --seeds 500 501

Transfers each task's demonstration skeleton (seed 0) to the development instances ``--seeds``
(< 1000, never the held-out ones) in their simulated states (smdjax.dense.sim_states, simulated
and cached if missing), fits :func:`smdjax.dense.calibration.fit_calibration` to "within 5% of
the diagonal", writes it into the checkpoint's model.json (``metadata.calibration``) and prints
the reliability table on the fit data.
"""

import argparse
import json

import numpy as np


def main():
    from smdjax.dense.keypoint_eval import HIDDEN_FROM
    from smdjax.dense.matching import HIDDEN_RULES

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--seeds", nargs="+", type=int, default=[500, 501])
    p.add_argument(
        "--hidden",
        default="surface",
        choices=HIDDEN_RULES,
        help="placement of keypoints hidden in the demonstration "
        "(transfer_keypoints(hidden=...)); the calibration holds for that placement",
    )
    p.add_argument("--hidden-from", default="cloud", choices=HIDDEN_FROM,
                   help="which demonstration keypoints count as hidden (KeypointEvalConfig.hidden_from)")  # fmt: skip
    p.add_argument("--yaw-views", nargs="*", type=float, default=[], metavar="DEG",
                   help="yaw views averaged in every embedding (embed_batch(yaw_views_deg=...))")  # fmt: skip
    p.add_argument("--views", default="episode", choices=("episode", "default"),
                   help="the cameras (KeypointEvalConfig.views)")  # fmt: skip
    p.add_argument("--voxel", type=float, default=0.0, metavar="M",
                   help="voxel filter edge [m] of the deformable's clouds (KeypointEvalConfig.voxel)")  # fmt: skip
    p.add_argument("--dry-run", action="store_true", help="fit and print, do not write model.json")
    a = p.parse_args()
    if any(s >= 1000 for s in a.seeds):
        raise SystemExit("calibration seeds must be development seeds (< 1000)")
    if not a.voxel >= 0:
        raise SystemExit(f"--voxel must be >= 0 [m] (0: no voxel filter), got {a.voxel}")
    from smdjax.dense import calibration as cal_lib
    from smdjax.dense import keypoint_eval as K
    from smdjax.dense import sim_states
    from smdjax.dense.checkpoint import load_model, update_metadata

    model = load_model(a.checkpoint)
    model.calibration = None
    cfg = K.KeypointEvalConfig(seeds=tuple(a.seeds), states_dir=str(sim_states.default_cache_dir()), hidden=a.hidden,
                               hidden_from=a.hidden_from, yaw_views_deg=tuple(a.yaw_views), views=a.views,
                               voxel=a.voxel)  # fmt: skip
    res = K.evaluate_keypoints(model, cfg)
    d = {k: np.concatenate([r["deformable"][k] for r in res.values()]) for k in ("score", "cycle", "spread", "hidden")}
    ok = np.concatenate([r["deformable"]["model"] <= 0.05 * r["deformable"]["diag"] for r in res.values()])
    x = cal_lib.features(d["score"], d["cycle"], d["spread"], d["hidden"], 1.0)
    cal = cal_lib.fit_calibration(x, ok)
    p_fit = 1.0 / (1.0 + np.exp(-(cal.bias + x @ np.asarray(cal.weights))))
    print(K.format_reliability(cal_lib.reliability_table(p_fit, ok), cal.threshold))
    record = {
        **cal.to_dict(),
        "fit_seeds": a.seeds,
        "hidden_rule": a.hidden,
        "hidden_from": a.hidden_from,
        "yaw_views_deg": a.yaw_views,
        "views": a.views,
        "voxel": a.voxel,
        "fit_keypoints": int(ok.size),
        "fit_share_correct": float(ok.mean()),
    }
    print(json.dumps(record, indent=2))
    if not a.dry_run:
        update_metadata(a.checkpoint, calibration=record)


if __name__ == "__main__":
    main()
