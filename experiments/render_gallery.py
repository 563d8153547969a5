"""Gallery of the four tasks: initial state, demonstration final state, keypoints, camera view.

    python experiments/render_gallery.py                  # docs/gallery.png, seed 0, all tasks
    python experiments/render_gallery.py --tasks hanger book --seed 3 --out /tmp/g.png

One row per task: (1) the initial scene, (2) the final state of the scripted demonstration with
its success verdict, (3) structural keypoints K_r (rigid, FPS) and K_d (deformable skeleton) with
C_sparse pairs, (4) the fused point cloud the front and side depth cameras see of the final state
(segmented: rigid / deformable / loose). Thin entry point: the work is in ``smdjax``.
"""

from __future__ import annotations

import argparse
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from smdjax.scenes.primitives import transform_points_np  # noqa: E402

from smdjax import observe  # noqa: E402
from smdjax.tasks import get_task, registered_tasks  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
UPPER = ("front", "top")
TAU = 0.06  # [m] C_sparse distance threshold for the figure
COLORS = {"upper": "#d62728", "lower": "#1f77b4", "rigid": "#222222", "loose": "#2ca02c"}


def _layers(instance):
    upper = next((instance.regions[k] for k in UPPER if k in instance.regions), np.zeros(0, int))
    lower = np.setdiff1d(np.arange(instance.scene.cloth.num_particles), upper)
    return upper, lower


def _draw_state(ax, instance, q, pose, title, alpha=1.0):
    upper, lower = _layers(instance)
    n = instance.scene.cloth.num_particles
    rig = transform_points_np(np.asarray(pose, np.float64), instance.scene.rigid.surface_points)
    ax.scatter(*q[lower].T, s=3, c=COLORS["lower"], alpha=alpha, depthshade=False)
    ax.scatter(*q[upper].T, s=3, c=COLORS["upper"], alpha=alpha, depthshade=False)
    ax.scatter(*rig.T, s=1, c=COLORS["rigid"], alpha=alpha, depthshade=False)
    if q.shape[0] > n:
        ax.scatter(*q[n:].T, s=12, c=COLORS["loose"], alpha=alpha, depthshade=False)
    ax.set_title(title, fontsize=8)
    _frame(ax, np.concatenate([q, rig]))


def _frame(ax, pts):
    lo, hi = pts.min(0), pts.max(0)
    c, r = 0.5 * (lo + hi), 0.5 * max(np.max(hi - lo), 0.1)
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(0.0, r)
    ax.view_init(elev=35, azim=-60)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zticks([])


def _keypoints(ax, instance, q, pose):
    from smdjax import sparse

    _draw_state(ax, instance, q, pose, "", alpha=0.15)
    rig = transform_points_np(np.asarray(pose, np.float64), instance.scene.rigid.surface_points)
    kr_idx = sparse.rigid_keypoints(rig, 40)
    kr, kd = rig[kr_idx], q[instance.deformable_skeleton]
    ax.scatter(*kr.T, s=10, c="#ff7f0e", depthshade=False)
    ax.scatter(*kd.T, s=10, c="#9467bd", depthshade=False)
    text = f"K_r {len(kr)}, K_d {len(kd)}"
    try:
        cs = sparse.sparse_correspondences(kr, kd, instance.scene.rigid.surface_points[kr_idx], TAU)
        for i, j in zip(cs.rigid_indices, cs.deformable_indices):
            ax.plot(*np.stack([kr[i], kd[j]]).T, c="k", lw=1.5)
        text += f", C_sparse {cs.num_pairs} (tau {TAU} m)"
    except sparse.DegenerateKeypointsError as err:
        text += f", no C_sparse: {str(err)[:40]}"
    ax.set_title(text, fontsize=8)


def _camera(ax, instance, q, pose, seed):
    meshes = observe.scene_meshes(instance.scene, q, pose)
    obs = observe.observe(observe.default_cameras(), meshes, np.random.default_rng(seed))
    colors = {
        observe.RIGID_ID: COLORS["rigid"],
        observe.DEFORMABLE_ID: COLORS["upper"],
        observe.LOOSE_ID: COLORS["loose"],
    }
    for oid, col in colors.items():
        pts = obs.object_cloud(oid).points
        if len(pts):
            ax.scatter(*pts.T, s=2, c=col, depthshade=False)
    counts = {k: int(np.sum(obs.object_id == k)) for k in colors}
    ax.set_title(f"cameras (front+side, noisy): rigid {counts[1]}, cloth {counts[2]} pts", fontsize=8)
    _frame(ax, np.concatenate([q, obs.points]) if obs.num_points else q)


def render(task_names, seed: int, out: pathlib.Path) -> list[str]:
    """Render the gallery to ``out``; returns one summary line per task."""
    from smdjax.sim import get_backend

    backend = get_backend("newton")
    fig = plt.figure(figsize=(16, 3.6 * len(task_names)))
    lines = []
    for row, name in enumerate(task_names):
        task = get_task(name)
        inst = task.build(None, seed)
        q0 = np.asarray(inst.scene.cloth.vertices, np.float64)
        if inst.scene.loose_particles.shape[0]:
            q0 = np.concatenate([q0, inst.scene.loose_particles])
        axes = [fig.add_subplot(len(task_names), 4, 4 * row + k + 1, projection="3d") for k in range(4)]
        _draw_state(axes[0], inst, q0, inst.rigid_initial_pose, f"{name} (seed {seed}): initial")
        try:
            demo = task.demonstrate(inst, backend)
        except Exception as err:  # a failed demonstration is shown, not hidden
            for ax in axes[1:]:
                ax.set_title(f"demonstration failed: {type(err).__name__}", fontsize=8)
            lines.append(f"{name}: demonstration raised {type(err).__name__}: {err}")
            continue
        qf, pf = np.asarray(demo.particle_trajectory[-1], np.float64), demo.rigid_poses[-1]
        verdict = "success" if demo.success.success else "failure"
        _draw_state(axes[1], inst, qf, pf, f"demonstration final: {verdict}\n{demo.success.reason[:60]}")
        _keypoints(axes[2], inst, qf, pf)
        _camera(axes[3], inst, qf, pf, seed)
        lines.append(f"{name}: {verdict} ({demo.success.reason})")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=70)
    plt.close(fig)
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="*", default=None, help="task names (default: all registered)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "docs" / "gallery.png")
    args = parser.parse_args()
    names = args.tasks or list(registered_tasks())
    for line in render(names, args.seed, args.out):
        print(line)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
