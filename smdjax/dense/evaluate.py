"""Evaluation of dense correspondences on held-out data (issue 4, item 6).

Two pair sets, built deterministically from a dataset (:func:`smdjax.dense.data.load_dataset`):

* ``seen``: two held-out deformations of the same training object (``test_seen`` split);
* ``novel``: a held-out deformation of a training object -> a deformation of a held-out object of
  the same family (``test_seen`` -> ``test_novel``): transfer to a novel object.

For every source point whose ground-truth counterpart is visible in the target (template
distance below ``match_tol``), the method predicts a target point; the error [m] is the distance
between the predicted and the ground-truth target point (observed positions). We report the share
of points whose error is within ``threshold`` (5%) of the target object's bounding-box diagonal and
the mean error. Methods: ``xyz`` (nearest neighbour in raw normalised xyz: both clouds centred and
scaled into the unit ball, no learning), and any number of models (nearest neighbour in embedding
space).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from smdjax.dense.data import template_correspondence
from smdjax.dense.matching import embed

# Share of the bounding-box diagonal under which a match counts as correct.
THRESHOLD = 0.05
# Template distance under which a target point is the ground-truth counterpart.
MATCH_TOL = 0.05


def eval_pairs(dataset: dict, max_pairs: int | None = None) -> dict[str, list[tuple]]:
    """``{"seen": [(split, i, split, j)], "novel": [...]}`` sample pairs (deterministic).

    Samples whose cloud has no point of the object (``mask`` all false: the cameras saw none of it)
    take part in no pair, since they have no point to match; a warning names how many there were.
    """
    seen_split, novel = dataset["test_seen"], dataset["test_novel"]
    seen_ok, novel_ok = seen_split["mask"].any(axis=1), novel["mask"].any(axis=1)
    if not (seen_ok.all() and novel_ok.all()):
        warnings.warn(
            f"dense evaluation: {int((~seen_ok).sum())} test_seen and {int((~novel_ok).sum())} test_novel "
            "samples have no visible object point and take part in no pair",
            stacklevel=2,
        )
    pairs = {"seen": [], "novel": []}
    obj = seen_split["object_id"]
    for o in np.unique(obj):
        idx = np.flatnonzero((obj == o) & seen_ok)
        for a, b in zip(idx[:-1], idx[1:]):
            pairs["seen"].append(("test_seen", int(a), "test_seen", int(b)))
    for j in np.flatnonzero(novel_ok).tolist():
        fam = novel["family_id"][j]
        cands = np.flatnonzero((seen_split["family_id"] == fam) & seen_ok)
        if cands.size:
            pairs["novel"].append(("test_seen", int(cands[j % cands.size]), "test_novel", j))
    if max_pairs is not None:
        pairs = {k: v[:max_pairs] for k, v in pairs.items()}
    return pairs


def _normalise(points, mask):
    c = points[mask].mean(axis=0)
    s = max(float(np.linalg.norm(points[mask] - c, axis=1).max()), 1e-9)
    return (points - c) / s


def pair_errors(source: dict, target: dict, predict, match_tol: float = MATCH_TOL) -> tuple[np.ndarray, float]:
    """Errors [m] of ``predict(source_valid_idx) -> target idx`` over the GT-visible source points.

    ``source``/``target``: one sample each (``points``, ``mask``, ``template``, ``diag``).
    Returns ``(errors (K,) [m], target diagonal [m])``.
    """
    gt, valid = template_correspondence(
        source["template"], source["mask"], target["template"], target["mask"], match_tol
    )
    q = np.flatnonzero(valid)
    pred = predict(q)
    err = np.linalg.norm(target["points"][pred] - target["points"][gt[q]], axis=-1)
    return err, float(target["diag"])


def _sample(dataset, split, i):
    return {k: v[i] for k, v in dataset[split].items()}


def evaluate_methods(
    methods: dict,
    dataset: dict,
    threshold: float = THRESHOLD,
    max_pairs: int | None = None,
    progress: bool = True,
) -> dict:
    """Evaluate ``{name: model or "xyz"}`` on the seen and novel pair sets.

    Returns ``{name: {"seen": {"within": share, "mean_error_m": e, "pairs": n, "points": k},
    "novel": {...}}}``.
    """
    pairs = eval_pairs(dataset, max_pairs)
    results: dict = {}
    cache: dict = {}
    for name, method in methods.items():
        results[name] = {}
        for set_name, plist in pairs.items():
            within, errs = [], []
            for sa, i, sb, j in tqdm(plist, desc=f"eval {name} {set_name}", disable=not progress, leave=False):
                src, tgt = _sample(dataset, sa, i), _sample(dataset, sb, j)
                if isinstance(method, str):
                    if method != "xyz":
                        raise ValueError(f"unknown baseline {method!r}")
                    ns = _normalise(src["points"], src["mask"])
                    nt = _normalise(tgt["points"], tgt["mask"])

                    def predict(q, ns=ns, nt=nt, tmask=tgt["mask"]):
                        d2 = np.sum((ns[q][:, None, :] - nt[None, :, :]) ** 2, axis=-1)
                        return np.argmin(np.where(tmask[None, :], d2, np.inf), axis=1)
                else:
                    for key, s in ((("e", name, sa, i), src), (("e", name, sb, j), tgt)):
                        if key not in cache:
                            cache[key] = embed(method, s["points"], s["mask"])
                    es, et = cache[("e", name, sa, i)], cache[("e", name, sb, j)]

                    def predict(q, es=es, et=et, tmask=tgt["mask"]):
                        return np.argmax(np.where(tmask[None, :], es[q] @ et.T, -np.inf), axis=1)

                err, diag = pair_errors(src, tgt, predict)
                errs.append(err)
                within.append(err < threshold * diag)
            e = np.concatenate(errs) if errs else np.zeros(0)
            w = np.concatenate(within) if within else np.zeros(0, bool)
            results[name][set_name] = {
                "within": float(w.mean()) if w.size else float("nan"),
                "mean_error_m": float(e.mean()) if e.size else float("nan"),
                "pairs": len(plist),
                "points": int(e.size),
            }
    return results


def results_table(results: dict) -> str:
    """A markdown table of :func:`evaluate_methods` results."""
    lines = [
        "| method | seen: within 5% diag | seen: mean error [m] | novel: within 5% diag | novel: mean error [m] |",
        "|---|---|---|---|---|",
    ]
    for name, r in results.items():
        s, n = r["seen"], r["novel"]
        lines.append(
            f"| {name} | {100 * s['within']:.1f}% | {s['mean_error_m']:.4f} | "
            f"{100 * n['within']:.1f}% | {n['mean_error_m']:.4f} |"
        )
    return "\n".join(lines)


def write_results(results: dict, path: str | Path, extra: dict | None = None) -> None:
    """Write results (and ``extra`` context) as JSON plus a markdown table beside it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"results": results, **(extra or {})}, indent=2, sort_keys=True))
    path.with_suffix(".md").write_text(results_table(results) + "\n")


def embed_speed(model, num_points: int = 4096, repeats: int = 10, max_points: int | None = None) -> dict:
    """Median wall time [ms] of :func:`smdjax.dense.matching.embed` on one random cloud.

    The first call (compilation) is excluded and reported separately as ``compile_s``.
    """
    import time

    cloud = np.random.default_rng(0).uniform(-0.3, 0.3, size=(num_points, 3)).astype(np.float32)
    t = time.perf_counter()
    embed(model, cloud, max_points=max_points)
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        embed(model, cloud, max_points=max_points)
        times.append(time.perf_counter() - t)
    return {
        "num_points": num_points,
        "max_points": max_points,
        "median_ms": 1000 * float(np.median(times)),
        "min_ms": 1000 * float(np.min(times)),
        "compile_s": compile_s,
    }


def evaluate_run(
    run_dir: str | Path,
    checkpoint: str | Path | None = "default",
    output: str | Path | None = None,
    max_pairs: int | None = None,
    progress: bool = True,
    speed: bool = False,
    levels: tuple[str, ...] | list[str] | None = None,
) -> dict:
    """Entry point of ``experiments/eval_dense.py``.

    ``levels``: also evaluate on the test splits regenerated at these deformation levels (for
    instance ``["full"]``: the same objects in free 3D deformations and arbitrary poses), reported
    under ``"<level>"`` in the returned dict (the run's own test sets under ``"run"``).

    Evaluates the xyz baseline and the ``teacher``, ``distill`` and ``finetune`` models of a run
    (those present), plus ``checkpoint`` as ``committed`` (``"default"``: the packaged checkpoint;
    ``None``: skipped), on the test splits of the run's data config. Writes ``output`` (JSON and
    a ``.md`` table) when given and returns the results.
    """
    from smdjax.dense.checkpoint import load_model, read_metadata, resolve_checkpoint
    from smdjax.dense.data import DataConfig, load_dataset

    run_dir = Path(run_dir)
    stage_models = {s: run_dir / s / "model" for s in ("teacher", "distill", "finetune")}
    present = {s: p for s, p in stage_models.items() if (p / "model.json").is_file()}
    ckpt_path = None
    if checkpoint is not None:
        ckpt_path = resolve_checkpoint(checkpoint)
    meta_source = present.get("finetune") or next(iter(present.values()), None) or ckpt_path
    if meta_source is None:
        raise FileNotFoundError(f"no trained models under {run_dir} and no checkpoint given")
    train_cfg = read_metadata(meta_source)["metadata"].get("train_config")
    if train_cfg is None:
        raise ValueError(f"{meta_source} has no train_config in its metadata; cannot rebuild the test data")
    data_cfg = DataConfig.from_dict(train_cfg["data"])
    dataset = load_dataset(data_cfg, progress=progress)
    methods: dict = {"xyz": "xyz"}
    for s, p in present.items():
        methods[s] = load_model(p)
    if ckpt_path is not None:
        methods["committed"] = load_model(ckpt_path)
    results = evaluate_methods(methods, dataset, max_pairs=max_pairs, progress=progress)
    print(f"== test sets of the run (level {data_cfg.test_level!r})")
    print(results_table(results))
    extra = {"run_dir": str(run_dir), "data": data_cfg.to_dict(), "levels": {}}
    for level in levels or ():
        import dataclasses

        from smdjax.dense.data import generate_split

        cfg_l = dataclasses.replace(data_cfg, train_level=level, test_level=level)
        ds_l = {s: generate_split(cfg_l, s, progress) for s in ("test_seen", "test_novel")}
        extra["levels"][level] = evaluate_methods(methods, ds_l, max_pairs=max_pairs, progress=progress)
        print(f"== test sets at level {level!r}")
        print(results_table(extra["levels"][level]))
    if speed:
        model = methods.get("committed") or methods.get("finetune")
        extra["speed"] = {
            "direct_4096": embed_speed(model, 4096, max_points=None),
            "subset_2048_of_4096": embed_speed(model, 4096, max_points=2048),
            "direct_1024": embed_speed(model, 1024, max_points=None),
        }
        print(json.dumps(extra["speed"], indent=2))
    if output is not None:
        write_results(results, output, extra)
    return results
