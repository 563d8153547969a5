"""Where a racket's inside fraction goes at the end of the scripted demonstration (a world-side diagnosis).

    python experiments/racket_inside_diagnosis.py --seed 0
    python experiments/racket_inside_diagnosis.py --seed 0 --rigid-mesh racket.obj
    python experiments/racket_inside_diagnosis.py --seed 0 --mesh-boxes   # procedural racket, boxes of its render mesh

Runs the demonstration on seed's world instance (``smdjax.world.world_instance``: drawn physics,
world substeps, initial deformation) and prints, for the success check's samples and for
area samples of the racket's render mesh, the inside fraction, how many samples fail each of the
check's tests (``RacketTask.inside_tests``) and where the failing ones lie along the racket's
body x. ``--mesh-boxes`` swaps the procedural racket's capsules for the oriented boxes a user
mesh of it would get (``smdjax.meshes.collision_boxes``), separating the collision model from the
rest of a user mesh. Writes ``outputs/racket_inside_diagnosis-<variant>-<seed>.json``.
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


def main() -> None:
    from smdjax.io import write_json_atomic
    from smdjax.meshes import TriangleMesh, collision_boxes, sample_surface
    from smdjax.sim import get_backend
    from smdjax.tasks import get_task
    from smdjax.world import world_instance

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="task seed of the world instance")
    parser.add_argument("--rigid-mesh", default=None, help="a user racket mesh (task_config.rigid_mesh)")
    parser.add_argument("--mesh-boxes", action="store_true", help="procedural racket with its render mesh's boxes")
    args = parser.parse_args()
    if args.rigid_mesh and args.mesh_boxes:
        parser.error("--mesh-boxes applies to the procedural racket: leave out --rigid-mesh")
    task_config = {"rigid_mesh": args.rigid_mesh} if args.rigid_mesh else {}
    backend = get_backend("newton")
    task = get_task("racket")
    instance, _ = world_instance("racket", task_config, args.seed, backend)
    rigid = instance.scene.rigid
    render = TriangleMesh(np.asarray(rigid.mesh_vertices, np.float64), np.asarray(rigid.mesh_faces), "render mesh")
    if args.mesh_boxes:
        rigid = dataclasses.replace(rigid, capsules=np.zeros((0, 7)), boxes=collision_boxes(render, seed=1))
        instance = dataclasses.replace(instance, scene=dataclasses.replace(instance.scene, rigid=rigid))
    demo = task.demonstrate(instance, backend)
    q, pose = demo.particle_trajectory[-1], demo.rigid_poses[-1]
    result = {
        "seed": args.seed,
        "rigid": args.rigid_mesh or ("procedural, boxes of its render mesh" if args.mesh_boxes else "procedural"),
        "collision": {"capsules": len(rigid.capsules), "boxes": len(rigid.boxes)},
        "demonstration": {"success": demo.success.success, **demo.success.metrics},
        "check_samples": _report(task, instance, q, pose, np.asarray(rigid.surface_points)),
        "render_mesh_area_samples": _report(task, instance, q, pose, sample_surface(render, AREA_SAMPLES, 0)),
    }
    variant = Path(args.rigid_mesh).stem if args.rigid_mesh else ("mesh-boxes" if args.mesh_boxes else "procedural")
    out = Path("outputs") / f"racket_inside_diagnosis-{variant}-{args.seed}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, result)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
