"""Meshes a user might bring, generated here (tests/data holds the OBJ files made from them).

* :func:`open_bag`: a flattened elliptical tube sewn flat at x = 0 and open at x = length: a bag
  with one opening and no named regions (not the procedural pocket).
* :func:`racket_obj`: the procedural racket's render mesh, optionally turned head along -x.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parent / "data"
OPEN_BAG_OBJ = DATA / "open_bag.obj"


def open_bag(length=0.8, width=0.36, height=0.05, rings=16, around=24) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (V, 3) [m], faces (F, 3))`` of a flattened elliptical tube along +x, open at
    x = length and pressed flat into a seam at x = 0 (a pillowcase: the first ring's upper and lower
    points are welded); ring points are evenly spaced along the ellipse (even edge lengths)."""
    fine = np.linspace(0.0, 2.0 * np.pi, 4001)
    arc = np.concatenate(
        [[0.0], np.cumsum(np.hypot(np.diff(0.5 * width * np.cos(fine)), np.diff(0.5 * height * np.sin(fine))))]
    )
    theta = np.interp(np.linspace(0.0, arc[-1], around, endpoint=False), arc, fine)
    ring = np.stack([np.zeros(around), 0.5 * width * np.cos(theta), 0.5 * height * (1 + np.sin(theta))], 1)
    # ring 0: the seam; point j and point around - j meet at mid height
    seam_of = np.minimum(np.arange(around), (around - np.arange(around)) % around)
    seam = ring[: around // 2 + 1] * np.array([1.0, 1.0, 0.0]) + np.array([0.0, 0.0, 0.5 * height])
    vertices = [seam] + [ring + np.array([x, 0.0, 0.0]) for x in np.linspace(0.0, length, rings + 1)[1:]]
    vertices = np.concatenate(vertices)

    def vid(i, j):
        return seam_of[j] if i == 0 else len(seam) + (i - 1) * around + j

    faces = []
    for i in range(rings):
        for j in range(around):
            a, b, c, d = vid(i, j), vid(i, (j + 1) % around), vid(i + 1, j), vid(i + 1, (j + 1) % around)
            faces += [(a, b, d), (a, d, c)]
    return vertices, np.asarray(faces, np.int64)


def write_obj(path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def racket_obj(path, head_along_minus_x: bool = False, seed: int = 0) -> Path:
    """The procedural tennis racket of ``seed`` as an OBJ, its head along +x (or turned to -x by
    a half turn about z)."""
    from smdjax.scenes.racket import make_racket, sample_racket

    params = sample_racket("tennis", np.random.default_rng(seed), (1.0, 1.0))
    spec = make_racket(params, seed=seed)
    v = np.asarray(spec.mesh_vertices, np.float64)
    if head_along_minus_x:
        v = v * np.array([-1.0, -1.0, 1.0])
    return write_obj(path, v, np.asarray(spec.mesh_faces))


if __name__ == "__main__":  # regenerate tests/data/open_bag.obj
    print(write_obj(OPEN_BAG_OBJ, *open_bag()))
