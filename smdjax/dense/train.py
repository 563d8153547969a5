"""Training of the dense model in three stages (paper section 4.C and its appendix).

1. ``teacher``: the planar teacher ``phi_2D`` (a :class:`~smdjax.dense.network.PointNet2` with
   ``planar=True``, i.e. fed the XY projection ``Pi_xy`` of the cloud) trained on near-flat
   canonical states with L_CD + L_CO. It stands in for the pretrained UniGarmentManip weights,
   which cannot be downloaded here.
2. ``distill``: the 3D student ``psi_3D`` regresses the teacher's features of the projected
   cloud, ``L_distill = || psi_3D(P_3D) - phi_2D(Pi_xy(P_3D)) ||^2``, on flat and mildly deformed
   states (where the projection is informative).
3. ``finetune``: the student is fine-tuned on full 3D deformations in arbitrary poses with
   ``L_CD + w_CO L_CO + w_C2F L_C2F`` (150 negatives, hard negatives above ``alpha`` in score and
   ``beta`` in canonical distance, distance-weighted).

Each stage is a pure ``jit``-compiled step ``(params, opt_state, batch, key) -> ...`` run by
:func:`run_stage` (optax, tqdm progress, orbax checkpoints every ``checkpoint_every`` steps so an
interrupted stage resumes, a loss-curve PNG and the exported model at the end). Every stage can
be run alone given the previous stage's exported model; :func:`train_all` chains them.

Batches are triplets of clouds ``(a, b, c)``: ``b`` is the same object as ``a`` in another
deformation (L_CD, L_C2F), ``c`` another object of the same family (L_CO). Ground-truth matches
are computed inside the step from template coordinates (see :mod:`smdjax.dense.data`), and each
cloud gets a fresh random rotation (about z for the planar stages, in SO(3) for fine-tuning).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from tqdm import tqdm

from smdjax.dense import checkpoint as ckpt_lib
from smdjax.dense import losses
from smdjax.dense.data import DataConfig, load_dataset
from smdjax.dense.network import SMALL_CONFIG, NetworkConfig, PointNet2, make_network
from smdjax.geometry import quat_to_matrix


@dataclasses.dataclass(frozen=True)
class StageConfig:
    """Optimisation settings of one stage."""

    steps: int = 1000
    batch_size: int = 4
    learning_rate: float = 1e-3
    warmup_steps: int = 50
    weight_decay: float = 1e-4
    # Wall-time budget [s] (compilation included). When set, the step count is re-planned after the
    # first timed steps so that the warm-up + cosine schedule ends within the budget.
    max_seconds: float | None = None


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Loss hyper-parameters (template distances are in template units, ``[0, 1]`` per axis).

    Attributes:
      temperature: InfoNCE temperature tau.
      num_queries: query points per cloud pair for L_CD / L_C2F.
      num_negatives: negatives per query (the paper's m = 150).
      match_tol: template distance below which a target point is the ground-truth match.
      negative_exclusion: negatives closer than this to the positive (template) are dropped.
      c2f_alpha: score threshold of a hard negative; c2f_beta: its smallest canonical distance.
      c2f_num_hard: r, hard negatives kept per query.
      co_weight, c2f_weight: weights of L_CO and L_C2F (L_CD has weight 1).
      co_mode: ``"skeleton"`` (paper: ordered skeleton points) or ``"template"`` (dense pairs
        through the shared template parametrisation).
      layer_aware: measure the template distances of the negative exclusion and of L_C2F's hard
        negatives in ``(u, v)`` only, ignoring the layer coordinate ``w``. The two layers of a bag
        or shirt lie millimetres (or a few cm for a padded bag) apart at the same ``(u, v)``;
        without this the other layer is a "far" negative (template distance 1, the largest
        L_C2F weight) that is geometrically indistinguishable from the positive.
      rotation: augmentation of every cloud in every stage: ``"default"`` (about z by any angle
        in the planar stages, uniform SO(3) in fine-tuning) or ``"yaw"`` (about z by at most
        ``rotation_yaw_deg``, for the task distribution where z is up and the yaw is small).
      rotation_yaw_deg: see ``rotation``.
      offset_weight: weight of the layer-offset loss (:func:`smdjax.dense.losses.layer_offset_loss`)
        in the 3D stage (fine-tuning); needs a student with ``layer_offset`` and data with the
        ``layer_offset`` labels. 0: off (the paper's recipe).
      offset_scale: [m], the layer-offset error that costs 1.
    """

    temperature: float = 0.1
    num_queries: int = 128
    num_negatives: int = 150
    match_tol: float = 0.05
    negative_exclusion: float = 0.05
    c2f_alpha: float = 0.5
    c2f_beta: float = 0.15
    c2f_num_hard: int = 32
    co_weight: float = 1.0
    c2f_weight: float = 0.5
    co_mode: str = "skeleton"
    layer_aware: bool = False
    rotation: str = "default"
    rotation_yaw_deg: float = 180.0
    offset_weight: float = 0.0
    offset_scale: float = 0.02


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything :func:`train_all` needs (hashable)."""

    data: DataConfig = DataConfig()
    teacher_network: NetworkConfig = dataclasses.replace(SMALL_CONFIG, planar=True)
    student_network: NetworkConfig = SMALL_CONFIG
    teacher: StageConfig = StageConfig(steps=600)
    distill: StageConfig = StageConfig(steps=400)
    finetune: StageConfig = StageConfig(steps=1200, learning_rate=5e-4)
    loss: LossConfig = LossConfig()
    seed: int = 0
    checkpoint_every: int = 100
    log_every: int = 10


# --------------------------------------------------------------------------------------------
# Host-side sampling of triplets
# --------------------------------------------------------------------------------------------
BATCH_KEYS = ("points", "mask", "template", "skeleton_index", "skeleton_valid")
#: Taken into a batch when the split has them (data sets of older generator versions may not).
OPTIONAL_BATCH_KEYS = ("viewpoints", "layer_offset")


class TripletSampler:
    """Draw triplets ``(a, b, c)`` of sample indices from one split (numpy, seeded).

    ``b``: same object as ``a``, another deformation; ``c``: another object of the same family
    (``a``'s object again if the family has a single object in the split).
    """

    def __init__(self, split: dict, seed: int):
        self.split = split
        self.rng = np.random.default_rng(seed)
        obj = split["object_id"]
        fam = split["family_id"]
        self.by_object = {int(o): np.flatnonzero(obj == o) for o in np.unique(obj)}
        self.objects_of_family = {int(f): np.unique(obj[fam == f]).astype(int).tolist() for f in np.unique(fam)}
        self.family_of = {int(o): int(fam[self.by_object[int(o)][0]]) for o in self.by_object}

    def indices(self, batch_size: int) -> np.ndarray:
        """``(3, batch_size)`` sample indices (rows: a, b, c)."""
        n = self.split["points"].shape[0]
        out = np.zeros((3, batch_size), np.int64)
        for k in range(batch_size):
            a = int(self.rng.integers(n))
            o = int(self.split["object_id"][a])
            same = self.by_object[o]
            b = int(self.rng.choice(same[same != a])) if same.size > 1 else a
            others = [x for x in self.objects_of_family[self.family_of[o]] if x != o] or [o]
            c = int(self.rng.choice(self.by_object[int(self.rng.choice(others))]))
            out[:, k] = (a, b, c)
        return out

    def batch(self, batch_size: int) -> dict:
        """``{key: (3, B, ...)}`` arrays for :data:`BATCH_KEYS` (and :data:`OPTIONAL_BATCH_KEYS` the split has)."""
        idx = self.indices(batch_size)
        return {k: self.split[k][idx] for k in (*BATCH_KEYS, *OPTIONAL_BATCH_KEYS) if k in self.split}


# --------------------------------------------------------------------------------------------
# In-step ground truth and losses
# --------------------------------------------------------------------------------------------
def random_rotations(key: jax.Array, count: int, planar: bool) -> jax.Array:
    """``(count, 3, 3)`` random rotations: uniform in SO(3), or about z only if ``planar``."""
    if planar:
        ang = jax.random.uniform(key, (count,), minval=0.0, maxval=2 * jnp.pi)
        q = jnp.stack([jnp.zeros_like(ang), jnp.zeros_like(ang), jnp.sin(ang / 2), jnp.cos(ang / 2)], -1)
    else:
        q = jax.random.normal(key, (count, 4))
        q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return quat_to_matrix(q)


def augment_rotations(key: jax.Array, count: int, planar: bool, cfg: LossConfig) -> jax.Array:
    """``(count, 3, 3)`` augmentation rotations of a stage (see :class:`LossConfig` ``rotation``)."""
    if cfg.rotation == "default":
        return random_rotations(key, count, planar)
    if cfg.rotation != "yaw":
        raise ValueError(f"unknown rotation augmentation {cfg.rotation!r}")
    ang = jax.random.uniform(key, (count,), minval=-1.0, maxval=1.0) * jnp.deg2rad(cfg.rotation_yaw_deg)
    q = jnp.stack([jnp.zeros_like(ang), jnp.zeros_like(ang), jnp.sin(ang / 2), jnp.cos(ang / 2)], -1)
    return quat_to_matrix(q)


def _uv(template: jax.Array, cfg: LossConfig) -> jax.Array:
    """The template coordinates that distances are measured in (``(u, v)`` if layer-aware)."""
    return template[..., :2] if cfg.layer_aware else template


def rotate_clouds(points: jax.Array, mask: jax.Array, rotations: jax.Array, viewpoints=None):
    """Rotate each cloud ``(B, N, 3)`` about its masked centroid by ``rotations (B, 3, 3)``.

    With ``viewpoints (B, C, 3)`` (camera centres) returns ``(points, viewpoints)``, both rotated.
    """
    w = mask[..., None].astype(points.dtype)
    c = jnp.sum(points * w, axis=1, keepdims=True) / jnp.maximum(jnp.sum(w, axis=1, keepdims=True), 1.0)
    out = (jnp.einsum("bij,bnj->bni", rotations, points - c) + c) * w
    if viewpoints is None:
        return out
    return out, jnp.einsum("bij,bnj->bni", rotations, viewpoints - c) + c


def template_match(ta, ma, tb, mb, tol):
    """In-step ground truth: ``(index (N,), valid (N,))`` of the template-nearest point of b."""
    d2 = jnp.sum(ta * ta, -1)[:, None] + jnp.sum(tb * tb, -1)[None, :] - 2.0 * ta @ tb.T
    d2 = jnp.where(mb[None, :], d2, jnp.inf)
    idx = jnp.argmin(d2, axis=1)
    best = jnp.take_along_axis(d2, idx[:, None], axis=1)[:, 0]
    return idx, ma & (best < tol * tol)


def _sample_queries(key, valid, count):
    u = jax.random.uniform(key, valid.shape)
    _, q = jax.lax.top_k(jnp.where(valid, u, -1.0), count)
    return q, valid[q]


def _sample_negatives(key, mask_b, template_b, positive, shape, exclusion):
    # Uniform over the valid points: valid indices first (stable sort), then a random rank.
    order = jnp.argsort(~mask_b, stable=True)
    count = jnp.maximum(jnp.sum(mask_b), 1)
    neg = order[jax.random.randint(key, shape, 0, count)]
    far = jnp.linalg.norm(template_b[neg] - template_b[positive][:, None, :], axis=-1) > exclusion
    return neg, mask_b[neg] & far


def pair_losses(ea, eb, ta, ma, tb, mb, key, cfg: LossConfig, with_c2f: bool):
    """L_CD (and L_C2F) of one dense pair (same object or, in template mode, same family)."""
    k1, k2 = jax.random.split(key)
    gt, gt_valid = template_match(ta, ma, tb, mb, cfg.match_tol)
    q, qv = _sample_queries(k1, gt_valid, cfg.num_queries)
    pos = gt[q]
    uvb = _uv(tb, cfg)
    neg, negv = _sample_negatives(k2, mb, uvb, pos, (cfg.num_queries, cfg.num_negatives), cfg.negative_exclusion)
    l_nce = losses.info_nce(ea[q], eb[pos], eb[neg], qv, negv, cfg.temperature)
    if not with_c2f:
        return l_nce, jnp.zeros(())
    l_c2f = losses.c2f_loss(
        ea[q], eb[pos], eb, uvb, uvb[pos], mb, qv, cfg.c2f_alpha, cfg.c2f_beta, cfg.temperature, cfg.c2f_num_hard
    )
    return l_nce, l_c2f


def skeleton_loss(ea, ec, sa, sva, sc, svc, mc, tc, key, cfg: LossConfig):
    """L_CO over the ordered skeleton points visible in both clouds (150 negatives each)."""
    valid = sva & svc
    neg, negv = _sample_negatives(key, mc, _uv(tc, cfg), sc, (sa.shape[0], cfg.num_negatives), cfg.negative_exclusion)
    return losses.info_nce(ea[sa], ec[sc], ec[neg], valid, negv, cfg.temperature)


def triplet_loss(model: PointNet2, batch: dict, key: jax.Array, cfg: LossConfig, planar: bool, with_c2f: bool):
    """Mean ``L_CD + w_CO L_CO (+ w_C2F L_C2F) (+ w_off L_offset)`` of a triplet batch ``{key: (3, B, ...)}``
    (``L_offset``: :func:`smdjax.dense.losses.layer_offset_loss`, 3D stage with ``offset_weight`` > 0)."""
    three, b, n = batch["mask"].shape
    k_rot, k_pair = jax.random.split(key)
    pts = batch["points"].reshape(three * b, n, 3)
    mask = batch["mask"].reshape(three * b, n)
    rot = augment_rotations(k_rot, three * b, planar, cfg)
    views = batch.get("viewpoints")
    if views is None:
        pts = rotate_clouds(pts, mask, rot)
    else:
        pts, views = rotate_clouds(pts, mask, rot, views.reshape(three * b, -1, 3))
    with_offset = cfg.offset_weight > 0 and not planar
    if with_offset:
        if "layer_offset" not in batch:
            raise ValueError("offset_weight > 0 needs data with layer_offset labels (generator version 5 or later)")
        emb, off = model(pts, mask, views, offsets=True)
        true_off = jnp.einsum("bij,bnj->bni", rot, batch["layer_offset"].reshape(three * b, n, 3))
        l_off = losses.layer_offset_loss(off, true_off, mask, cfg.offset_scale)
    else:
        emb, l_off = model(pts, mask, views), jnp.zeros(())
    emb = emb.reshape(three, b, n, -1)
    keys = jax.random.split(k_pair, 2 * b).reshape(2, b)
    t, m = batch["template"], batch["mask"]
    l_cd, l_c2f = jax.vmap(lambda ea, eb, ta, ma, tb, mb, k: pair_losses(ea, eb, ta, ma, tb, mb, k, cfg, with_c2f))(
        emb[0], emb[1], t[0], m[0], t[1], m[1], keys[0]
    )
    if cfg.co_mode == "skeleton":
        s, sv = batch["skeleton_index"], batch["skeleton_valid"]
        l_co = jax.vmap(lambda *a: skeleton_loss(*a, cfg))(
            emb[0], emb[2], s[0], sv[0], s[2], sv[2], m[2], t[2], keys[1]
        )
    elif cfg.co_mode == "template":
        l_co, _ = jax.vmap(lambda ea, ec, ta, ma, tc, mc, k: pair_losses(ea, ec, ta, ma, tc, mc, k, cfg, False))(
            emb[0], emb[2], t[0], m[0], t[2], m[2], keys[1]
        )
    else:
        raise ValueError(f"unknown co_mode {cfg.co_mode!r}")
    parts = {"cd": jnp.mean(l_cd), "co": jnp.mean(l_co), "c2f": jnp.mean(l_c2f), "offset": l_off}
    total = parts["cd"] + cfg.co_weight * parts["co"] + (cfg.c2f_weight * parts["c2f"] if with_c2f else 0.0)
    return total + (cfg.offset_weight * l_off if with_offset else 0.0), parts


def distill_batch_loss(
    student: PointNet2, teacher: PointNet2, batch: dict, key: jax.Array, cfg: LossConfig = LossConfig()
):
    """L_distill on a batch ``{points (B, N, 3), mask (B, N)}`` rotated about z."""
    pts, mask = batch["points"], batch["mask"]
    rot = augment_rotations(key, pts.shape[0], True, cfg)
    views = batch.get("viewpoints")
    if views is None:
        pts = rotate_clouds(pts, mask, rot)
    else:
        pts, views = rotate_clouds(pts, mask, rot, views)
    target = jax.lax.stop_gradient(teacher(pts, mask, views))
    loss = losses.distill_loss(student(pts, mask, views), target, mask)
    return loss, {"distill": loss}


# --------------------------------------------------------------------------------------------
# Generic stage runner
# --------------------------------------------------------------------------------------------
def learning_rate(stage: StageConfig, step: int, total: int) -> float:
    """Linear warm-up to ``stage.learning_rate`` then cosine decay to 0 at ``total`` steps."""
    warm = max(1, stage.warmup_steps)
    total = max(total, warm + 1)
    if step < warm:
        return stage.learning_rate * step / warm
    frac = min(1.0, (step - warm) / (total - warm))
    return stage.learning_rate * 0.5 * (1.0 + np.cos(np.pi * frac))


def make_optimizer(stage: StageConfig) -> optax.GradientTransformation:
    """AdamW (learning rate injected per step, see :func:`learning_rate`), gradients clipped to norm 1."""
    adamw = optax.inject_hyperparams(optax.adamw)(learning_rate=stage.learning_rate, weight_decay=stage.weight_decay)
    return optax.chain(optax.clip_by_global_norm(1.0), adamw)


def plot_losses(history: list[dict], path: Path, title: str) -> None:
    """Write a loss-curve PNG of ``history`` (``[{"step": s, name: value, ...}]``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    steps = [h["step"] for h in history]
    for name in [k for k in history[0] if k != "step"] if history else []:
        ax.plot(steps, [h[name] for h in history], label=name)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_stage(
    name: str,
    model: PointNet2,
    loss_fn,
    next_batch,
    stage: StageConfig,
    workdir: Path,
    seed: int,
    extra=None,
    checkpoint_every: int = 100,
    log_every: int = 10,
    progress: bool = True,
    metadata: dict | None = None,
) -> tuple[PointNet2, list[dict]]:
    """Optimise ``model`` for ``stage.steps`` steps of ``loss_fn(model, batch, key, extra)``.

    ``next_batch()`` gives the next host batch (a dict of numpy arrays). The step is compiled once.
    Orbax checkpoints of ``(params, opt_state)`` are written under ``workdir/name/orbax`` every
    ``checkpoint_every`` steps; a rerun resumes from the latest one (the sampler is replayed so
    the batches stay the same). With each, the model so far is exported to ``workdir/name/latest``
    (metadata ``"partial": true``), a loadable model that survives a machine taken back mid-run. At
    the end the model is exported to ``workdir/name/model`` (:func:`smdjax.dense.checkpoint.save_model`)
    with ``history.json`` and ``loss.png``.

    Returns:
      ``(trained model, history)``; history rows hold the step and each loss part.
    """
    import orbax.checkpoint as ocp

    stage_dir = Path(workdir).resolve() / name
    stage_dir.mkdir(parents=True, exist_ok=True)
    graphdef, params = nnx.split(model)
    tx = make_optimizer(stage)
    opt_state = tx.init(params)

    @jax.jit
    def step(params, opt_state, batch, key, extra, lr):
        def f(p):
            return loss_fn(nnx.merge(graphdef, p), batch, key, extra)

        (loss, parts), grads = jax.value_and_grad(f, has_aux=True)(params)
        opt_state[1].hyperparams["learning_rate"] = jnp.asarray(lr, jnp.float32)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, parts

    options = ocp.CheckpointManagerOptions(max_to_keep=2, save_interval_steps=checkpoint_every)
    history_path = stage_dir / "history.json"
    history: list[dict] = []
    start = 0
    with ocp.CheckpointManager(stage_dir / "orbax", options=options) as manager:
        latest = manager.latest_step()
        if latest is not None:
            target = jax.tree.map(ocp.utils.to_shape_dtype_struct, {"params": params, "opt_state": opt_state})
            restored = manager.restore(latest, args=ocp.args.StandardRestore(target))
            params, opt_state = restored["params"], restored["opt_state"]
            start = int(latest)
            if history_path.is_file():
                history = [h for h in json.loads(history_path.read_text()) if h["step"] <= start]
            for _ in range(start):  # replay the sampler so resumed batches match
                next_batch()
        root = jax.random.key(seed)
        t0 = time.time()
        bar = tqdm(range(start, stage.steps), desc=f"dense {name}", disable=not progress)
        acc: dict[str, list] = {}
        t_first = None
        total = stage.steps
        for i in bar:
            if i >= total or (stage.max_seconds is not None and time.time() - t0 > stage.max_seconds):
                break
            batch = next_batch()
            lr = learning_rate(stage, i, total)
            params, opt_state, loss, parts = step(params, opt_state, batch, jax.random.fold_in(root, i), extra, lr)
            if t_first is None:  # compilation + first step, excluded from the steps/s figure
                jax.block_until_ready(loss)
                t_first = time.time() - t0
            if stage.max_seconds is not None and i - start == 20:  # re-plan the schedule to the budget
                jax.block_until_ready(loss)
                per_step = (time.time() - t0 - t_first) / 20
                left = stage.max_seconds - (time.time() - t0)
                total = int(min(stage.steps, i + 1 + max(0.0, 0.97 * left / max(per_step, 1e-9))))
            for k, v in {"total": loss, **parts}.items():
                acc.setdefault(k, []).append(v)
            if (i + 1) % log_every == 0 or i + 1 == total:
                row = {"step": i + 1, **{k: float(np.mean(jax.device_get(v))) for k, v in acc.items()}}
                acc = {}
                history.append(row)
                bar.set_postfix(loss=f"{row['total']:.3f}")
            if (i + 1) % checkpoint_every == 0 and i + 1 < total:
                manager.save(i + 1, args=ocp.args.StandardSave({"params": params, "opt_state": opt_state}))
                history_path.write_text(json.dumps(history))
                partial = {"stage": name, "steps": i + 1, "planned_steps": total, "partial": True,
                           "seconds": time.time() - t0, **(metadata or {})}  # fmt: skip
                ckpt_lib.save_model(stage_dir / "latest", nnx.merge(graphdef, params), partial)
        manager.wait_until_finished()
    trained = nnx.merge(graphdef, params)
    history_path.write_text(json.dumps(history))
    if history:
        plot_losses(history, stage_dir / "loss.png", f"dense {name}")
    steps_done = history[-1]["step"] if history else start
    seconds = time.time() - t0
    meta = {"stage": name, "steps": steps_done, "planned_steps": total, "seconds": seconds, **(metadata or {})}
    if t_first is not None and steps_done - start > 1:
        meta["first_step_seconds"] = t_first
        meta["steps_per_second"] = (steps_done - start - 1) / max(seconds - t_first, 1e-9)
    if history:
        meta["final_loss"] = history[-1]
    ckpt_lib.save_model(stage_dir / "model", trained, meta)
    return trained, history


def _config_dict(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _stage_signature(cfg: TrainConfig, name: str) -> dict:
    """The parts of ``cfg`` that stage ``name`` (and the stages before it) depend on."""
    d = _config_dict(cfg)
    keys = ["data", "loss", "seed", "teacher_network", "teacher"]
    if name in ("distill", "finetune"):
        keys += ["student_network", "distill"]
    if name == "finetune":
        keys += ["finetune"]
    return {k: d[k] for k in keys}


def _stage_done(workdir: Path, name: str, cfg: TrainConfig) -> bool:
    model_dir = Path(workdir) / name / "model"
    try:
        meta = ckpt_lib.read_metadata(model_dir)
    except ckpt_lib.CheckpointError:
        return False
    return meta.get("metadata", {}).get("stage_signature") == _stage_signature(cfg, name)


def train_teacher(cfg: TrainConfig, dataset: dict, workdir: Path, progress: bool = True) -> PointNet2:
    """Stage 1: the planar teacher on near-flat states (L_CD + L_CO on XY projections)."""
    model = make_network(cfg.teacher_network, seed=cfg.seed)
    sampler = TripletSampler(dataset["flat"], cfg.seed)

    def loss_fn(m, batch, key, extra):
        return triplet_loss(m, batch, key, cfg.loss, planar=True, with_c2f=False)

    meta = {"train_config": _config_dict(cfg), "stage_signature": _stage_signature(cfg, "teacher")}
    model, _ = run_stage(
        "teacher",
        model,
        loss_fn,
        lambda: sampler.batch(cfg.teacher.batch_size),
        cfg.teacher,
        workdir,
        cfg.seed,
        checkpoint_every=cfg.checkpoint_every,
        log_every=cfg.log_every,
        progress=progress,
        metadata=meta,
    )
    return model


def train_distill(
    cfg: TrainConfig, dataset: dict, teacher: PointNet2, workdir: Path, progress: bool = True
) -> PointNet2:
    """Stage 2: the 3D student regresses the teacher's features on flat and mild states."""
    student = make_network(cfg.student_network, seed=cfg.seed + 1)
    keys = [k for k in ("points", "mask", "viewpoints") if k in dataset["flat"]]
    pool = {k: np.concatenate([dataset["flat"][k], dataset["mild"][k]]) for k in keys}
    rng = np.random.default_rng(cfg.seed + 2)
    t_graph, t_params = nnx.split(teacher)

    def next_batch():
        idx = rng.integers(pool["points"].shape[0], size=cfg.distill.batch_size * 3)
        return {k: v[idx] for k, v in pool.items()}

    def loss_fn(m, batch, key, teacher_params):
        return distill_batch_loss(m, nnx.merge(t_graph, teacher_params), batch, key, cfg.loss)

    student, _ = run_stage(
        "distill", student, loss_fn, next_batch, cfg.distill, workdir, cfg.seed + 1, t_params,
        cfg.checkpoint_every, cfg.log_every, progress,
        {"train_config": _config_dict(cfg), "stage_signature": _stage_signature(cfg, "distill")},
    )  # fmt: skip
    return student


def train_finetune(
    cfg: TrainConfig, dataset: dict, student: PointNet2, workdir: Path, progress: bool = True
) -> PointNet2:
    """Stage 3: fine-tune on 3D deformations with L_CD + L_CO + L_C2F."""
    sampler = TripletSampler(dataset["train"], cfg.seed + 3)

    def loss_fn(m, batch, key, extra):
        return triplet_loss(m, batch, key, cfg.loss, planar=False, with_c2f=True)

    model, _ = run_stage(
        "finetune", student, loss_fn, lambda: sampler.batch(cfg.finetune.batch_size), cfg.finetune, workdir,
        cfg.seed + 3, None, cfg.checkpoint_every, cfg.log_every, progress,
        {"train_config": _config_dict(cfg), "stage_signature": _stage_signature(cfg, "finetune")},
    )  # fmt: skip
    return model


STAGES = ("teacher", "distill", "finetune")


def train_all(
    cfg: TrainConfig,
    workdir: str | Path,
    stages: tuple[str, ...] = STAGES,
    data_dir: str | Path | None = None,
    progress: bool = True,
) -> dict[str, Path]:
    """Run the requested stages in order (a finished stage with the same config is reused).

    Returns ``{stage: exported model folder}``. A stage that needs an earlier one loads it from
    ``workdir/<stage>/model`` (so ``stages=("finetune",)`` fine-tunes an existing distilled model).
    """
    workdir = Path(workdir)
    unknown = set(stages) - set(STAGES)
    if unknown:
        raise ValueError(f"unknown stages {sorted(unknown)}; known: {STAGES}")
    dataset = load_dataset(cfg.data, data_dir, rebuild=True, progress=progress)
    out = {}
    teacher = student = None
    for name in STAGES:
        model_dir = workdir / name / "model"
        if name not in stages:
            continue
        if _stage_done(workdir, name, cfg):
            out[name] = model_dir
            continue
        if name == "teacher":
            teacher = train_teacher(cfg, dataset, workdir, progress)
        elif name == "distill":
            teacher = teacher or ckpt_lib.load_model(workdir / "teacher" / "model")
            student = train_distill(cfg, dataset, teacher, workdir, progress)
        else:
            student = student or ckpt_lib.load_model(workdir / "distill" / "model")
            train_finetune(cfg, dataset, student, workdir, progress)
        out[name] = model_dir
    return out


def train_config_from_dict(d: dict | None) -> TrainConfig:
    """Build a :class:`TrainConfig` from a nested dict (Hydra/YAML); missing keys keep defaults.

    Network entries may name a preset (``"small"``, ``"default"``, ``"tiny"``) via the key
    ``preset`` and override any field.
    """
    from smdjax.dense.network import COMPACT_CONFIG, THIN_CONFIG, TINY_CONFIG

    d = dict(d or {})
    presets = {
        "small": SMALL_CONFIG,
        "compact": COMPACT_CONFIG,
        "thin": THIN_CONFIG,
        "default": NetworkConfig(),
        "tiny": TINY_CONFIG,
    }
    base = TrainConfig()

    def net(key, planar):
        spec = dict(d.pop(key, None) or {})
        preset = presets[spec.pop("preset", "small")]
        merged = {**preset.to_dict(), **spec, "planar": planar}
        return NetworkConfig.from_dict(merged)

    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown train config keys {sorted(unknown)}")
    kwargs = {
        "teacher_network": net("teacher_network", True),
        "student_network": net("student_network", False),
        "data": DataConfig.from_dict({**base.data.to_dict(), **dict(d.pop("data", None) or {})}),
        "loss": LossConfig(**{**dataclasses.asdict(base.loss), **dict(d.pop("loss", None) or {})}),
    }
    for stage in STAGES:
        kwargs[stage] = StageConfig(**{**dataclasses.asdict(getattr(base, stage)), **dict(d.pop(stage, None) or {})})
    kwargs.update(d)
    return TrainConfig(**kwargs)


def train_from_config(cfg: dict) -> dict[str, Path]:
    """Entry point of ``experiments/train_dense.py``: run :func:`train_all` from a plain dict.

    Keys: ``workdir``, ``data_dir`` (optional), ``stages``, ``export`` (optional folder that gets a
    copy of the fine-tuned model), ``progress`` and ``train`` (see :func:`train_config_from_dict`).
    """
    import shutil

    cfg = dict(cfg)
    train_cfg = train_config_from_dict(cfg.get("train"))
    out = train_all(
        train_cfg,
        cfg["workdir"],
        tuple(cfg.get("stages") or STAGES),
        cfg.get("data_dir"),
        bool(cfg.get("progress", True)),
    )
    export = cfg.get("export")
    if export and "finetune" in out:
        export = Path(export)
        if export.exists():
            shutil.rmtree(export)
        shutil.copytree(out["finetune"], export)
        out["export"] = export
    print(json.dumps({k: str(v) for k, v in out.items()}, indent=2))
    return out
