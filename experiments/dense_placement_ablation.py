"""Placement ablation on development seeds: the keypoint's own best match vs the displacement of its
neighbourhood (what lets hidden bottom-layer keypoints follow the seen top layer).

    python experiments/dense_placement_ablation.py --seeds 500 --max-states 8

Prints, per task family, the share of skeleton keypoints within 5% of the diagonal for both
placements, split into keypoints seen and hidden in the demonstration's cloud.
"""

import argparse

import numpy as np


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", nargs="+", type=int, default=[500])
    p.add_argument("--max-states", type=int, default=8)
    a = p.parse_args()
    from smdjax import observe as obs_lib
    from smdjax.dense import keypoint_eval as K
    from smdjax.dense import sim_states
    from smdjax.dense.checkpoint import load_model
    from smdjax.dense.matching import HIDDEN_TOL, embed_batch, transfer_keypoints
    from smdjax.tasks import get_task

    model = load_model()
    cams = obs_lib.default_cameras()
    centres = np.asarray([c.position for c in cams], np.float32)
    print("| family | placement | all | seen in the demo | hidden in the demo |\n|---|---|---|---|---|")
    for task in sim_states.TASKS:
        rng = np.random.default_rng([0, sim_states.TASKS.index(task)])
        demo = get_task(task).build({}, 0)
        dq = demo.scene.initial_positions()
        src = K.observe_scene(demo, dq, np.asarray(demo.rigid_initial_pose), cams, rng)
        kp = dq[np.asarray(demo.deformable_skeleton)]
        hidden = np.linalg.norm(kp[:, None] - src[None], axis=-1).min(1) > HIDDEN_TOL
        ok = {"match": [], "displacement": []}
        for seed in a.seeds:
            inst = get_task(task).build({}, seed)
            st = K.load_eval_states(task, seed, sim_states.default_cache_dir())
            n = inst.scene.cloth.num_particles
            for i in K._state_subset(st["q"].shape[0], a.max_states):
                q = st["q"][i]
                cloud = K.observe_scene(inst, q, st["rigid_pose"][i], cams, rng)
                truth, diag = q[np.asarray(inst.deformable_skeleton)], np.linalg.norm(np.ptp(q[:n], 0))
                emb = embed_batch(model, [src, cloud], camera_centres=centres)
                for placement in ok:
                    r = transfer_keypoints(model, src, kp, cloud, warn=False, placement=placement, embeddings=emb)
                    ok[placement].append(np.linalg.norm(r.positions - truth, axis=1) <= 0.05 * diag)
        for placement, rows in ok.items():
            v = np.stack(rows)
            print(f"| {sim_states.TASK_FAMILY[task]} | {placement} | {v.mean():.2f} | {v[:, ~hidden].mean():.2f} | "
                  f"{v[:, hidden].mean() if hidden.any() else float('nan'):.2f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
