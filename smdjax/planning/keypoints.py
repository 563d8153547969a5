"""The keypoints a planner may refer to: what is drawn on the annotated image.

Global id convention (stated in the prompt and drawn on the image): with ``N_r`` annotated rigid
keypoints and ``N_d`` annotated deformable keypoints,

* rigid keypoint ``i`` (row ``i`` of ``rigid_points``) has global id ``i``, ``0 <= i < N_r``;
* deformable keypoint ``j`` (row ``j`` of ``deformable_points``) has global id ``N_r + j``.

The annotated set is usually a small candidate subset of the structural keypoints K_r, K_d (the
endpoints of C_sparse plus a few keypoints of the named regions), not all of them: a VLM cannot
read hundreds of numbered dots. ``rigid_source_indices`` / ``deformable_source_indices`` map each
annotated keypoint back to the caller's arrays (rows of K_r / K_d, or point indices).
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping, Sequence

import numpy as np

DEFAULT_GRASP_REGION_SIZE = 3
"""Rigid keypoints nearest the grasp point that form the ``"grasp"`` rigid region."""

GRASP_REGION = "grasp"

DEFAULT_MAX_FALLBACK_DISTANCE_M = 0.02
"""How far [m] a keypoint may lie from a region that contains no keypoint and still stand for it."""


def _ids_tuple(ids) -> tuple[int, ...]:
    return tuple(int(i) for i in np.asarray(ids, dtype=np.int64).reshape(-1))


@dataclasses.dataclass(frozen=True, eq=False)
class AnnotatedKeypoints:
    """Keypoints shown to the planner, with their global ids, named regions and C_sparse.

    Attributes:
      rigid_points: ``(N_r, 3)`` [m] world positions of the annotated rigid keypoints (ids ``0..N_r-1``).
      deformable_points: ``(N_d, 3)`` [m] world positions of the annotated deformable keypoints
        (ids ``N_r..N_r+N_d-1``).
      deformable_regions: region name (e.g. ``"opening_top"``) -> ordered global ids of deformable
        keypoints in that region.
      rigid_regions: region name (e.g. ``"grasp"``) -> ordered global ids of rigid keypoints.
      sparse_pairs: ``((rigid_id, deformable_id), ...)`` global ids of C_sparse (computed at run time).
      rigid_source_indices: ``(N_r,)`` index of each annotated rigid keypoint in the caller's source
        array (a row of K_r, or a surface point index).
      deformable_source_indices: ``(N_d,)`` index of each annotated deformable keypoint in the
        caller's source array (a row of K_d, or a particle index when region anchors were added).
    """

    rigid_points: np.ndarray
    deformable_points: np.ndarray
    deformable_regions: Mapping[str, tuple[int, ...]] = dataclasses.field(default_factory=dict)
    rigid_regions: Mapping[str, tuple[int, ...]] = dataclasses.field(default_factory=dict)
    sparse_pairs: tuple[tuple[int, int], ...] = ()
    rigid_source_indices: np.ndarray | None = None
    deformable_source_indices: np.ndarray | None = None

    def __post_init__(self):
        rigid = np.asarray(self.rigid_points, dtype=np.float64)
        deformable = np.asarray(self.deformable_points, dtype=np.float64)
        for name, points in (("rigid_points", rigid), ("deformable_points", deformable)):
            if points.ndim != 2 or points.shape[1] != 3:
                raise ValueError(f"{name} must have shape (N, 3), got {points.shape}")
            if not np.all(np.isfinite(points)):
                raise ValueError(f"{name} contains non-finite values")
        object.__setattr__(self, "rigid_points", rigid)
        object.__setattr__(self, "deformable_points", deformable)
        num_rigid = rigid.shape[0]
        regions = {}
        for kind, mapping in (("deformable", self.deformable_regions), ("rigid", self.rigid_regions)):
            frozen = {}
            for region, ids in dict(mapping).items():
                ids = _ids_tuple(ids)
                wrong = [i for i in ids if self.object_of(i) != kind]
                if wrong:
                    raise ValueError(
                        f"{kind} region {region!r} lists ids {wrong} that are not {kind} keypoint ids "
                        f"({self.describe_ids()})"
                    )
                frozen[str(region)] = ids
            regions[kind] = types.MappingProxyType(frozen)
        object.__setattr__(self, "deformable_regions", regions["deformable"])
        object.__setattr__(self, "rigid_regions", regions["rigid"])
        pairs = tuple((int(r), int(d)) for r, d in self.sparse_pairs)
        for r, d in pairs:
            if self.object_of(r) != "rigid" or self.object_of(d) != "deformable":
                raise ValueError(f"sparse pair ({r}, {d}) must be (rigid id, deformable id); {self.describe_ids()}")
        object.__setattr__(self, "sparse_pairs", pairs)
        for name, count in (
            ("rigid_source_indices", num_rigid),
            ("deformable_source_indices", self.num_deformable),
        ):
            value = getattr(self, name)
            if value is not None:
                value = np.asarray(value, dtype=np.int64).reshape(-1)
                if value.shape[0] != count:
                    raise ValueError(f"{name} must have {count} entries, got {value.shape[0]}")
                object.__setattr__(self, name, value)

    # ---- sizes and ids -------------------------------------------------------------------------
    @property
    def num_rigid(self) -> int:
        return int(self.rigid_points.shape[0])

    @property
    def num_deformable(self) -> int:
        return int(self.deformable_points.shape[0])

    @property
    def num_keypoints(self) -> int:
        return self.num_rigid + self.num_deformable

    @property
    def rigid_ids(self) -> range:
        return range(0, self.num_rigid)

    @property
    def deformable_ids(self) -> range:
        return range(self.num_rigid, self.num_keypoints)

    def object_of(self, keypoint_id: int) -> str | None:
        """``"rigid"``, ``"deformable"``, or ``None`` if ``keypoint_id`` is not an annotated id."""
        if isinstance(keypoint_id, bool) or not isinstance(keypoint_id, (int, np.integer)):
            return None
        if 0 <= keypoint_id < self.num_rigid:
            return "rigid"
        if self.num_rigid <= keypoint_id < self.num_keypoints:
            return "deformable"
        return None

    def point(self, keypoint_id: int) -> np.ndarray:
        """``(3,)`` [m] position of an annotated keypoint."""
        kind = self.object_of(keypoint_id)
        if kind == "rigid":
            return self.rigid_points[keypoint_id]
        if kind == "deformable":
            return self.deformable_points[keypoint_id - self.num_rigid]
        raise KeyError(f"keypoint {keypoint_id} is not annotated; {self.describe_ids()}")

    def source_index(self, keypoint_id: int) -> int:
        """Index of the keypoint in the caller's source array (identity when none was given)."""
        kind = self.object_of(keypoint_id)
        if kind is None:
            raise KeyError(f"keypoint {keypoint_id} is not annotated; {self.describe_ids()}")
        local = keypoint_id if kind == "rigid" else keypoint_id - self.num_rigid
        sources = self.rigid_source_indices if kind == "rigid" else self.deformable_source_indices
        return int(local if sources is None else sources[local])

    def describe_ids(self) -> str:
        """Human-readable id ranges, used in error messages and in the prompt."""

        def span(ids: range) -> str:
            return "none" if len(ids) == 0 else f"{ids.start}-{ids.stop - 1}"

        return f"rigid ids {span(self.rigid_ids)}, deformable ids {span(self.deformable_ids)}"


# --------------------------------------------------------------------------------------------
# Builders
# --------------------------------------------------------------------------------------------
def keypoint_regions_from_point_regions(
    keypoint_point_indices: np.ndarray,
    point_regions: Mapping[str, np.ndarray],
    point_positions: np.ndarray | None = None,
    max_fallback_distance_m: float = DEFAULT_MAX_FALLBACK_DISTANCE_M,
) -> dict[str, tuple[int, ...]]:
    """Which keypoints lie in each named region of an object's points.

    Works for both objects: cloth particles with skeleton keypoints (``TaskInstance.regions``) and
    rigid surface points with FPS keypoints (``hanger_regions``, ``book_regions``, ...).

    Args:
      keypoint_point_indices: ``(N,)`` index of each keypoint among the object's points.
      point_regions: region name -> point indices (ordered; the order is kept).
      point_positions: ``(P, 3)`` [m], optional. When a region contains none of the keypoints, it
        gets the keypoints within ``max_fallback_distance_m`` [m] of its points instead (nearest
        per region point, in region order). Farther keypoints would change the region's meaning
        (a shirt's centre line is not its right collar): use :func:`add_region_anchors` then.

    Returns:
      region name -> LOCAL keypoint rows (``0..N-1``), without repeats, in region order. Regions
      that stay empty are left out.
    """
    keypoint_points = np.asarray(keypoint_point_indices, dtype=np.int64).reshape(-1)
    row_of_point = {int(p): row for row, p in enumerate(keypoint_points)}
    regions: dict[str, tuple[int, ...]] = {}
    for name, members in point_regions.items():
        members = np.asarray(members, dtype=np.int64).reshape(-1)
        rows = [row_of_point[int(p)] for p in members if int(p) in row_of_point]
        if not rows and point_positions is not None and members.size and keypoint_points.size:
            positions = np.asarray(point_positions, dtype=np.float64)
            keypoint_xyz = positions[keypoint_points]
            dist = np.linalg.norm(positions[members][:, None, :] - keypoint_xyz[None, :, :], axis=-1)
            nearest = np.argmin(dist, axis=1)
            close = dist[np.arange(members.size), nearest] <= max_fallback_distance_m
            rows = [int(r) for r in nearest[close]]
        unique_rows = tuple(dict.fromkeys(rows))
        if unique_rows:
            regions[str(name)] = unique_rows
    return regions


def add_region_anchors(
    keypoint_point_indices: np.ndarray,
    point_regions: Mapping[str, np.ndarray],
    point_positions: np.ndarray,
    region_names: Sequence[str],
) -> tuple[np.ndarray, dict[str, tuple[int, ...]]]:
    """Make sure every region in ``region_names`` contains an annotated keypoint.

    A region that holds none of the keypoints (a shirt's collar has no skeleton point) gets one
    *anchor*: its point nearest the region centroid, appended after the existing keypoints (so
    rows of C_sparse stay valid).

    Args:
      keypoint_point_indices: ``(N,)`` point index of each keypoint (e.g. skeleton particle indices).
      point_regions: region name -> point indices; point_positions: ``(P, 3)`` [m].
      region_names: the regions the plan needs (``StageData.required_regions[kind]``); names that
        the object does not have are skipped (resolving the plan reports them).

    Returns:
      ``(point_indices (N + A,), regions)``: the keypoints followed by ``A`` anchors, and region name
      -> local rows by membership (:func:`keypoint_regions_from_point_regions`).
    """
    indices = [int(i) for i in np.asarray(keypoint_point_indices, dtype=np.int64).reshape(-1)]
    present = set(indices)
    positions = np.asarray(point_positions, dtype=np.float64)
    for name in region_names:
        members = np.asarray(point_regions.get(name, ()), dtype=np.int64).reshape(-1)
        if members.size == 0 or present.intersection(members.tolist()):
            continue
        member_xyz = positions[members]
        anchor = int(members[np.argmin(np.linalg.norm(member_xyz - member_xyz.mean(axis=0), axis=-1))])
        indices.append(anchor)
        present.add(anchor)
    point_indices = np.asarray(indices, dtype=np.int64)
    return point_indices, keypoint_regions_from_point_regions(point_indices, point_regions)


def deformable_regions_from_particles(
    skeleton_particle_indices: np.ndarray,
    particle_regions: Mapping[str, np.ndarray],
    particle_positions: np.ndarray | None = None,
) -> dict[str, tuple[int, ...]]:
    """:func:`keypoint_regions_from_point_regions` for the cloth: skeleton particle indices
    ``(N_d,)``, particle regions, particle positions ``(P, 3)`` [m] -> region name -> rows of K_d."""
    return keypoint_regions_from_point_regions(skeleton_particle_indices, particle_regions, particle_positions)


def build_annotated_keypoints(
    rigid_points: np.ndarray,
    deformable_points: np.ndarray,
    sparse_pairs_local: Sequence[tuple[int, int]] = (),
    deformable_region_rows: Mapping[str, Sequence[int]] | None = None,
    rigid_region_rows: Mapping[str, Sequence[int]] | None = None,
    rigid_grasp_point: np.ndarray | None = None,
    grasp_region_size: int = DEFAULT_GRASP_REGION_SIZE,
    rigid_source_indices: np.ndarray | None = None,
    deformable_source_indices: np.ndarray | None = None,
) -> AnnotatedKeypoints:
    """Assemble :class:`AnnotatedKeypoints` from LOCAL row indices (converted to global ids here).

    Args:
      rigid_points: ``(N_r, 3)`` [m]; deformable_points: ``(N_d, 3)`` [m].
      sparse_pairs_local: C_sparse as ``(rigid_row, deformable_row)`` pairs.
      deformable_region_rows: region name -> deformable rows (e.g. from
        :func:`deformable_regions_from_particles`).
      rigid_region_rows: region name -> rigid rows.
      rigid_grasp_point: ``(3,)`` [m] where the gripper holds the rigid object; when given, the
        ``grasp_region_size`` nearest rigid keypoints form the ``"grasp"`` rigid region (nearest first).
    """
    rigid = np.asarray(rigid_points, dtype=np.float64)
    num_rigid = rigid.shape[0]
    rigid_regions = {name: [int(r) for r in rows] for name, rows in dict(rigid_region_rows or {}).items()}
    if rigid_grasp_point is not None and num_rigid:
        dist = np.linalg.norm(rigid - np.asarray(rigid_grasp_point, dtype=np.float64)[None, :], axis=-1)
        rigid_regions[GRASP_REGION] = [int(r) for r in np.argsort(dist, kind="stable")[:grasp_region_size]]
    deformable_regions = {
        name: [num_rigid + int(j) for j in rows] for name, rows in dict(deformable_region_rows or {}).items()
    }
    return AnnotatedKeypoints(
        rigid_points=rigid,
        deformable_points=deformable_points,
        deformable_regions=deformable_regions,
        rigid_regions=rigid_regions,
        sparse_pairs=tuple((int(r), num_rigid + int(d)) for r, d in sparse_pairs_local),
        rigid_source_indices=rigid_source_indices,
        deformable_source_indices=deformable_source_indices,
    )
