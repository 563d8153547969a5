"""Where the dense transfer loses: the embedding's matches, the layer offsets or the placement (a privileged diagnosis).

    python experiments/dense_match_oracle.py --task peanuts --seeds 500 501 \
        [--checkpoint sim_gpu_offset96] [--hidden auto] [--hidden-from auto] [--yaw-views auto] \
        [--voxel auto] [--views episode]

For each simulated state of the development instances ``--seeds`` (< 1000) the demonstration's
skeleton keypoints are transferred by the model in the evaluation's configuration
(``smdjax.dense.keypoint_eval``: the same cameras, voxel filter, yaw views and hidden rule; ``auto``
reads the checkpoint's calibration record like ``experiments/eval_dense.py``) and by three
privileged variants:

* **true target offsets** (an offset hidden rule only): the model's matches, the layer-offset head's
  prediction on the target cloud replaced by the true offset from each observed point to the other
  layer of the object's surface at its template coordinates (the head's training label,
  ``smdjax.dense.data.other_layer_offsets_at``, at the surface point nearest the observed point);
* **perfect matches**: every demonstration point matched to the target point nearest to its true
  counterpart (``smdjax.scoring.template_counterparts``), the same displacement placement, no hidden
  rule;
* **nearest observed point**: whether any observed target point lies within 5% (what any rule that
  picks an observed point can reach).

Prints, per state kind, the share within 5% of the diagonal of each, split into the keypoints the
demonstration's cameras see and those under another layer of its cloth
(``smdjax.observe.hidden_by_surface``), and (an offset hidden rule only) the layer-offset head's mean
error on the target's observed points beside their mean true offset [mm] (each a state's mean, averaged
over the kind's states). ``--seeds`` may name training
seeds too (below the training configuration's ``data.sim_seeds``): the head's error on states it was
trained on against development ones tells underfitting from a generalisation gap.
"""

import argparse

import numpy as np

AUTO = "auto"


def _parse():
    from smdjax.dense.keypoint_eval import BEST_CHECKPOINT, HIDDEN_FROM, VIEWS
    from smdjax.dense.matching import HIDDEN_RULES

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, choices=("racket", "peanuts", "hanger", "book"))
    p.add_argument("--seeds", nargs="+", type=int, default=[500, 501])
    p.add_argument("--checkpoint", default=BEST_CHECKPOINT, help="a packaged checkpoint's name or a folder")
    p.add_argument("--hidden", default=AUTO, choices=(AUTO, *HIDDEN_RULES))
    p.add_argument("--hidden-from", default=AUTO, choices=(AUTO, *HIDDEN_FROM))
    p.add_argument("--yaw-views", nargs="*", default=[AUTO], help="degrees, or auto")
    p.add_argument("--voxel", default=AUTO, help="voxel filter edge [m] (0: none), or auto")
    p.add_argument("--views", default="episode", choices=VIEWS)
    a = p.parse_args()
    if any(s >= 1000 for s in a.seeds):
        p.error("--seeds must be development seeds (< 1000)")
    yaw = AUTO if a.yaw_views == [AUTO] else tuple(float(v) for v in a.yaw_views)
    voxel = a.voxel if a.voxel == AUTO else float(a.voxel)
    return a, yaw, voxel


def _print_table(rows, under, columns):
    from smdjax.dense import sim_states

    with_offsets = rows[0][2] is not None
    extra = " offset error / true offset [mm] |" if with_offsets else ""
    print("| kind | " + " | ".join(f"{c}: seen / under" for c in columns) + " |" + extra)
    print("|---|" + "---|" * (len(columns) + with_offsets))
    for k, name in enumerate(sim_states.KINDS):
        sel = [r for r in rows if r[0] == k]
        if not sel:
            continue
        cells = []
        for j in range(len(columns)):
            ok = np.stack([r[1][j] for r in sel])
            cells.append(" / ".join("-" if not m.any() else f"{ok[:, m].mean():.2f}" for m in (~under, under)))
        if with_offsets:
            err, size = np.mean([r[2] for r in sel], axis=0) * 1e3
            cells.append(f"{err:.1f} / {size:.1f}")
        print(f"| {name} | " + " | ".join(cells) + " |")
    shares = [np.mean([r[1][j].mean() for r in rows]) for j in range(len(columns))]
    print("all states: " + ", ".join(f"{c} {s:.2f}" for c, s in zip(columns, shares)))


def _placements(model, cfg, src, kps, cloud, known, centres, perfect, true_offsets):
    """``([(K, 3)], offsets)``: the keypoints [m] placed by the model, with the true target offsets
    ``true_offsets (M, 3)`` [m] (when given) and by the perfect matches ``perfect (N,)``; and the
    model's target offsets ``(M, 3)`` [m] (``None`` without ``true_offsets``)."""
    from smdjax.dense.keypoint_eval import _diag
    from smdjax.dense.matching import SUPPORT_FRACTION, displacement_positions, embed_batch, transfer_keypoints

    emb = embed_batch(model, [src, cloud], camera_centres=centres, with_offsets=true_offsets is not None,
                      yaw_views_deg=cfg.yaw_views_deg)  # fmt: skip
    emb, off = emb if true_offsets is not None else (emb, None)
    kw = dict(warn=False, camera_centres=centres, embeddings=emb, hidden=cfg.hidden, source_hidden=known)
    placed = [transfer_keypoints(model, src, kps, cloud, offsets=off, **kw).positions]
    if true_offsets is not None:
        placed.append(transfer_keypoints(model, src, kps, cloud, offsets=(off[0], true_offsets), **kw).positions)
    ones = np.ones(len(src))
    placed.append(displacement_positions(src, kps, perfect, ones, cloud, SUPPORT_FRACTION * _diag(src))[0])
    return placed, (None if off is None else off[1])


def main():
    a, yaw, voxel = _parse()
    from smdjax.dense import keypoint_eval as K
    from smdjax.dense import sim_states
    from smdjax.dense.checkpoint import load_model
    from smdjax.dense.data import other_layer_offsets_at, task_object
    from smdjax.dense.matching import OFFSET_RULES
    from smdjax.scoring import surface_positions, template_counterparts

    opts = K.resolve_auto_options(a.checkpoint, hidden=a.hidden, hidden_from=a.hidden_from, yaw_views_deg=yaw,
                                  voxel=voxel)  # fmt: skip
    cfg = K.KeypointEvalConfig(tasks=(a.task,), hidden=opts["hidden"], hidden_from=opts["hidden_from"],
                               yaw_views_deg=tuple(float(v) for v in opts["yaw_views_deg"] or ()), views=a.views,
                               voxel=float(opts["voxel"]))  # fmt: skip
    model = load_model(a.checkpoint)
    offsets = cfg.hidden in OFFSET_RULES
    filtered = K.voxel_filter(cfg.voxel)
    rng = np.random.default_rng([cfg.observation_seed, sim_states.TASKS.index(a.task)])
    shown = K.observe_demonstration(a.task, cfg, rng)  # the evaluation's draws, in its order: its clouds
    demo, dq, cams, centres = shown.instance, shown.q, shown.cameras, shown.centres
    src, kps, under, known = shown.cloud, shown.keypoints, shown.under, shown.source_hidden
    n_demo, layers = demo.scene.cloth.num_particles, shown.cloud_layers
    columns = ["model"] + (["true target offsets"] if offsets else []) + ["perfect matches", "nearest observed point"]
    rows = []  # (kind, [ok (K,) per column], (mean offset error, mean true offset) [m] or None)
    for seed in a.seeds:
        mesh, inst = task_object(a.task, seed)
        states = sim_states.ensure_states([a.task], [seed], progress=False)[(a.task, seed)]
        n = inst.scene.cloth.num_particles
        truth_at = K.skeleton_counterparts(demo, inst)
        tris, barys = template_counterparts(demo, dq[:n_demo], inst, src, layers)
        faces = np.asarray(inst.scene.cloth.faces)
        K.observe_tool(inst, cams, rng)
        for i in range(states["q"].shape[0]):
            q = states["q"][i]
            cloud = filtered(K.observe_scene(inst, q, states["rigid_pose"][i], cams, rng))
            truth, tol = truth_at(q[:n]), 0.05 * float(np.linalg.norm(np.ptp(q[:n], axis=0)))
            counterpart = surface_positions(q[:n], faces, tris, barys)
            perfect = np.linalg.norm(counterpart[:, None] - cloud[None], axis=-1).argmin(1)
            true_off = other_layer_offsets_at(mesh, q[:n], cloud) if offsets else None
            placed, off = _placements(model, cfg, src, kps, cloud, known, centres, perfect, true_off)
            ok = [np.linalg.norm(p - truth, axis=1) <= tol for p in placed]
            ok.append(np.linalg.norm(truth[:, None] - cloud[None], axis=-1).min(1) <= tol)
            errors = None if off is None else (np.linalg.norm(off - true_off, axis=1).mean(),
                                               np.linalg.norm(true_off, axis=1).mean())  # fmt: skip
            rows.append((int(states["kind"][i]), ok, errors))
    print(f"{a.task} ({sim_states.TASK_FAMILY[a.task]}), seeds {a.seeds}, {a.checkpoint}, {opts}, views={a.views}; "
          f"{int(under.sum())} of {len(kps)} keypoints under another layer")  # fmt: skip
    _print_table(rows, under, columns)


if __name__ == "__main__":
    main()
