"""Keypoint transfer to held-out shapes in simulated deformed states: the dense model's main figure.

For each task family (racket bag, peanuts bag, shirt, backpack) the demonstration object (task
seed ``demo_seed``, at rest) is seen by the task cameras, and its deformable skeleton K_d (and its
tool's keypoints K_r) are transferred to held-out instances (seeds >= 10000) in states simulated
by the project's simulator (:mod:`smdjax.dense.sim_states`: pinch-drag, drop, lifted by robot A's
grasp, the tool pushed inside), each seen by the same cameras with the tool and loose particles
in the way. Errors are distances [m] to the simulated truth, counted within 2.5 / 5 / 10% of the
target's bounding-box diagonal. The truth of a deformable keypoint is the target's surface point at
the demonstration keypoint's family template coordinates (:func:`smdjax.scoring.template_counterparts`,
the truth the episode scoring uses), not the target's own skeleton particle of the same index: the
skeleton is snapped to mesh vertices, so two instances meshed at different resolutions have their
k-th skeleton particles at different template coordinates (peanuts bag seed 0, 6 cells across:
v = 0.333; seed 10001, 7 cells: v = 0.429, 2.5 cm apart). For the tool, the same mesh vertices
(every tool of a family has the same mesh topology).

Methods: ``model`` (:func:`smdjax.dense.transfer_keypoints`) and ``xyz`` (the same placement with
matches by nearest neighbour after centring and scaling both clouds into the unit ball); for the
tool, the per-axis scaled registration (:func:`smdjax.dense.rigid.transfer_rigid_keypoints`), the
same followed by its long-axis warp (``axis_warp=True``) and ``xyz`` (the keypoint kept at the same
body-frame coordinates: the new tool taken for the demonstration's).

The held-out states ship with the package (``smdjax/dense/eval_states/``, ~1 MB, see
:func:`write_eval_states`), so the default evaluation needs no simulation.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from smdjax import observe as obs_lib
from smdjax.dense import sim_states

FRACTIONS = (0.025, 0.05, 0.10)
#: Committed held-out states (one ``.npz`` per task and seed plus ``manifest.json``).
EVAL_STATES_DIR = Path(__file__).resolve().parent / "eval_states"
#: Number of tool keypoints (FPS of the demonstration tool's mesh vertices).
RIGID_KEYPOINTS = 40
TOOL_NAME = {"racket": "racket", "peanuts": "scoop", "hanger": "hanger", "book": "book"}


@dataclasses.dataclass(frozen=True)
class KeypointEvalConfig:
    """Attributes: tasks; demo_seed (the demonstration instance, at rest); seeds (held-out
    instances); states_dir (cached states, default the committed ones); max_states (per instance,
    evenly spaced over the kinds; None: all); observation_seed; hidden (the placement of keypoints
    hidden in the demonstration, ``transfer_keypoints(hidden=...)``); hidden_from (which keypoints
    are hidden in the demonstration: ``"cloud"``, farther than 1.5 cm from its observed cloud, or
    ``"mesh"``, behind the demonstration object's own surface from every task camera,
    :func:`smdjax.observe.hidden_by_surface`: the demonstration is the agent's own object, or
    ``"layers"``, those and the keypoints whose nearest observed points lie on another layer of its
    cloth, :func:`smdjax.observe.covered_by_other_layer`: a bag's bottom layer at the open edge);
    yaw_views_deg (yaw views averaged in every embedding, ``embed_batch(yaw_views_deg=...)``; empty:
    one view); views (the cameras: ``"episode"``, those of an episode of the task, the default views
    plus the task's own, :func:`smdjax.pipeline.task_cameras`, what the agent sees; or ``"default"``,
    the two default views only, the protocol of the earlier records); voxel (edge [m]
    of the voxel filter applied to the deformable's clouds before the dense model,
    :func:`smdjax.geometry_np.voxel_downsample`; 0: none)."""

    tasks: tuple[str, ...] = sim_states.TASKS
    demo_seed: int = 0
    seeds: tuple[int, ...] = (10000, 10001, 10002)
    states_dir: str | None = None
    max_states: int | None = None
    observation_seed: int = 0
    hidden: str = "surface"
    hidden_from: str = "cloud"
    yaw_views_deg: tuple[float, ...] = ()
    views: str = "episode"
    voxel: float = 0.0


HIDDEN_FROM = ("cloud", "mesh", "layers")
VIEWS = ("episode", "default")


def eval_cameras(task: str, views: str) -> tuple:
    """The cameras of :class:`KeypointEvalConfig` ``views`` for ``task``."""
    if views not in VIEWS:
        raise ValueError(f"views must be one of {VIEWS}, got {views!r}")
    if views == "default":
        return obs_lib.default_cameras()
    from smdjax.pipeline import task_cameras

    return task_cameras(task)


def write_eval_states(tasks, seeds, directory: Path = EVAL_STATES_DIR, cache_dir=None) -> Path:
    """Copy the simulated states of ``seeds`` (simulating the missing ones) into ``directory``
    with a manifest of SHA-256 checksums."""
    states = sim_states.ensure_states(tasks, seeds, cache_dir=cache_dir)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    files = {}
    for (task, seed), st in states.items():
        name = f"{task}-{seed}.npz"
        np.savez_compressed(directory / name, **{k: st[k] for k in ("q", "rigid_pose", "kind", "frame")})
        files[name] = hashlib.sha256((directory / name).read_bytes()).hexdigest()
    manifest = {"version": sim_states.STATES_VERSION, "config": dataclasses.asdict(sim_states.SimStatesConfig())}
    (directory / "manifest.json").write_text(json.dumps({**manifest, "files": files}, indent=2, sort_keys=True))
    return directory


def load_eval_states(task: str, seed: int, directory: Path | None = None, verify_only: bool = False) -> dict:
    """One instance's held-out states, checksum-verified (``ValueError`` naming the file otherwise).

    ``directory``: ``None`` (the committed states), a folder with a ``manifest.json`` (checked the
    same way; ``verify_only`` never simulates), or a :mod:`smdjax.dense.sim_states` cache folder
    (missing states are simulated).
    """
    if directory is None or verify_only or (Path(directory) / "manifest.json").is_file():
        directory = EVAL_STATES_DIR if directory is None else Path(directory)
        manifest = json.loads((directory / "manifest.json").read_text())
        name = f"{task}-{seed}.npz"
        if name not in manifest["files"]:
            raise ValueError(f"no committed held-out states for {task} seed {seed} in {directory}")
        if hashlib.sha256((directory / name).read_bytes()).hexdigest() != manifest["files"][name]:
            raise ValueError(f"{directory / name} is corrupt (checksum differs from manifest.json)")
        return sim_states.load_states(directory / name)
    return sim_states.ensure_states([task], [seed], cache_dir=directory, progress=False)[(task, seed)]


def _body_frame(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points ``(N, 3)`` expressed in the body frame of ``pose (7,)`` ``[p, q_xyzw]``."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(pose[3:]).inv().apply(points - pose[:3])


def observe_scene(instance, q, rigid_pose, cameras, rng) -> np.ndarray:
    """The deformable's observed cloud ``(N, 3)`` [m] of one state (tool and loose particles in the way)."""
    meshes = obs_lib.scene_meshes(instance.scene, q, rigid_pose)
    ob = obs_lib.observe(cameras, meshes, rng=rng)
    return ob.object_cloud(obs_lib.DEFORMABLE_ID).points.astype(np.float32)


#: Where the robot shows its tool to the cameras [m] (above the table, in view), and the yaws
#: [deg] of the views accumulated in the tool's body frame.
TOOL_VIEW_POSITION = (0.0, 0.0, 0.3)
TOOL_VIEW_YAWS = (0.0, 180.0)


def observe_tool(instance, cameras, rng) -> np.ndarray:
    """The tool's observed points ``(M, 3)`` in its body frame, accumulated over the robot showing
    it to the cameras at :data:`TOOL_VIEW_POSITION` in its start orientation turned by each of
    :data:`TOOL_VIEW_YAWS` (the robot knows the poses it holds the tool at)."""
    from scipy.spatial.transform import Rotation

    start = Rotation.from_quat(np.asarray(instance.rigid_initial_pose, np.float64)[3:])
    clouds = []
    for yaw in TOOL_VIEW_YAWS:
        rot = Rotation.from_euler("z", yaw, degrees=True) * start
        pose = np.concatenate([TOOL_VIEW_POSITION, rot.as_quat()])
        ob = obs_lib.observe(cameras, [obs_lib.rigid_mesh(instance.scene, pose)], rng=rng)
        clouds.append(_body_frame(ob.points, pose))
    return np.concatenate(clouds).astype(np.float32)


def voxel_filter(voxel: float):
    """The filter :class:`KeypointEvalConfig` ``voxel`` applies to the deformable's clouds: a function
    ``(N, 3) -> (N', 3)`` [m] keeping one point per voxel of edge ``voxel`` [m] (0: the identity)."""
    from smdjax.geometry_np import voxel_downsample

    def filtered(cloud: np.ndarray) -> np.ndarray:
        return voxel_downsample(cloud, voxel).astype(np.float32) if voxel > 0 else cloud

    return filtered


@dataclasses.dataclass(frozen=True)
class Demonstration:
    """The evaluation's demonstration of one task as its cameras see it (:func:`observe_demonstration`).

    Attributes: instance (the task instance ``demo_seed``, at rest); q ``(P, 3)`` [m] its particles;
    cameras; centres ``(C, 3)`` [m]; cloud ``(N, 3)`` [m] the deformable's observed cloud (voxel
    filtered); cloud_layers ``(N,)`` the layer coordinate of every cloud point (its nearest particle's
    third template coordinate); tool ``(T, 3)`` [m] the tool's observed points in its body frame; keypoints ``(K, 3)``
    [m] the skeleton keypoints; under ``(K,)`` bool, those under another layer of the demonstration's
    own surface from every camera (:func:`smdjax.observe.hidden_by_surface`); source_hidden: ``under``
    with ``hidden_from="mesh"``, ``under`` and the keypoints covered by another layer's observed points
    with ``"layers"`` (:func:`smdjax.observe.covered_by_other_layer`), else None
    (``transfer_keypoints(source_hidden=...)``)."""

    instance: object
    q: np.ndarray
    cameras: tuple
    centres: np.ndarray
    cloud: np.ndarray
    cloud_layers: np.ndarray
    tool: np.ndarray
    keypoints: np.ndarray
    under: np.ndarray
    source_hidden: np.ndarray | None


def observe_demonstration(task: str, cfg: KeypointEvalConfig, rng: np.random.Generator) -> Demonstration:
    """The demonstration of ``task`` observed by ``cfg``'s cameras: the deformable's cloud, then the
    tool (two draws of ``rng``, in that order, as every evaluation makes them)."""
    from smdjax.tasks import get_task

    cameras = eval_cameras(task, cfg.views)
    centres = np.asarray([c.position for c in cameras], np.float32)
    demo = get_task(task).build({}, cfg.demo_seed)
    q = demo.scene.initial_positions()
    cloud = voxel_filter(cfg.voxel)(observe_scene(demo, q, np.asarray(demo.rigid_initial_pose), cameras, rng))
    tool = observe_tool(demo, cameras, rng)
    keypoints = q[np.asarray(demo.deformable_skeleton)]
    n = demo.scene.cloth.num_particles
    layer = np.asarray(demo.deformable_template)[:, 2]
    cloud_layers = layer[np.linalg.norm(cloud[:, None, :] - q[None, :n, :], axis=-1).argmin(axis=1)]
    under = obs_lib.hidden_by_surface(q[:n], demo.scene.cloth.faces, keypoints, centres)
    hidden = under if cfg.hidden_from == "mesh" else None
    if cfg.hidden_from == "layers":
        skeleton_layer = layer[np.asarray(demo.deformable_skeleton)]
        hidden = under | obs_lib.covered_by_other_layer(cloud_layers, cloud, skeleton_layer, keypoints)
    return Demonstration(demo, q, cameras, centres, cloud, cloud_layers, tool, keypoints, under, hidden)


def _fps_rows(points: np.ndarray, count: int) -> np.ndarray:
    import jax.numpy as jnp

    from smdjax.geometry import farthest_point_sampling

    count = min(count, points.shape[0])
    return np.asarray(farthest_point_sampling(jnp.asarray(points, jnp.float32), count))


def xyz_matches(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Nearest target point of every source point after centring and scaling both into the unit ball."""

    def norm(x):
        c = x.mean(0)
        return (x - c) / max(float(np.linalg.norm(x - c, axis=1).max()), 1e-9)

    a, b = norm(source), norm(target)
    d2 = np.sum(a * a, 1)[:, None] + np.sum(b * b, 1)[None, :] - 2 * a @ b.T
    return np.argmin(d2, axis=1)


def evaluate_keypoints(model, cfg: KeypointEvalConfig = KeypointEvalConfig(), progress: bool = True) -> dict:
    """Per task: errors and diagonals of every transferred keypoint, both methods, both sides.

    Returns ``{task: {"deformable": {"model": err, "xyz": err, "diag": d, "confidence": c,
    "score", "cycle", "spread", "hidden"}, "rigid": {"registration": err, "axis_warp": err, "xyz": err, "diag": d,
    "confidence": c}, "states": n}}`` (arrays over all keypoints of all states).
    """
    from smdjax.dense.matching import (
        OFFSET_RULES,
        SUPPORT_FRACTION,
        displacement_positions,
        embed_batch,
        transfer_keypoints,
    )
    from smdjax.dense.rigid import transfer_rigid_keypoints
    from smdjax.tasks import get_task

    filtered = voxel_filter(cfg.voxel)
    out = {}
    for task in cfg.tasks:
        rng = np.random.default_rng([cfg.observation_seed, sim_states.TASKS.index(task)])
        shown = observe_demonstration(task, cfg, rng)
        demo, cameras, centres = shown.instance, shown.cameras, shown.centres
        src_cloud, src_tool, src_kp, src_hidden = shown.cloud, shown.tool, shown.keypoints, shown.source_hidden
        rigid_ids = _fps_rows(np.asarray(demo.scene.rigid.mesh_vertices), RIGID_KEYPOINTS)
        src_rkp = np.asarray(demo.scene.rigid.mesh_vertices)[rigid_ids]
        acc: dict = {"deformable": {}, "rigid": {}}

        def add(side, acc=acc, **kw):
            for k, v in kw.items():
                acc[side].setdefault(k, []).append(np.asarray(v, np.float64).reshape(-1))

        count = 0
        for seed in tqdm(cfg.seeds, desc=f"keypoint eval {task}", disable=not progress, leave=False):
            inst = get_task(task).build({}, int(seed))
            states = load_eval_states(task, int(seed), None if cfg.states_dir is None else Path(cfg.states_dir))
            n_cloth = inst.scene.cloth.num_particles
            truth_at = skeleton_counterparts(demo, inst)
            tool = observe_tool(inst, cameras, rng)
            rv = np.asarray(inst.scene.rigid.mesh_vertices, np.float64)[rigid_ids]
            rdiag = float(np.linalg.norm(np.ptp(np.asarray(inst.scene.rigid.mesh_vertices), axis=0)))
            rt = transfer_rigid_keypoints(src_tool, src_rkp, tool)
            warped = transfer_rigid_keypoints(src_tool, src_rkp, tool, axis_warp=True).positions
            add("rigid", registration=np.linalg.norm(rt.positions - rv, axis=1),
                axis_warp=np.linalg.norm(warped - rv, axis=1),
                xyz=np.linalg.norm(src_rkp - rv, axis=1),
                diag=np.full(rv.shape[0], rdiag), confidence=rt.confidence)  # fmt: skip
            for i in _state_subset(states["q"].shape[0], cfg.max_states):
                q, pose = states["q"][i], states["rigid_pose"][i]
                cloud = filtered(observe_scene(inst, q, pose, cameras, rng))
                truth = truth_at(q[:n_cloth])
                diag = float(np.linalg.norm(np.ptp(q[:n_cloth], axis=0)))
                offsets = cfg.hidden in OFFSET_RULES
                emb = embed_batch(model, [src_cloud, cloud], camera_centres=centres, with_offsets=offsets,
                                  yaw_views_deg=cfg.yaw_views_deg)  # fmt: skip
                emb, off = emb if offsets else (emb, None)
                res = transfer_keypoints(model, src_cloud, src_kp, cloud, warn=False, camera_centres=centres,
                                         embeddings=emb, hidden=cfg.hidden, offsets=off,
                                         source_hidden=src_hidden)  # fmt: skip
                ones = np.ones(src_cloud.shape[0])
                base, _ = displacement_positions(src_cloud, src_kp, xyz_matches(src_cloud, cloud), ones, cloud,
                                                 SUPPORT_FRACTION * _diag(src_cloud))  # fmt: skip
                hidden = res.hidden
                add("deformable", model=np.linalg.norm(res.positions - truth, axis=1),
                    xyz=np.linalg.norm(base - truth, axis=1), diag=np.full(truth.shape[0], diag),
                    confidence=res.confidence, score=res.score, cycle=res.cycle_error / _diag(src_cloud),
                    spread=res.spread / _diag(src_cloud), hidden=hidden,
                    kind=np.full(truth.shape[0], int(states["kind"][i])),
                    state=np.full(truth.shape[0], count))  # fmt: skip
                count += 1
        out[task] = {side: {k: np.concatenate(v) for k, v in d.items()} for side, d in acc.items()}
        out[task]["states"] = count
    return out


def skeleton_counterparts(demo, novel):
    """The truth of the demonstration's skeleton keypoints on ``novel``: a function of the novel
    deformable's particle positions ``(P, 3)`` [m] returning ``(K, 3)`` [m], the surface points with
    the family template coordinates of the demonstration's skeleton vertices (on their layers; what
    :func:`smdjax.scoring.template_counterparts` gives for points on those vertices)."""
    from smdjax.scoring import surface_positions, template_surface_points

    coords = np.asarray(demo.deformable_template, np.float64)[np.asarray(demo.deformable_skeleton)]
    faces = np.asarray(novel.scene.cloth.faces)
    tris, barys = template_surface_points(novel.deformable_template, faces, coords, coords[:, 2])
    return lambda q: surface_positions(q, faces, tris, barys)


def _state_subset(count: int, limit: int | None) -> np.ndarray:
    """``limit`` evenly spaced state indices out of ``count`` (all when ``None``): every kind is kept."""
    if limit is None or limit >= count:
        return np.arange(count)
    return np.unique(np.round(np.linspace(0, count - 1, limit)).astype(int))


def _diag(points):
    return float(np.linalg.norm(np.ptp(points, axis=0)))


def within(err: np.ndarray, diag: np.ndarray, fraction: float) -> float:
    return float(np.mean(err <= fraction * diag)) if err.size else float("nan")


def state_bootstrap_interval(ok: np.ndarray, state: np.ndarray, level: float = 0.95, resamples: int = 2000,
                             seed: int = 0) -> list[float]:  # fmt: skip
    """Percentile bootstrap interval of ``ok.mean()`` with the states resampled, not the keypoints.

    The keypoints of one state succeed or fail together (one cloud, one deformation), so a binomial
    interval over keypoints would be far too narrow; resampling whole states (the clusters) gives the
    spread a new set of states of the same kinds would show. ``ok (K,)`` bool, ``state (K,)`` int ids."""
    ids, inverse = np.unique(state, return_inverse=True)
    hits = np.bincount(inverse, weights=ok.astype(np.float64), minlength=ids.size)
    counts = np.bincount(inverse, minlength=ids.size).astype(np.float64)
    pick = np.random.default_rng(seed).integers(0, ids.size, (resamples, ids.size))
    shares = hits[pick].sum(1) / counts[pick].sum(1)
    lo, hi = np.quantile(shares, [(1 - level) / 2, (1 + level) / 2])
    return [float(lo), float(hi)]


def summary(results: dict) -> dict:
    """``{task: {"family", "deformable": {method: [w2.5, w5, w10]}, "rigid": {...}, "keypoints",
    "deformable_interval_5": [lo, hi]}}`` (the model's share within 5%: :func:`state_bootstrap_interval`)."""
    out = {}
    for task, r in results.items():
        row = {"family": sim_states.TASK_FAMILY[task], "tool": TOOL_NAME[task], "states": r["states"]}
        for side, methods in (("deformable", ("model", "xyz")), ("rigid", ("registration", "axis_warp", "xyz"))):
            d = r[side]
            row[side] = {m: [within(d[m], d["diag"], f) for f in FRACTIONS] for m in methods if m in d}
            row[f"{side}_keypoints"] = int(d["diag"].size) if "diag" in d else 0
        d = r["deformable"]
        if "state" in d and d["state"].size:
            row["deformable_interval_5"] = state_bootstrap_interval(d["model"] <= 0.05 * d["diag"], d["state"])
        out[task] = row
    return out


def format_table(summ: dict) -> str:
    """Markdown table of :func:`summary` (shares within 2.5 / 5 / 10% of the diagonal)."""
    lines = [
        "| family (task) | states | skeleton keypoints | dense model 2.5 / 5 / 10% | 5%: 95% interval (states) "
        "| xyz baseline 2.5 / 5 / 10% | tool keypoints | scaled registration 2.5 / 5 / 10% "
        "| axis-warped registration 2.5 / 5 / 10% | same body coordinates 2.5 / 5 / 10% |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def f(v):
        return " / ".join(f"{x:.2f}" for x in v) if v else "-"

    for task, r in summ.items():
        d, g = r["deformable"], r["rigid"]
        ci = r.get("deformable_interval_5")
        lines.append(
            f"| {r['family']} ({task}) | {r['states']} | {r['deformable_keypoints']} | {f(d.get('model'))} | "
            f"{'-' if ci is None else f'{ci[0]:.2f}-{ci[1]:.2f}'} | "
            f"{f(d.get('xyz'))} | {r['rigid_keypoints']} | {f(g.get('registration'))} | {f(g.get('axis_warp'))} | "
            f"{f(g.get('xyz'))} |"
        )
    return "\n".join(lines)


def kind_summary(results: dict) -> dict:
    """``{task: {kind: {"keypoints", "model", "seen", "hidden"}}}``: the dense model's share within 5% of
    the diagonal per simulated state kind (:data:`smdjax.dense.sim_states.KINDS`), over all its
    keypoints and split by whether the keypoint is seen in the demonstration's cloud (``None``: none)."""
    out = {}
    for task, r in results.items():
        d = r["deformable"]
        ok = d["model"] <= 0.05 * d["diag"]
        out[task] = {}
        for k, name in enumerate(sim_states.KINDS):
            sel = d["kind"] == k
            if not sel.any():
                continue
            hid = d["hidden"][sel] > 0.5
            out[task][name] = {"keypoints": int(sel.sum()), "model": float(ok[sel].mean()),
                               "seen": _share(ok[sel], ~hid), "hidden": _share(ok[sel], hid)}  # fmt: skip
    return out


def _share(ok: np.ndarray, sel: np.ndarray) -> float | None:
    return float(ok[sel].mean()) if sel.any() else None


def format_kind_table(kinds: dict) -> str:
    """Markdown table of :func:`kind_summary`: within 5%, all / seen in the demo / hidden in the demo."""
    names = [k for k in sim_states.KINDS if any(k in v for v in kinds.values())]
    lines = ["| family | " + " | ".join(f"{k}: all / seen / hidden" for k in names) + " |",
             "|---|" + "---|" * len(names)]  # fmt: skip

    def f(x):
        return "-" if x is None else f"{x:.2f}"

    for task, row in kinds.items():
        cells = [" / ".join(f(row[k][m]) for m in ("model", "seen", "hidden")) if k in row else "-" for k in names]
        lines.append(f"| {sim_states.TASK_FAMILY[task]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def worst_family_line(summ: dict) -> str:
    """``worst family within 5% of the diagonal: 0.NN (<family>)`` over the deformable families."""
    task = min(summ, key=lambda t: summ[t]["deformable"]["model"][1])
    return (
        f"worst family within 5% of the diagonal: {summ[task]['deformable']['model'][1]:.2f} ({summ[task]['family']})"
    )


def reliability(results: dict) -> list[dict]:
    """Precision per confidence bin of the deformable keypoints of all families (within 5%)."""
    from smdjax.dense.calibration import reliability_table

    conf = np.concatenate([r["deformable"]["confidence"] for r in results.values()])
    ok = np.concatenate([r["deformable"]["model"] <= 0.05 * r["deformable"]["diag"] for r in results.values()])
    return reliability_table(conf, ok)


def format_reliability(rows: list[dict], threshold: float | None) -> str:
    lines = ["| confidence | keypoints | precision (within 5% of the diagonal) |", "|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['bin'][0]:.1f}-{r['bin'][1]:.1f} | {r['count']} | "
                     + ("-" if r["count"] == 0 else f"{r['precision']:.2f}") + " |")  # fmt: skip
    if threshold is not None:
        lines.append(f"anchor threshold (calibration): confidence >= {threshold:.2f}")
    return "\n".join(lines)


#: The packaged checkpoint :func:`run` evaluates by default (the best measured; the episodes' tracker loads
#: ``"default"``, :data:`smdjax.dense.checkpoint.DEFAULT_CHECKPOINT`).
BEST_CHECKPOINT = "sim_gpu_offset96"

#: Options of :func:`run` that ``"auto"`` takes from the checkpoint's calibration record (the configuration
#: its confidence was fitted in, :mod:`smdjax.dense.calibration`): option -> (key of the record, value when
#: the record has none: the agent's own configuration).
AUTO_OPTIONS = {"hidden": ("hidden_rule", "surface"), "hidden_from": ("hidden_from", "cloud"),
                "yaw_views_deg": ("yaw_views_deg", ()), "voxel": ("voxel", 0.0)}  # fmt: skip


def resolve_auto_options(checkpoint, **options) -> dict:
    """``options`` (keys of :data:`AUTO_OPTIONS`) with each ``"auto"`` replaced by the value recorded in
    the calibration of ``checkpoint`` (a folder or name, :func:`smdjax.dense.checkpoint.resolve_checkpoint`), or by the
    fallback of :data:`AUTO_OPTIONS` where the checkpoint has no calibration or the record lacks it."""
    from smdjax.dense.checkpoint import read_metadata

    unknown = sorted(set(options) - set(AUTO_OPTIONS))
    if unknown:
        raise ValueError(f"options {unknown} cannot be 'auto' (only {sorted(AUTO_OPTIONS)})")
    record = read_metadata(checkpoint)["metadata"].get("calibration") or {}
    resolved = {}
    for option, value in options.items():
        key, fallback = AUTO_OPTIONS[option]
        resolved[option] = (fallback if record.get(key) is None else record[key]) if value == "auto" else value
    return resolved


def run(checkpoint=BEST_CHECKPOINT, tasks=sim_states.TASKS, demo_seed=0, seeds=(10000, 10001, 10002),
        max_states=None, output=None, progress=True, hidden="auto", states_dir=None,
        hidden_from="auto", yaw_views_deg="auto", views="episode", voxel="auto") -> dict:  # fmt: skip
    """Entry point of ``experiments/eval_dense.py``: evaluate, print the tables, write JSON.

    ``checkpoint``: a folder or a packaged checkpoint's name (``"default"``: the one the episodes load).
    ``hidden``, ``hidden_from``, ``yaw_views_deg``, ``voxel``: ``"auto"`` takes the configuration the
    checkpoint's confidence was calibrated in (:func:`resolve_auto_options`). ``states_dir``: ``None``
    (the committed held-out states), ``"cache"`` (the :mod:`smdjax.dense.sim_states` cache, simulating
    what is missing: development seeds) or a folder. The last printed line is :func:`worst_family_line`.
    """
    from smdjax.dense.checkpoint import load_model
    from smdjax.dense.matching import HIDDEN_RULES

    given = dict(hidden=hidden, hidden_from=hidden_from, yaw_views_deg=yaw_views_deg, voxel=voxel)
    options = resolve_auto_options(checkpoint, **given)
    if "auto" in given.values():
        print(f"checkpoint {checkpoint}; from its calibration record: "
              + ", ".join(f"{k}={options[k]}" for k, v in given.items() if v == "auto"))  # fmt: skip
    hidden, hidden_from, yaw_views_deg, voxel = (options[k] for k in given)
    if hidden not in HIDDEN_RULES:
        raise ValueError(f"hidden must be 'auto' or one of {HIDDEN_RULES}, got {hidden!r}")
    if hidden_from not in HIDDEN_FROM:
        raise ValueError(f"hidden_from must be 'auto' or one of {HIDDEN_FROM}, got {hidden_from!r}")
    if views not in VIEWS:
        raise ValueError(f"views must be one of {VIEWS}, got {views!r}")
    if not isinstance(voxel, (int, float)) or not voxel >= 0:
        raise ValueError(f"voxel must be 'auto' or an edge >= 0 [m] (0: no voxel filter), got {voxel!r}")
    model = load_model(checkpoint)
    if states_dir == "cache":
        states_dir = str(sim_states.default_cache_dir())
    cfg = KeypointEvalConfig(tuple(tasks), int(demo_seed), tuple(int(s) for s in seeds), states_dir, max_states, 0,
                             hidden, hidden_from, tuple(float(a) for a in yaw_views_deg or ()), views,
                             float(voxel))  # fmt: skip
    results = evaluate_keypoints(model, cfg, progress)
    summ = summary(results)
    rel = reliability(results)
    cal = getattr(model, "calibration", None)
    threshold = None if cal is None else cal.threshold
    anchors = {}
    if cal is not None:
        conf = np.concatenate([r["deformable"]["confidence"] for r in results.values()])
        ok = np.concatenate([r["deformable"]["model"] <= 0.05 * r["deformable"]["diag"] for r in results.values()])
        sel = conf >= threshold
        anchors = {"share_above_threshold": float(sel.mean()), "precision_above_threshold": float(ok[sel].mean())}
    kinds = kind_summary(results)
    record = {"checkpoint": str(checkpoint), "config": dataclasses.asdict(cfg), "summary": summ, "kinds": kinds,
              "reliability": rel, "anchor_threshold": threshold, "anchors": anchors}  # fmt: skip
    if output:
        Path(output).parent.mkdir(parents=True, exist_ok=True)
        Path(output).write_text(json.dumps(record, indent=2))
    print(format_table(summ))
    print()
    print("dense model, within 5% of the diagonal, per simulated state kind:")
    print(format_kind_table(kinds))
    print()
    print(format_reliability(rel, threshold))
    if anchors:
        print(f"above the threshold: {anchors['share_above_threshold']:.0%} of the keypoints, precision "
              f"{anchors['precision_above_threshold']:.2f}")  # fmt: skip
    print(worst_family_line(summ))
    return record
