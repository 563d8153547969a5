"""Where a racket's inside fraction goes at the end of the scripted demonstration (a world-side diagnosis).

    python experiments/racket_inside_diagnosis.py --seed 0
    python experiments/racket_inside_diagnosis.py --seed 0 --rigid-mesh racket.obj
    python experiments/racket_inside_diagnosis.py --seed 0 --mesh-boxes   # procedural racket, boxes of its render mesh
    python experiments/racket_inside_diagnosis.py --seed 6 --episode --rigid-mesh racket.obj   # a main-job episode

Runs the demonstration on seed's world instance (``smdjax.world.world_instance``: drawn physics,
world substeps, initial deformation) and prints, for the success check's samples and for
area samples of the racket's render mesh, the inside fraction, how many samples fail each of the
check's tests (``RacketTask.inside_tests``) and where the failing ones lie along the racket's
body x. ``--mesh-boxes`` swaps the procedural racket's capsules for the oriented boxes a user
mesh of it would get (``smdjax.meshes.collision_boxes``), separating the collision model from the
rest of a user mesh (with ``--episode``, in the demonstration's world and the execution's; the
agent's view and model are unchanged). ``--episode`` runs the main job's episode instead (its
defaults and any ``--override``, execution seed ``--seed``, demonstration seed 0) and scores its
final state the same way after the fact.
Both also count the bag's particles inside the racket's collision solids at the end (cloth that
went through the racket) and, for samples failing ``covered``, how far below them the top layer's
nearest particle lies. Writes ``outputs/racket_inside_diagnosis-<variant>-<seed>.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

AREA_SAMPLES = 512


def _report(task, instance, q, pose, body_points) -> dict:
    tests = task.inside_tests(instance, q, pose, body_points)
    failing = ~np.logical_and.reduce(list(tests.values()))
    return {
        "samples": len(body_points),
        "inside_fraction": float(1.0 - failing.mean()),
        "failing_per_test": {name: int((~passed).sum()) for name, passed in tests.items()},
        "failing_body_x_m": [float(x) for x in np.percentile(body_points[failing, 0], [0, 50, 100])]
        if failing.any()
        else None,
    }


def _inside_collision_solids(rigid, pose, points) -> np.ndarray:
    """``(N,)`` bool: world ``points (N, 3)`` [m] inside one of ``rigid``'s capsules or boxes at ``pose``."""
    from smdjax.geometry_np import pose_inverse, quat_to_matrix, transform_points
    from smdjax.meshes import rounded_box_distance

    local = transform_points(pose_inverse(np.asarray(pose, np.float64)), np.asarray(points, np.float64))
    inside = np.zeros(len(local), bool)
    for a_x, a_y, a_z, b_x, b_y, b_z, radius in np.asarray(rigid.capsules).reshape(-1, 7):
        a, b = np.array([a_x, a_y, a_z]), np.array([b_x, b_y, b_z])
        t = np.clip((local - a) @ (b - a) / max((b - a) @ (b - a), 1e-12), 0.0, 1.0)
        inside |= np.linalg.norm(local - (a + t[:, None] * (b - a)), axis=1) < radius
    for row in rigid.box_rows():
        inside |= rounded_box_distance((local - row[:3]) @ quat_to_matrix(row[3:7]), row[7:10], row[10]) < 0.0
    return inside


def _cloth_report(task, instance, q, pose, body_points) -> dict:
    """Bag particles inside the collision solids, and the top layer's depth under uncovered samples."""
    q = np.asarray(q)
    through = {
        layer: int(_inside_collision_solids(instance.scene.rigid, pose, q[instance.regions[layer]]).sum())
        for layer in ("top", "bottom")
    }
    covered = task.inside_tests(instance, q, pose, body_points)["covered"]
    report = {"particles_inside_collision_solids": through, "uncovered_samples": int((~covered).sum())}
    if (~covered).any():
        from smdjax.geometry_np import transform_points

        pts = transform_points(np.asarray(pose, np.float64), np.asarray(body_points, np.float64))[~covered]
        top = q[instance.regions["top"]]
        nearest = top[np.argmin(((pts[:, None, :2] - top[None, :, :2]) ** 2).sum(-1), axis=1)]
        report["top_layer_below_uncovered_samples_m"] = [
            float(x) for x in np.percentile(pts[:, 2] - nearest[:, 2], [0, 50, 100])
        ]
    return report


def _with_mesh_boxes(rigid):
    """``rigid`` (a procedural racket's RigidSpec) colliding as the (rounded) boxes of its render mesh."""
    from smdjax.meshes import TriangleMesh, collision_boxes

    render = TriangleMesh(np.asarray(rigid.mesh_vertices, np.float64), np.asarray(rigid.mesh_faces), "render mesh")
    rows = collision_boxes(render, seed=1, rounded=True)
    return dataclasses.replace(rigid, capsules=np.zeros((0, 7)), boxes=rows[:, :10], box_radii=rows[:, 10])


def _episode_final_state(seed: int, rigid_mesh: str | None, extra: list, mesh_boxes: bool = False):
    """A main-job episode (the run config's defaults and the overrides ``extra``) of ``seed``: its summary,
    instance, final q and pose."""
    from hydra import compose, initialize_config_dir

    from smdjax.pipeline import run_episode
    from smdjax.runner import episode_config

    overrides = ["task=racket", f"seed={seed}"] + ([f"+task_config.rigid_mesh={rigid_mesh}"] if rigid_mesh else [])
    overrides += list(extra)
    with initialize_config_dir(config_dir=str(Path(__file__).parent / "conf"), version_base=None):
        cfg = compose("config", overrides=overrides)
    if mesh_boxes:  # the world's racket collides as boxes; what the agent sees and models is unchanged
        from smdjax.tasks.racket import RacketTask

        sample = RacketTask.sample
        RacketTask.sample = lambda self, cfg, seed: {
            **(d := sample(self, cfg, seed)),
            "rigid": _with_mesh_boxes(d["rigid"]),
        }
    record = run_episode(episode_config(cfg))
    return record.summary, record.instance, record.executed_trajectory[-1], record.executed_poses[-1]


def main() -> None:
    from smdjax.io import write_json_atomic
    from smdjax.meshes import TriangleMesh, sample_surface
    from smdjax.sim import get_backend
    from smdjax.tasks import get_task
    from smdjax.world import world_instance

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="task seed of the world instance")
    parser.add_argument("--rigid-mesh", default=None, help="a user racket mesh (task_config.rigid_mesh)")
    parser.add_argument("--mesh-boxes", action="store_true", help="procedural racket with its render mesh's boxes")
    parser.add_argument("--episode", action="store_true", help="score a main-job episode's final state instead")
    parser.add_argument("--override", action="append", default=[], help="a run-config override for --episode")
    args = parser.parse_args()
    if args.rigid_mesh and args.mesh_boxes:
        parser.error("--mesh-boxes applies to the procedural racket: leave out --rigid-mesh")
    if args.override and not args.episode:
        parser.error("--override applies to --episode")
    if args.episode:
        _episode(args)
        return
    task_config = {"rigid_mesh": args.rigid_mesh} if args.rigid_mesh else {}
    backend = get_backend("newton")
    task = get_task("racket")
    instance, _ = world_instance("racket", task_config, args.seed, backend)
    rigid = instance.scene.rigid
    render = TriangleMesh(np.asarray(rigid.mesh_vertices, np.float64), np.asarray(rigid.mesh_faces), "render mesh")
    if args.mesh_boxes:
        rigid = _with_mesh_boxes(rigid)
        instance = dataclasses.replace(instance, scene=dataclasses.replace(instance.scene, rigid=rigid))
    demo = task.demonstrate(instance, backend)
    q, pose = demo.particle_trajectory[-1], demo.rigid_poses[-1]
    result = {
        "seed": args.seed,
        "rigid": args.rigid_mesh or ("procedural, boxes of its render mesh" if args.mesh_boxes else "procedural"),
        "collision": {"capsules": len(rigid.capsules), "boxes": len(rigid.boxes)},
        "demonstration": {"success": demo.success.success, **demo.success.metrics},
        "check_samples": _report(task, instance, q, pose, np.asarray(instance.extras["check_points"])),
        "render_mesh_area_samples": _report(task, instance, q, pose, sample_surface(render, AREA_SAMPLES, 0)),
        "cloth": _cloth_report(task, instance, q, pose, np.asarray(instance.extras["check_points"])),
    }
    variant = Path(args.rigid_mesh).stem if args.rigid_mesh else ("mesh-boxes" if args.mesh_boxes else "procedural")
    out = Path("outputs") / f"racket_inside_diagnosis-{variant}-{args.seed}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, result)
    print(json.dumps(result, indent=1))


def _episode(args) -> None:
    from smdjax.io import write_json_atomic
    from smdjax.meshes import TriangleMesh, sample_surface
    from smdjax.tasks import get_task

    task = get_task("racket")
    summary, instance, q, pose = _episode_final_state(args.seed, args.rigid_mesh, args.override, args.mesh_boxes)
    rigid = instance.scene.rigid
    render = TriangleMesh(np.asarray(rigid.mesh_vertices, np.float64), np.asarray(rigid.mesh_faces), "render mesh")
    checks = np.asarray(instance.extras["check_points"])
    result = {
        "seed": args.seed,
        "rigid": args.rigid_mesh or ("procedural, boxes of its render mesh" if args.mesh_boxes else "procedural"),
        "collision": {"capsules": len(rigid.capsules), "boxes": len(rigid.boxes)},
        "overrides": args.override,
        "episode": {k: summary.get(k) for k in ("success", "success_reason", "success_metrics", "failure_module")},
        "check_samples": {**_report(task, instance, q, pose, checks), **_cloth_report(task, instance, q, pose, checks)},
        "render_mesh_area_samples": _report(task, instance, q, pose, sample_surface(render, AREA_SAMPLES, 0)),
    }
    variant = (Path(args.rigid_mesh).stem if args.rigid_mesh else "procedural") + (
        "-mesh-boxes" if args.mesh_boxes else ""
    )
    variant += "".join("-" + o.split("=")[-1] for o in args.override)
    out = Path("outputs") / f"racket_inside_diagnosis-episode-{variant}-{args.seed}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, result)
    # the final state, to look at: world particles (P, 3) and tool pose (7,) [m], the layers' particle ids
    np.savez_compressed(
        out.with_suffix(".npz"),
        q=np.asarray(q),
        pose=np.asarray(pose),
        top=instance.regions["top"],
        bottom=instance.regions["bottom"],
        body_points=checks,
    )
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
