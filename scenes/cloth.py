"""Procedural cloth meshes with a template parametrisation and ordered skeleton points.

Every deformable in smdjax is a :class:`ClothMesh`. Besides vertices and faces it carries the
*template coordinates* of each vertex (a shared parametrisation of the shape family: two objects of
one family have corresponding points at equal template coordinates) and an ordered list of
*skeleton points* (vertex indices). These give the dense model its cross-object ground truth and
``smdjax.sparse`` its deformable structural keypoints K_d.

Generators here are pure numpy functions of their size parameters.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class ClothMesh:
    """A triangle-mesh deformable.

    Attributes:
      vertices: ``(V, 3)`` [m], in the object's canonical frame (flat on z = 0 plane when laid out).
      faces: ``(F, 3)`` int32.
      template: ``(V, 3)`` template coordinates in ``[0, 1]`` (u, v along the object, w = layer or
        depth), shared by every object of the family.
      skeleton: ``(S,)`` int32 vertex indices, in a fixed family-wide order (the N_d skeleton points).
      regions: named vertex index sets (for instance ``"opening_top"``) used by plans and grasps.
      family: family name (``"bag"``, ``"shirt"``, ``"backpack"``).
      springs: ``(S, 2)`` int32 vertex pairs joined by springs at their rest distance (padding
        between layers, stitches); the simulator adds them to the cloth.
      skeleton_template: ``(S, 3)`` the template coordinates that the skeleton points stand for
        across the family, or ``None``: those of the skeleton vertices. The skeleton is snapped to
        vertices, so objects meshed at different resolutions put their k-th skeleton vertex at
        different template coordinates; a family-wide set (for instance one reference object's)
        keeps the k-th points of two objects the same point of the family.
    """

    vertices: np.ndarray
    faces: np.ndarray
    template: np.ndarray
    skeleton: np.ndarray
    regions: dict
    family: str
    springs: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2), np.int32))
    skeleton_template: np.ndarray | None = None

    def skeleton_coordinates(self) -> np.ndarray:
        """``(S, 3)`` the family template coordinates of the skeleton points (see ``skeleton_template``)."""
        if self.skeleton_template is not None:
            return np.asarray(self.skeleton_template, np.float64)
        return np.asarray(self.template, np.float64)[np.asarray(self.skeleton)]

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])


def grid_faces(index: np.ndarray) -> np.ndarray:
    """Triangles of a structured grid ``index (nx, ny)`` of vertex ids (alternating diagonals)."""
    faces = []
    nx, ny = index.shape
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = index[i, j], index[i + 1, j], index[i + 1, j + 1], index[i, j + 1]
            if (i + j) % 2 == 0:
                faces += [(a, b, c), (a, c, d)]
            else:
                faces += [(a, b, d), (b, c, d)]
    return np.asarray(faces, np.int32)


def make_pocket(
    length: float,
    width: float,
    cells_x: int,
    cells_y: int,
    layer_gap: float = 0.004,
    family: str = "bag",
    skeleton_shape: tuple[int, int] = (8, 5),
    padded: bool = False,
) -> ClothMesh:
    """Two cloth layers stitched on three sides: closed at x = 0 and at y = +-width/2, open at x = length.

    The bottom layer lies at z = 0, the top layer ``layer_gap`` above it; stitched boundary
    vertices are shared by both layers (a pocket). Template coordinates are
    ``(x / length, y / width + 1/2, layer)``. The skeleton is a ``skeleton_shape`` grid on each
    layer (bottom first), ``2 * prod(skeleton_shape)`` points ordered by (layer, u, v).

    With ``padded=True`` each interior top vertex is joined to the bottom vertex below it by a
    spring (``springs``), a model of a padded bag whose top layer keeps its height.

    Regions: ``opening_top`` / ``opening_bottom`` (vertices of each layer on the open edge, from
    -y to +y), ``closed_end`` (stitched edge at x = 0), ``bottom`` / ``top`` (all vertices of each layer).
    """
    if cells_x < 2 or cells_y < 2:
        raise ValueError(f"a pocket needs at least 2x2 cells, got {cells_x}x{cells_y}")
    nx, ny = cells_x + 1, cells_y + 1
    xs = np.linspace(0.0, length, nx)
    ys = np.linspace(-0.5 * width, 0.5 * width, ny)
    verts, tmpl = [], []
    bottom = np.zeros((nx, ny), np.int32)
    for i in range(nx):
        for j in range(ny):
            bottom[i, j] = len(verts)
            verts.append((xs[i], ys[j], 0.0))
            tmpl.append((xs[i] / length, ys[j] / width + 0.5, 0.0))
    top = np.zeros((nx, ny), np.int32)
    for i in range(nx):
        for j in range(ny):
            stitched = i == 0 or j == 0 or j == ny - 1
            if stitched:
                top[i, j] = bottom[i, j]
            else:
                top[i, j] = len(verts)
                verts.append((xs[i], ys[j], layer_gap))
                tmpl.append((xs[i] / length, ys[j] / width + 0.5, 1.0))
    faces_bottom = grid_faces(bottom)[:, ::-1]  # bottom layer faces point down (outward)
    faces_top = grid_faces(top)
    faces = np.concatenate([faces_bottom, faces_top]).astype(np.int32)

    su, sv = skeleton_shape
    iu = np.round(np.linspace(1, nx - 1, su)).astype(int)
    iv = np.round(np.linspace(1, ny - 2, sv)).astype(int)
    skeleton = [layer[i, j] for layer in (bottom, top) for i in iu for j in iv]
    regions = {
        "opening_top": top[nx - 1, 1 : ny - 1].copy(),
        "opening_bottom": bottom[nx - 1, 1 : ny - 1].copy(),
        "closed_end": bottom[0, :].copy(),
        "bottom": np.unique(bottom),
        "top": np.unique(top[1:, 1 : ny - 1]),
    }
    springs = np.zeros((0, 2), np.int32)
    if padded:
        inner = [(bottom[i, j], top[i, j]) for i in range(1, nx) for j in range(1, ny - 1)]
        springs = np.asarray(inner, np.int32)
    return ClothMesh(
        springs=springs,
        vertices=np.asarray(verts, np.float64),
        faces=faces,
        template=np.asarray(tmpl, np.float64),
        skeleton=np.asarray(skeleton, np.int32),
        regions=regions,
        family=family,
    )
