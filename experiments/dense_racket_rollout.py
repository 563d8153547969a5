"""Simulate the racket task's scripted demonstration and save what the dense tracker needs.

Writes an ``.npz`` with the particle trajectory ``(F+1, P, 3)`` [m], rigid poses ``(F+1, 7)``, the
cloth faces, template coordinates and skeleton indices, so that the tracking evaluation
(``experiments/eval_dense_tracking.py``) can observe every frame with the task cameras without
rerunning the simulator.

    python experiments/dense_racket_rollout.py --seed 0 --out ~/.cache/smdjax/dense/racket_seed0.npz
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    import smdjax.sim
    import smdjax.tasks

    task = smdjax.tasks.get_task("racket")
    inst = task.build({}, args.seed)
    t = time.time()
    demo = task.demonstrate(inst, smdjax.sim.get_backend("newton"))
    seconds = time.time() - t
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        args.out,
        particle_trajectory=np.asarray(demo.particle_trajectory, np.float32),
        rigid_poses=np.asarray(demo.rigid_poses, np.float32),
        faces=np.asarray(inst.scene.cloth.faces, np.int32),
        template=np.asarray(inst.deformable_template, np.float32),
        skeleton=np.asarray(inst.deformable_skeleton, np.int32),
        rigid_vertices=np.asarray(inst.scene.rigid.mesh_vertices, np.float32),
        rigid_faces=np.asarray(inst.scene.rigid.mesh_faces, np.int32),
        seed=args.seed,
        demo_seconds=seconds,
    )
    print(f"racket seed {args.seed}: {demo.particle_trajectory.shape} frames in {seconds:.1f} s -> {args.out}")


if __name__ == "__main__":
    main()
