"""Deformed states of the tasks' own objects, simulated by the project's simulator (dense-model data).

For one task instance (``task.build(config, seed)``: the task's deformable, rigid tool and loose
particles at rest) :func:`simulate_instance` runs one batched rollout of ``worlds`` worlds, each a
seeded perturbation of the kind a task produces, and keeps two frames of each world:

* ``pinch_drag``: a random cloth particle pinched, lifted 2-8 cm, dragged 2-10 cm, put down and
  released, then the cloth settles (kept: mid-drag while held, and settled);
* ``drop``: the cloth lifted 1-6 cm, tilted 0-10 deg, released and settled (mid-fall, settled);
* ``lift``: robot A's own grasp (``scene.grasp_indices``, the task's hold) lifted 4-16 cm and
  pulled -3..+6 cm towards the opening, held to the end (lifting, held);
* ``insert``: as ``lift``, and the rigid tool moved from its start pose 30-100% of the way to the
  deformable's centre, held inside or against the cloth (half way, end).

Every world has its own seed, so a state is reproducible from ``(task, seed, world)``. States
``(S, P, 3)`` [m] (cloth then loose particles), rigid poses ``(S, 7)`` and labels are cached
per instance (one ``.npz`` each, written atomically) under ``cache_dir``; :func:`ensure_states`
only simulates the instances that are missing, so an interrupted generation resumes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

STATES_VERSION = "smdjax.dense.sim_states/1"
KINDS = ("pinch_drag", "drop", "lift", "insert")
#: The deformable family of each task's object (reported per family).
TASK_FAMILY = {"racket": "racket bag", "peanuts": "peanuts bag", "hanger": "shirt", "book": "backpack"}
TASKS = tuple(TASK_FAMILY)


@dataclasses.dataclass(frozen=True)
class SimStatesConfig:
    """What :func:`simulate_instance` simulates (part of the cache key).

    Attributes:
      worlds_per_kind: worlds of each kind in one rollout, in :data:`KINDS` order.
      move_frames: frames of each move (lift, drag, put down) [frames of ``scene.frame_dt``].
      settle_frames: frames of settling at the end.
      keep_frames: the frames kept of every world (default: the end of the second move, the end).
    """

    worlds_per_kind: tuple[int, ...] = (2, 2, 2, 2)
    move_frames: int = 15
    settle_frames: int = 30
    keep_frames: tuple[int, ...] = (30, 75)

    def __post_init__(self):
        if len(self.worlds_per_kind) != len(KINDS):
            raise ValueError(f"worlds_per_kind needs one count per kind {KINDS}, got {self.worlds_per_kind}")
        if max(self.keep_frames) > self.num_frames:
            raise ValueError(f"keep_frames {self.keep_frames} beyond the rollout's {self.num_frames} frames")

    @property
    def num_frames(self) -> int:
        return 3 * self.move_frames + self.settle_frames

    def key(self) -> str:
        blob = json.dumps({"version": STATES_VERSION, **dataclasses.asdict(self)}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:12]


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _ramp(frames: int) -> np.ndarray:
    return np.linspace(0.0, 1.0, frames + 1)[1:]


def _world_plan(kind: str, instance, rng: np.random.Generator, cfg: SimStatesConfig, slot: int):
    """Start positions ``(P, 3)``, grasp targets ``(F + 1, G, 4)`` and rigid poses ``(F + 1, 7)`` of one world.

    Slots ``0..G0-1`` are the task's own grasp (``scene.grasp_indices``); slot ``slot`` is this
    world's pinch particle (already chosen by the caller).
    """
    scene = instance.scene
    q0 = scene.initial_positions().astype(np.float64)
    n_cloth = scene.cloth.num_particles
    m, f = cfg.move_frames, cfg.num_frames
    pose0 = np.asarray(instance.rigid_initial_pose, np.float64)
    poses = np.broadcast_to(pose0, (f + 1, 7)).copy()
    targets = np.zeros((f + 1, slot + 1, 4))
    q = q0.copy()
    g0 = np.asarray(scene.grasp_indices)
    targets[:, : g0.size, :3] = q0[g0]
    if kind == "drop":
        cloth = q0[:n_cloth]
        centre = cloth.mean(0)
        phi = rng.uniform(0, 2 * np.pi)
        rot = _rotation(np.array([np.cos(phi), np.sin(phi), 0.0]), np.deg2rad(rng.uniform(0, 10)))
        moved = (cloth - centre) @ rot.T + centre
        moved[:, 2] += rng.uniform(0.01, 0.06) + (cloth[:, 2].min() - moved[:, 2].min())
        q[:n_cloth] = moved
        return q, targets, poses
    if kind == "pinch_drag":
        start = targets[0, slot, :3] = q0[instance.extras["_pinch"]]
        lift = np.array([0, 0, rng.uniform(0.02, 0.08)])
        ang = rng.uniform(0, 2 * np.pi)
        drag = np.array([np.cos(ang), np.sin(ang), 0.0]) * rng.uniform(0.02, 0.10)
        path = [start]
        path += [start + lift * t for t in _ramp(m)]
        path += [start + lift + drag * t for t in _ramp(m)]
        path += [start + drag + lift * (1 - t) for t in _ramp(m)]
        path += [path[-1]] * cfg.settle_frames
        targets[:, slot, :3] = np.asarray(path)
        targets[: 3 * m + 1, slot, 3] = 1.0
        return q, targets, poses
    # lift / insert: the task's own grasp, lifted and pulled, held to the end
    grasp = q0[g0]
    opening_dir = grasp.mean(0)[:2] - q0[:n_cloth].mean(0)[:2]
    opening_dir = opening_dir / max(np.linalg.norm(opening_dir), 1e-9)
    lift = np.array([0, 0, rng.uniform(0.04, 0.16)])
    pull = np.append(opening_dir * rng.uniform(-0.03, 0.06), 0.0)
    path = [np.zeros(3)]
    path += [lift * t for t in _ramp(m)]
    path += [lift + pull * t for t in _ramp(m)]
    path += [lift + pull] * (f - 2 * m)
    targets[:, : g0.size, :3] = grasp[None] + np.asarray(path)[:, None, :]
    targets[:, : g0.size, 3] = 1.0
    if kind == "insert":
        goal = q0[:n_cloth].mean(0)
        share = rng.uniform(0.3, 1.0)
        frames = np.arange(f + 1)
        t = np.clip((frames - m) / max(f - m - cfg.settle_frames // 2, 1), 0.0, 1.0)[:, None]
        delta = np.append((goal[:2] - pose0[:2]) * share, 0.0)
        poses[:, :3] = pose0[:3] + t * delta
    return q, targets, poses


def _healthy(traj: np.ndarray, scene) -> np.ndarray:
    """``(W,)`` bool: the world's trajectory is finite, inside the scene and not blown up."""
    finite = np.all(np.isfinite(traj), axis=(1, 2, 3))
    inside = np.all(np.abs(np.nan_to_num(traj)) < min(scene.max_extent, 5.0), axis=(1, 2, 3))
    step = np.linalg.norm(np.diff(np.nan_to_num(traj), axis=1), axis=-1).max(axis=(1, 2))
    return finite & inside & (step < scene.max_speed * scene.frame_dt)


def simulate_instance(task: str, seed: int, cfg: SimStatesConfig = SimStatesConfig(), backend=None) -> dict:
    """Simulate the deformed states of instance ``seed`` of ``task`` (one batched rollout).

    Returns ``{"q": (S, P, 3) [m], "rigid_pose": (S, 7), "kind": (S,) index into KINDS,
    "world": (S,), "frame": (S,)}`` for the healthy worlds (a world whose rollout blew up is
    dropped and counted in ``"dropped"``).
    """
    import jax.numpy as jnp

    from smdjax.sim import get_backend
    from smdjax.sim.base import SimState
    from smdjax.tasks import get_task

    backend = backend or get_backend("newton")
    instance = get_task(task).build({}, int(seed))
    scene = instance.scene
    n_cloth = scene.cloth.num_particles
    g0 = np.asarray(scene.grasp_indices, np.int32)
    kinds = [k for k, c in zip(KINDS, cfg.worlds_per_kind) for _ in range(c)]
    worlds = len(kinds)
    rngs = [np.random.default_rng([int(seed), 104729, w]) for w in range(worlds)]
    pinch = np.array([int(r.integers(n_cloth)) for r in rngs], np.int32)
    slots = np.concatenate([g0, pinch])
    f = cfg.num_frames
    q_start = np.zeros((worlds, scene.initial_positions().shape[0], 3))
    targets = np.zeros((worlds, f + 1, slots.size, 4))
    poses = np.zeros((worlds, f + 1, 7))
    for w, kind in enumerate(kinds):
        inst_w = dataclasses.replace(instance, extras={**instance.extras, "_pinch": int(pinch[w])})
        q, t, p = _world_plan(kind, inst_w, rngs[w], cfg, g0.size + w)
        q_start[w] = q
        targets[w, :, : t.shape[1]] = t
        targets[w, :, t.shape[1] :, :3] = scene.initial_positions()[slots[t.shape[1] :]]
        poses[w] = p
    sim_scene = dataclasses.replace(scene, grasp_indices=slots)
    rollout = backend.make_rollout(sim_scene, worlds, f)
    qj = jnp.asarray(q_start, jnp.float32)
    _, traj = rollout(
        SimState(qj, jnp.zeros_like(qj)), jnp.asarray(poses, jnp.float32), jnp.asarray(targets, jnp.float32)
    )
    traj = np.asarray(traj)
    ok = _healthy(traj, scene)
    keep = np.asarray(cfg.keep_frames)
    out = {k: [] for k in ("q", "rigid_pose", "kind", "world", "frame")}
    for w in np.flatnonzero(ok):
        for fr in keep:
            out["q"].append(traj[w, fr])
            out["rigid_pose"].append(poses[w, fr])
            out["kind"].append(KINDS.index(kinds[w]))
            out["world"].append(w)
            out["frame"].append(fr)
    res = {k: np.asarray(v) for k, v in out.items()}
    res["q"] = res["q"].astype(np.float32)
    res["rigid_pose"] = res["rigid_pose"].astype(np.float32)
    res["dropped"] = np.int32(worlds - ok.sum())
    return res


def default_cache_dir() -> Path:
    """``$SMDJAX_DENSE_CACHE/sim_states`` or ``~/.cache/smdjax/dense/sim_states``."""
    env = os.environ.get("SMDJAX_DENSE_CACHE")
    root = Path(env) if env else Path.home() / ".cache" / "smdjax" / "dense"
    return root / "sim_states"


def state_file(cache_dir: Path, cfg: SimStatesConfig, task: str, seed: int) -> Path:
    return Path(cache_dir) / cfg.key() / f"{task}-{int(seed)}.npz"


def load_states(path: Path) -> dict:
    """One instance's cached states (raises ``ValueError`` naming the file if it is unreadable)."""
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:
        raise ValueError(f"dense sim-state cache {path}: unreadable ({e}); delete it to re-simulate") from e


def ensure_states(tasks, seeds, cfg: SimStatesConfig = SimStatesConfig(), cache_dir=None, progress=True) -> dict:
    """``{(task, seed): states}`` for every pair, simulating (and caching) only the missing ones."""
    from tqdm import tqdm

    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    pairs = [(t, int(s)) for t in tasks for s in seeds]
    missing = [p for p in pairs if not state_file(cache_dir, cfg, *p).is_file()]
    backend = None
    for task, seed in tqdm(missing, desc="dense sim states", disable=not progress or not missing):
        if backend is None:
            from smdjax.sim import get_backend

            backend = get_backend("newton")
        states = simulate_instance(task, seed, cfg, backend)
        path = state_file(cache_dir, cfg, task, seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".npz", dir=path.parent)
        os.close(fd)
        np.savez(tmp, **states)
        os.replace(tmp, path)
    return {p: load_states(state_file(cache_dir, cfg, *p)) for p in pairs}


def main(argv=None) -> None:
    """``python -m smdjax.dense.sim_states --tasks racket book --seeds 0 12``: fill the cache."""
    import argparse

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--seeds", nargs=2, type=int, required=True, metavar=("FIRST", "STOP"))
    p.add_argument("--cache", type=Path, default=None)
    a = p.parse_args(argv)
    ensure_states(a.tasks, range(*a.seeds), cache_dir=a.cache)


if __name__ == "__main__":
    main()
