"""Where the dense transfer loses: the embedding's matches or the placement (a privileged diagnosis).

    python experiments/dense_match_oracle.py --task peanuts --seeds 500 501 \
        [--checkpoint smdjax/dense/checkpoints/sim_gpu_offset --hidden offset --hidden-from mesh]

For each simulated state of the development instances ``--seeds`` (< 1000) the demonstration's
skeleton keypoints are transferred twice: by the model (``transfer_keypoints`` with the options
given) and with **perfect matches** (privileged: every demonstration point matched to the target
point nearest to its true counterpart, ``smdjax.scoring.template_counterparts``; the same
displacement placement, no hidden rule). Prints, per state kind, the share within 5% of the
diagonal for both, split into the keypoints the demonstration's cameras see and those under
another layer of its cloth (``smdjax.observe.hidden_by_surface``), and the share whose nearest
observed target point lies within 5% (what any rule that picks an observed point can reach).
"""

import argparse

import numpy as np


def main():
    from smdjax.dense.matching import HIDDEN_RULES

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=("racket", "peanuts", "hanger", "book"))
    p.add_argument("--seeds", nargs="+", type=int, default=[500, 501])
    p.add_argument("--checkpoint", default="smdjax/dense/checkpoints/sim_gpu_offset")
    p.add_argument("--hidden", default="offset", choices=HIDDEN_RULES)
    p.add_argument("--hidden-from", default="mesh", choices=("cloud", "mesh"))
    a = p.parse_args()
    if any(s >= 1000 for s in a.seeds):
        raise SystemExit("--seeds must be development seeds (< 1000)")
    from smdjax import observe as obs_lib
    from smdjax.dense import keypoint_eval as K
    from smdjax.dense import sim_states
    from smdjax.dense.checkpoint import load_model
    from smdjax.dense.matching import SUPPORT_FRACTION, displacement_positions, transfer_keypoints
    from smdjax.scoring import surface_positions, template_counterparts
    from smdjax.tasks import get_task

    model = load_model(a.checkpoint)
    cams = obs_lib.default_cameras()
    centres = np.asarray([c.position for c in cams], np.float32)
    rng = np.random.default_rng(0)
    demo = get_task(a.task).build({}, 0)
    n_demo = demo.scene.cloth.num_particles
    dq = demo.scene.initial_positions()
    src = K.observe_scene(demo, dq, np.asarray(demo.rigid_initial_pose), cams, rng)
    kps = dq[np.asarray(demo.deformable_skeleton)]
    under = obs_lib.hidden_by_surface(dq[:n_demo], demo.scene.cloth.faces, kps, centres)
    known = under if a.hidden_from == "mesh" else None
    # each observed demonstration point's layer: that of its nearest particle
    nearest = np.linalg.norm(src[:, None] - dq[None, :n_demo], axis=-1).argmin(1)
    layers = np.asarray(demo.deformable_template)[nearest, 2]
    rows = []  # (kind, ok model (K,), ok perfect (K,), ok nearest observed (K,))
    for seed in a.seeds:
        inst = get_task(a.task).build({}, seed)
        states = sim_states.ensure_states([a.task], [seed], progress=False)[(a.task, seed)]
        n = inst.scene.cloth.num_particles
        truth_at = K.skeleton_counterparts(demo, inst)
        tris, barys = template_counterparts(demo, dq[:n_demo], inst, src, layers)
        faces = np.asarray(inst.scene.cloth.faces)
        for i in range(states["q"].shape[0]):
            q = states["q"][i]
            cloud = K.observe_scene(inst, q, states["rigid_pose"][i], cams, rng)
            truth, tol = truth_at(q[:n]), 0.05 * float(np.linalg.norm(np.ptp(q[:n], axis=0)))
            res = transfer_keypoints(model, src, kps, cloud, warn=False, camera_centres=centres, hidden=a.hidden,
                                     source_hidden=known)  # fmt: skip
            counterpart = surface_positions(q[:n], faces, tris, barys)
            perfect = np.linalg.norm(counterpart[:, None] - cloud[None], axis=-1).argmin(1)
            placed, _ = displacement_positions(src, kps, perfect, np.ones(len(src)), cloud,
                                               SUPPORT_FRACTION * K._diag(src))  # fmt: skip
            reach = np.linalg.norm(truth[:, None] - cloud[None], axis=-1).min(1) <= tol
            rows.append((int(states["kind"][i]), np.linalg.norm(res.positions - truth, axis=1) <= tol,
                         np.linalg.norm(placed - truth, axis=1) <= tol, reach))  # fmt: skip
    print(f"{a.task} ({sim_states.TASK_FAMILY[a.task]}), seeds {a.seeds}, {a.checkpoint}, hidden={a.hidden}, "
          f"hidden_from={a.hidden_from}; {int(under.sum())} of {len(kps)} keypoints under another layer")  # fmt: skip
    print("| kind | model: seen / under | perfect matches: seen / under | nearest observed point: seen / under |")
    print("|---|---|---|---|")
    for k, name in enumerate(sim_states.KINDS):
        sel = [r for r in rows if r[0] == k]
        if not sel:
            continue
        cells = []
        for j in (1, 2, 3):
            ok = np.stack([r[j] for r in sel])
            cells.append(" / ".join("-" if not m.any() else f"{ok[:, m].mean():.2f}" for m in (~under, under)))
        print(f"| {name} | " + " | ".join(cells) + " |")
    model_all = np.mean([r[1].mean() for r in rows])
    print(f"all states: model {model_all:.2f}, perfect matches {np.mean([r[2].mean() for r in rows]):.2f}")


if __name__ == "__main__":
    main()
