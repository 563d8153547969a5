"""Images for the planner: the keypoint-annotated scene and tiled demonstration frames.

Both are rendered from 3D point clouds with matplotlib's Agg canvas (no display, no global pyplot
state) through one fixed oblique orthographic view (:func:`project_points`), so the same scene
always gives the same picture. Rigid keypoints are blue, deformable keypoints red, each labelled
with its global id (rigid ``0..N_r-1`` first, deformable ``N_r..N_r+N_d-1``; see
:mod:`smdjax.planning.keypoints`). Functions return PNG bytes; :func:`write_png` saves them.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .keypoints import AnnotatedKeypoints

VIEW_AZIMUTH_DEG = -60.0
"""Camera azimuth about +z [deg], measured from +x: the camera sits in front-right of the scene."""
VIEW_ELEVATION_DEG = 35.0
"""Camera elevation above the table plane [deg]."""

DEFAULT_IMAGE_SIZE_PX = (800, 600)
DEFAULT_TILE_SIZE_PX = (320, 240)
DPI = 100
BOUNDS_MARGIN = 0.08
"""Fraction of the projected extent added on each side."""
MAX_BACKGROUND_POINTS = 20000
"""Background clouds are subsampled (evenly, deterministically) to at most this many points."""

RIGID_COLOR = "#1f4fd6"
DEFORMABLE_COLOR = "#d62020"
BACKGROUND_COLOR = "#9a9a9a"
FRAME_CLOUD_COLORS = (RIGID_COLOR, DEFORMABLE_COLOR, "#5a9a3a", "#c08a20", BACKGROUND_COLOR)
"""Colours of the clouds of a demonstration frame, in order (rigid, deformable, then others)."""


def view_basis(
    azimuth_deg: float = VIEW_AZIMUTH_DEG, elevation_deg: float = VIEW_ELEVATION_DEG
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal ``(right, up, toward_camera)`` vectors ``(3,)`` of the fixed oblique view (z is up)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    toward_camera = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    right = np.array([-math.sin(az), math.cos(az), 0.0])
    up = np.cross(toward_camera, right)
    return right, up, toward_camera


def project_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthographic projection of ``points (N, 3)`` [m] -> ``(uv (N, 2) [m], depth (N,) [m])``.

    ``uv`` are image-plane coordinates (u right, v up); larger ``depth`` is closer to the camera.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    right, up, toward_camera = view_basis()
    return np.stack([points @ right, points @ up], axis=-1), points @ toward_camera


def _subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if points.shape[0] <= max_points:
        return points
    return points[np.linspace(0, points.shape[0] - 1, max_points).astype(np.int64)]


def _view_limits(uv: np.ndarray, width_px: int, height_px: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """Axis limits that contain ``uv`` with a margin and keep metres square in pixels."""
    if uv.shape[0] == 0:
        uv = np.zeros((1, 2))
    low, high = uv.min(axis=0), uv.max(axis=0)
    center = 0.5 * (low + high)
    extent = np.maximum(high - low, 1e-3) * (1.0 + 2.0 * BOUNDS_MARGIN)
    aspect = width_px / height_px
    half_u = 0.5 * max(extent[0], extent[1] * aspect)
    half_v = half_u / aspect
    return (center[0] - half_u, center[0] + half_u), (center[1] - half_v, center[1] + half_v)


def _new_figure(width_px: int, height_px: int):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_px / DPI, height_px / DPI), dpi=DPI, facecolor="white")
    FigureCanvasAgg(figure)
    return figure


def _png_bytes(figure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=DPI, facecolor="white")
    return buffer.getvalue()


def _prepare_axes(axes, xlim, ylim):
    axes.set_xlim(*xlim)
    axes.set_ylim(*ylim)
    axes.set_axis_off()


def _draw_cloud(axes, points: np.ndarray, color: str, size: float, alpha: float) -> None:
    if points.shape[0] == 0:
        return
    uv, depth = project_points(points)
    order = np.argsort(depth, kind="stable")
    axes.scatter(uv[order, 0], uv[order, 1], s=size, c=color, alpha=alpha, linewidths=0, zorder=1)


LABEL_CHAR_WIDTH_PX = 7.0
LABEL_HEIGHT_PX = 12.0
# Where a label may sit relative to its dot [px] (x right, y up), in order of preference.
LABEL_OFFSETS_PX = ((5.0, 5.0), (5.0, -16.0), (-5.0, 5.0), (-5.0, -16.0), (12.0, -5.0), (-12.0, -5.0))


def _label_offsets_px(anchors_px: np.ndarray, label_lengths: Sequence[int]) -> list[tuple[float, float]]:
    """Greedy label placement: for each dot (in priority order) the first offset whose label box
    does not overlap an already placed one (the first offset if none is free)."""
    placed: list[tuple[float, float, float, float]] = []
    chosen = []
    for (x, y), length in zip(anchors_px, label_lengths):
        width = LABEL_CHAR_WIDTH_PX * length
        best = None
        for dx, dy in LABEL_OFFSETS_PX:
            left = x + dx if dx >= 0 else x + dx - width
            box = (left, y + dy, left + width, y + dy + LABEL_HEIGHT_PX)
            if not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3] for b in placed):
                best = ((dx, dy) if dx >= 0 else (dx - width, dy), box)
                break
        if best is None:
            dx, dy = LABEL_OFFSETS_PX[0]
            best = ((dx, dy), (x + dx, y + dy, x + dx + width, y + dy + LABEL_HEIGHT_PX))
        chosen.append(best[0])
        placed.append(best[1])
    return chosen


def render_keypoint_image(
    rigid_points: np.ndarray,
    deformable_points: np.ndarray,
    background_clouds: Sequence[np.ndarray] = (),
    image_size_px: tuple[int, int] = DEFAULT_IMAGE_SIZE_PX,
    title: str | None = None,
) -> bytes:
    """PNG of the scene with numbered keypoints: rigid blue (ids ``0..N_r-1``), deformable red
    (ids ``N_r..N_r+N_d-1``).

    Args:
      rigid_points: ``(N_r, 3)`` [m] annotated rigid keypoints.
      deformable_points: ``(N_d, 3)`` [m] annotated deformable keypoints.
      background_clouds: point clouds ``(M_i, 3)`` [m] drawn in grey underneath (the observed objects).
      image_size_px: ``(width, height)`` of the PNG in pixels.
      title: optional caption drawn at the top.

    Returns:
      PNG bytes of exactly ``image_size_px``.
    """
    width_px, height_px = (int(v) for v in image_size_px)
    rigid = np.asarray(rigid_points, dtype=np.float64).reshape(-1, 3)
    deformable = np.asarray(deformable_points, dtype=np.float64).reshape(-1, 3)
    background = [_subsample(c, MAX_BACKGROUND_POINTS) for c in background_clouds]
    everything = np.concatenate([rigid, deformable, *background], axis=0)
    xlim, ylim = _view_limits(project_points(everything)[0], width_px, height_px)

    figure = _new_figure(width_px, height_px)
    axes = figure.add_axes((0.0, 0.0, 1.0, 1.0))
    _prepare_axes(axes, xlim, ylim)
    for cloud in background:
        _draw_cloud(axes, cloud, BACKGROUND_COLOR, size=2.0, alpha=0.35)

    num_rigid = rigid.shape[0]
    keypoints = [(i, p, RIGID_COLOR) for i, p in enumerate(rigid)]
    keypoints += [(num_rigid + j, p, DEFORMABLE_COLOR) for j, p in enumerate(deformable)]
    if keypoints:
        uv, depth = project_points(np.stack([p for _, p, _ in keypoints]))
        order = np.argsort(depth, kind="stable")  # far to near: nearer dots are drawn on top
        for rank, k in enumerate(order):
            axes.scatter(
                [uv[k, 0]],
                [uv[k, 1]],
                s=46,
                c=keypoints[k][2],
                edgecolors="white",
                linewidths=0.8,
                zorder=3 + rank,
            )
        anchors_px = axes.transData.transform(uv)
        offsets_px = _label_offsets_px(anchors_px[order[::-1]], [len(str(keypoints[k][0])) for k in order[::-1]])
        for k, offset in zip(order[::-1], offsets_px):  # near to far: nearer labels get the best place
            keypoint_id, _, color = keypoints[k]
            axes.annotate(
                str(keypoint_id),
                (uv[k, 0], uv[k, 1]),
                xytext=(offset[0] * 72.0 / DPI, offset[1] * 72.0 / DPI),
                textcoords="offset points",
                fontsize=8,
                fontweight="bold",
                color=color,
                zorder=3 + len(keypoints),
                bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.8},
            )
    legend = f"blue: rigid ids 0-{num_rigid - 1}" if num_rigid else "no rigid keypoints"
    legend += f"   red: deformable ids {num_rigid}-{num_rigid + deformable.shape[0] - 1}" if len(deformable) else ""
    axes.text(0.01, 0.01, legend, transform=axes.transAxes, fontsize=9, color="black", va="bottom")
    if title:
        axes.text(0.5, 0.99, title, transform=axes.transAxes, fontsize=10, ha="center", va="top")
    return _png_bytes(figure)


def render_annotated_keypoints(
    keypoints: AnnotatedKeypoints,
    background_clouds: Sequence[np.ndarray] = (),
    image_size_px: tuple[int, int] = DEFAULT_IMAGE_SIZE_PX,
    title: str | None = None,
) -> bytes:
    """:func:`render_keypoint_image` of an :class:`AnnotatedKeypoints` (same ids as the planner sees)."""
    return render_keypoint_image(
        keypoints.rigid_points, keypoints.deformable_points, background_clouds, image_size_px, title
    )


def tile_demonstration_frames(
    frames: Sequence[Sequence[np.ndarray]],
    tile_size_px: tuple[int, int] = DEFAULT_TILE_SIZE_PX,
    columns: int | None = None,
    titles: Sequence[str] | None = None,
) -> bytes:
    """One PNG tiling a few demonstration frames, left to right, top to bottom.

    Args:
      frames: ``F`` frames; each frame is a list of point clouds ``(M_i, 3)`` [m], coloured in order
        by :data:`FRAME_CLOUD_COLORS` (rigid blue, deformable red, then others).
      tile_size_px: ``(width, height)`` of one tile in pixels.
      columns: tiles per row (default ``ceil(sqrt(F))``).
      titles: one caption per frame (default ``"frame k"``).

    Returns:
      PNG bytes of size ``(columns * width, rows * height)``. All tiles share one view window, so
      motion between frames is visible.
    """
    if not frames:
        raise ValueError("tile_demonstration_frames needs at least one frame")
    num_frames = len(frames)
    columns = int(columns or math.ceil(math.sqrt(num_frames)))
    rows = math.ceil(num_frames / columns)
    if titles is not None and len(titles) != num_frames:
        raise ValueError(f"got {len(titles)} titles for {num_frames} frames")
    tile_w, tile_h = (int(v) for v in tile_size_px)
    clouds = [[_subsample(c, MAX_BACKGROUND_POINTS) for c in frame] for frame in frames]
    all_points = [c for frame in clouds for c in frame]
    everything = np.concatenate(all_points, axis=0) if all_points else np.zeros((0, 3))
    xlim, ylim = _view_limits(project_points(everything)[0], tile_w, tile_h)

    figure = _new_figure(columns * tile_w, rows * tile_h)
    for index, frame in enumerate(clouds):
        row, column = divmod(index, columns)
        axes = figure.add_axes((column / columns, 1.0 - (row + 1) / rows, 1.0 / columns, 1.0 / rows))
        _prepare_axes(axes, xlim, ylim)
        for cloud_index, cloud in enumerate(frame):
            color = FRAME_CLOUD_COLORS[min(cloud_index, len(FRAME_CLOUD_COLORS) - 1)]
            _draw_cloud(axes, cloud, color, size=3.0, alpha=0.6)
        caption = titles[index] if titles is not None else f"frame {index}"
        axes.text(0.02, 0.97, caption, transform=axes.transAxes, fontsize=9, va="top")
    return _png_bytes(figure)


def write_png(png: bytes, path: str | Path) -> Path:
    """Write PNG bytes to ``path`` (parent folders are created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(png)
    return path


def planner_images(
    keypoints: AnnotatedKeypoints,
    background_clouds: Sequence[np.ndarray] = (),
    demonstration_frames: Sequence[Sequence[np.ndarray]] = (),
    image_size_px: tuple[int, int] = DEFAULT_IMAGE_SIZE_PX,
    tile_size_px: tuple[int, int] = DEFAULT_TILE_SIZE_PX,
) -> list[bytes]:
    """The images a planner receives, in the order the prompt describes them: the annotated
    keypoint image first, then (if any frames are given) one PNG tiling the demonstration frames."""
    images = [render_annotated_keypoints(keypoints, background_clouds, image_size_px)]
    if demonstration_frames:
        images.append(tile_demonstration_frames(demonstration_frames, tile_size_px))
    return images
