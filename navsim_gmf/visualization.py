"""Pictures shared by the training callback, the demo report and ``navsim-gmf visualize``.

BEV conventions (docs/contributing.md): array rows = x (forward, row 0 behind), columns = y (column
0 at the right). Plots show the ego's forward direction UP and its left to the LEFT, so an array is
drawn flipped vertically and horizontally (``origin="lower"`` plus an inverted y axis).

Camera projection (:func:`project_to_stitched`): ego-frame points go into each of cam_l0 / cam_f0 /
cam_r0 through ``sensor2lidar`` (NAVSIM's "lidar" frame is the ego frame, docs/synth.md) and the
pinhole intrinsics, then through the crop / stitch / resize of ``features/camera.py``, giving pixel
coordinates of the stitched ``camera_feature`` (OpenCV convention: pixel i is centred at i).
"""

from __future__ import annotations

import math
from pathlib import Path
from dataclasses import dataclass
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Tuple

import matplotlib

matplotlib.use("Agg")  # headless: scoring machines and CI have no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from navsim_gmf.features.camera import UINT8_MAX  # noqa: E402
from navsim_gmf.model.outputs import PlannerOutput  # noqa: E402

# Figure geometry.
PANEL_SIZE_INCHES = 2.6
DPI = 110
MAX_PANEL_COLUMNS = 5
# Robust colour limits: the 1st..99th percentile of occupied cells, so one tall return does not
# flatten a whole channel.
LOW_PERCENTILE, HIGH_PERCENTILE = 1.0, 99.0
TRAJECTORY_COLOURS = {"gt": "#2ca02c", "pred": "#d62728", "anchor": "#bbbbbb", "mode": "#1f77b4"}


def save_figure(fig, path: Path) -> Path:
    """Lay out, write (creating folders) and close a figure; returns the path."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _bev_extent(x_range: Tuple[float, float], y_range: Tuple[float, float]) -> Tuple[float, float, float, float]:
    # imshow extent as (left, right, bottom, top) in plot coordinates (horizontal = y, vertical = x).
    return (y_range[0], y_range[1], x_range[0], x_range[1])


def show_bev(ax, image: np.ndarray, x_range=(-32.0, 32.0), y_range=(-32.0, 32.0), **kwargs) -> None:
    """Draw an (H, W) BEV array with forward up and left left, in metres."""
    ax.imshow(image, origin="lower", extent=_bev_extent(x_range, y_range), **kwargs)
    ax.set_xlim(y_range[1], y_range[0])  # +y (left) on the left
    ax.set_xlabel("y [m] (left +)")
    ax.set_ylabel("x [m] (forward +)")


def save_pillar_channels(
    features: np.ndarray,
    channel_names: Sequence[str],
    path: Path,
    x_range=(-32.0, 32.0),
    y_range=(-32.0, 32.0),
    title: Optional[str] = None,
) -> Path:
    """One panel per channel of a (C, H, W) pillar map; empty cells are shown blank."""
    features = np.asarray(features)
    if features.ndim != 3 or features.shape[0] != len(channel_names):
        raise ValueError(f"features shape {features.shape} does not match {len(channel_names)} channel names")
    occupied = np.any(features != 0, axis=0)
    columns = min(MAX_PANEL_COLUMNS, len(channel_names))
    rows = math.ceil(len(channel_names) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(PANEL_SIZE_INCHES * columns, PANEL_SIZE_INCHES * rows), squeeze=False)
    for index, ax in enumerate(axes.flat):
        if index >= len(channel_names):
            ax.axis("off")
            continue
        channel = features[index]
        values = channel[occupied]
        low, high = (np.percentile(values, [LOW_PERCENTILE, HIGH_PERCENTILE]) if values.size else (0.0, 1.0))
        masked = np.ma.masked_where(~occupied, channel)
        show_bev(ax, masked, x_range, y_range, cmap="viridis", vmin=low, vmax=max(high, low + 1e-6))
        ax.set_title(f"f{index + 1} {channel_names[index]}", fontsize=8)
        ax.tick_params(labelsize=6)
        ax.xaxis.label.set_size(6)
        ax.yaxis.label.set_size(6)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def plot_trajectories(
    ax,
    predicted: Optional[np.ndarray] = None,
    ground_truth: Optional[np.ndarray] = None,
    modes: Optional[np.ndarray] = None,
    mode_scores: Optional[np.ndarray] = None,
    anchors: Optional[np.ndarray] = None,
) -> None:
    """Overlay (N, >=2) ego-frame trajectories on a BEV axis drawn by :func:`show_bev`.

    ``modes`` (K, N, >=2) are drawn with opacity by their (sigmoid) score.
    """
    if anchors is not None:
        for anchor in np.asarray(anchors):
            ax.plot(anchor[:, 1], anchor[:, 0], color=TRAJECTORY_COLOURS["anchor"], lw=0.6, zorder=2)
    if modes is not None:
        scores = np.ones(len(modes)) if mode_scores is None else 1.0 / (1.0 + np.exp(-np.asarray(mode_scores)))
        for mode, score in zip(np.asarray(modes), scores):
            ax.plot(mode[:, 1], mode[:, 0], color=TRAJECTORY_COLOURS["mode"], lw=0.8, alpha=float(0.15 + 0.85 * score), zorder=3)
    for name, trajectory in (("gt", ground_truth), ("pred", predicted)):
        if trajectory is not None:
            trajectory = np.asarray(trajectory)
            ax.plot(trajectory[:, 1], trajectory[:, 0], "-o", ms=2.5, lw=1.6, color=TRAJECTORY_COLOURS[name], label=name, zorder=4)
    ax.plot([0.0], [0.0], marker="^", color="k", ms=6, zorder=5)


# --------------------------------------------------------------------------------------------------
# Camera projection onto the stitched front image
# --------------------------------------------------------------------------------------------------
# Points closer than this in front of a camera are not projected (near plane, metres).
NEAR_PLANE_M = 0.3
# The front camera wins where views overlap: it is the one the stitch keeps whole.
PROJECTION_PRIORITY = ("cam_f0", "cam_l0", "cam_r0")
# cv2.resize's (INTER_LINEAR) mapping puts output pixel centres at (i + 0.5) * scale - 0.5 of the input.
PIXEL_CENTRE_OFFSET = 0.5


@dataclass
class PinholeCamera:
    """One camera's calibration as NAVSIM stores it.

    ``sensor2lidar_rotation`` (3, 3): columns are the camera's x (right), y (down), z (forward) axes in
    the ego frame; ``sensor2lidar_translation`` (3,): camera centre in the ego frame (m);
    ``intrinsics`` (3, 3) pinhole matrix; ``image_size`` (height, width) of the raw image (pixels).
    """

    sensor2lidar_rotation: np.ndarray
    sensor2lidar_translation: np.ndarray
    intrinsics: np.ndarray
    image_size: Tuple[int, int]

    @classmethod
    def from_navsim(cls, camera: Any, image_size: Optional[Tuple[int, int]] = None) -> "PinholeCamera":
        """From a NAVSIM ``Camera`` (or look-alike); the image size is read from ``camera.image``."""
        if image_size is None:
            image = getattr(camera, "image", None)
            if image is None:
                raise ValueError("camera has no image: pass image_size")
            image_size = tuple(np.asarray(image).shape[:2])
        return cls(np.asarray(camera.sensor2lidar_rotation, np.float64),
                   np.asarray(camera.sensor2lidar_translation, np.float64),
                   np.asarray(camera.intrinsics, np.float64), (int(image_size[0]), int(image_size[1])))


def project_to_camera(points_ego: np.ndarray, camera: PinholeCamera) -> Tuple[np.ndarray, np.ndarray]:
    """(N, 3) ego-frame points -> ((N, 2) raw-image (u, v) pixels, (N,) depth in m along the optical axis)."""
    points = np.asarray(points_ego, np.float64).reshape(-1, 3)
    # p_ego = R p_cam + t  =>  p_cam = R^T (p_ego - t); as row vectors: (p_ego - t) @ R.
    in_camera = (points - camera.sensor2lidar_translation[None, :]) @ camera.sensor2lidar_rotation
    depth = in_camera[:, 2]
    safe_depth = np.where(np.abs(depth) > 0, depth, np.inf)
    homogeneous = in_camera @ camera.intrinsics.T
    pixels = homogeneous[:, :2] / safe_depth[:, None]
    return pixels, depth


def project_to_stitched(
    points_ego: np.ndarray,
    cameras: Dict[str, PinholeCamera],
    camera_config: Any = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """Ego-frame points -> pixel (column, row) in the stitched ``camera_feature`` and a visibility mask.

    :param points_ego: (N, 3) or (N, 2) points in the ego frame (m); (N, 2) are put on the ground (z = 0).
    :param cameras: ``{"cam_l0", "cam_f0", "cam_r0"}`` calibrations; all three share one image size.
    :param camera_config: ``features.camera.CameraConfig`` (default: its defaults) giving the crop
        fractions and output size.
    :return: ((N, 2) float (column, row) in the output image, (N,) bool: in front of a camera and inside
        the part of it the stitch keeps). Invisible points get NaN coordinates.
    """
    from navsim_gmf.features.camera import STITCH_ORDER, CameraConfig, crop_margins

    config = camera_config or CameraConfig()
    missing = [name for name in STITCH_ORDER if name not in cameras]
    if missing:
        raise ValueError(f"project_to_stitched needs cameras {STITCH_ORDER}, missing {missing}")
    sizes = {tuple(cameras[name].image_size) for name in STITCH_ORDER}
    if len(sizes) != 1:
        raise ValueError(f"cam_l0, cam_f0, cam_r0 must share one image size, got {sizes}")
    height, width = sizes.pop()
    points = np.asarray(points_ego, np.float64)
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        raise ValueError(f"points_ego must be (N, 2) or (N, 3), got {points.shape}")
    if points.shape[1] == 2:
        points = np.concatenate([points, np.zeros((len(points), 1))], axis=1)
    row_crop, side_crop = crop_margins(height, width, config)
    side_width = width - 2 * side_crop
    # Columns of the stitched (uncropped-size) image where each camera's kept part starts, and the
    # raw columns it keeps.
    column_offset = {"cam_l0": -side_crop, "cam_f0": side_width, "cam_r0": side_width + width - side_crop}
    kept_columns = {"cam_l0": (side_crop, width - side_crop), "cam_f0": (0, width),
                    "cam_r0": (side_crop, width - side_crop)}
    stitched_width, stitched_height = 2 * side_width + width, height - 2 * row_crop
    result = np.full((len(points), 2), np.nan)
    visible = np.zeros(len(points), bool)
    for name in PROJECTION_PRIORITY:
        pixels, depth = project_to_camera(points, cameras[name])
        low, high = kept_columns[name]
        # Continuous coordinates: a kept pixel index i covers [i - 0.5, i + 0.5).
        inside = ((depth > NEAR_PLANE_M) & (pixels[:, 0] >= low - PIXEL_CENTRE_OFFSET)
                  & (pixels[:, 0] < high - PIXEL_CENTRE_OFFSET)
                  & (pixels[:, 1] >= row_crop - PIXEL_CENTRE_OFFSET)
                  & (pixels[:, 1] < height - row_crop - PIXEL_CENTRE_OFFSET))
        take = inside & ~visible
        result[take, 0] = pixels[take, 0] + column_offset[name]
        result[take, 1] = pixels[take, 1] - row_crop
        visible |= take
    scale_x = int(config.output_width) / stitched_width
    scale_y = int(config.output_height) / stitched_height
    result[:, 0] = (result[:, 0] + PIXEL_CENTRE_OFFSET) * scale_x - PIXEL_CENTRE_OFFSET
    result[:, 1] = (result[:, 1] + PIXEL_CENTRE_OFFSET) * scale_y - PIXEL_CENTRE_OFFSET
    return result, visible


def project_to_stitched_ref(points_ego: np.ndarray, cameras: Dict[str, PinholeCamera], camera_config: Any = None):
    """Point-by-point reference of :func:`project_to_stitched` (explicit inverse rotation, no batching)."""
    from navsim_gmf.features.camera import CameraConfig, crop_margins

    config = camera_config or CameraConfig()
    height, width = cameras["cam_f0"].image_size
    row_crop, side_crop = crop_margins(height, width, config)
    side_width = width - 2 * side_crop
    stitched_width, stitched_height = 2 * side_width + width, height - 2 * row_crop
    out, visible = [], []
    for point in np.asarray(points_ego, np.float64):
        point = np.append(point, 0.0) if point.shape[0] == 2 else point
        found = None
        for name in PROJECTION_PRIORITY:
            camera = cameras[name]
            in_camera = np.linalg.inv(camera.sensor2lidar_rotation) @ (point - camera.sensor2lidar_translation)
            if in_camera[2] <= NEAR_PLANE_M:
                continue
            u = camera.intrinsics[0, 0] * in_camera[0] / in_camera[2] + camera.intrinsics[0, 1] * in_camera[1] / in_camera[2] + camera.intrinsics[0, 2]
            v = camera.intrinsics[1, 1] * in_camera[1] / in_camera[2] + camera.intrinsics[1, 2]
            if not row_crop - 0.5 <= v < height - row_crop - 0.5:
                continue
            if name == "cam_f0" and -0.5 <= u < width - 0.5:
                found = (u + side_width, v - row_crop)
            elif name == "cam_l0" and side_crop - 0.5 <= u < width - side_crop - 0.5:
                found = (u - side_crop, v - row_crop)
            elif name == "cam_r0" and side_crop - 0.5 <= u < width - side_crop - 0.5:
                found = (u - side_crop + side_width + width, v - row_crop)
            if found is not None:
                break
        if found is None:
            out.append((np.nan, np.nan))
            visible.append(False)
        else:
            out.append(((found[0] + 0.5) * config.output_width / stitched_width - 0.5,
                        (found[1] + 0.5) * config.output_height / stitched_height - 0.5))
            visible.append(True)
    return np.array(out, np.float64).reshape(-1, 2), np.array(visible, bool)


def densify_trajectory(trajectory: np.ndarray, samples_per_segment: int = 8) -> np.ndarray:
    """(N, >=2) waypoints -> (M, 2) polyline from the ego origin through every waypoint, for drawing."""
    xy = np.concatenate([np.zeros((1, 2)), np.asarray(trajectory, np.float64)[:, :2]], axis=0)
    fractions = np.linspace(0.0, 1.0, samples_per_segment, endpoint=False)
    pieces = [start[None, :] + fractions[:, None] * (end - start)[None, :] for start, end in zip(xy[:-1], xy[1:])]
    return np.concatenate(pieces + [xy[-1:]], axis=0)


# --------------------------------------------------------------------------------------------------
# The per-sample figure
# --------------------------------------------------------------------------------------------------
# Colours of the BEV semantic classes (features/targets.py BEV_CLASS_NAMES order).
BEV_CLASS_COLOURS = ("#ffffff", "#9e9e9e", "#d9c9a3", "#ffd54f", "#8d6e63", "#1565c0", "#e53935")
# The BEV semantic target covers the front half of the LiDAR square (targets.py).
BEV_TARGET_X_RANGE = (0.0, 32.0)
LIDAR_RANGE = (-32.0, 32.0)
# The pillar channel shown under the trajectories in the summary figure: max_z shows boxes and kerbs.
SUMMARY_PILLAR_CHANNEL = 2
FIGURE_HEIGHT_INCHES = 7.0
FIGURE_WIDTH_INCHES = 13.0
MAX_LISTED_MODES = 5


def to_numpy(value: Any) -> Optional[np.ndarray]:
    """A tensor (detached, float32, on the CPU) or array-like as an array; None stays None."""
    if value is None:
        return None
    if hasattr(value, "detach"):
        value = value.detach().float().cpu().numpy()
    return np.asarray(value)


class PlanArrays(NamedTuple):
    """What the pictures draw of a plan, as float32 arrays: the last decoder layer only.

    trajectory (B, P, 3), modes (B, K, P, 3), mode_scores (B, K) logits, anchors (B, K, P, 2).
    """

    trajectory: np.ndarray
    modes: np.ndarray
    mode_scores: np.ndarray
    anchors: np.ndarray

    @classmethod
    def from_predictions(cls, predictions: Any) -> "PlanArrays":
        """From the network's prediction dict (checked by :class:`PlannerOutput`)."""
        plan = PlannerOutput.from_predictions(predictions)
        return cls(to_numpy(plan.trajectory), to_numpy(plan.last_layer_modes), to_numpy(plan.last_layer_logits),
                   to_numpy(plan.mode_anchors))

    @classmethod
    def concatenate(cls, parts: Sequence["PlanArrays"]) -> "PlanArrays":
        """Batches joined along B."""
        return cls(*(np.concatenate(field) for field in zip(*parts)))


def bev_semantic_rgb(semantic: np.ndarray) -> np.ndarray:
    """(H, W) class indices -> (H, W, 3) float RGB in [0, 1]."""
    semantic = np.asarray(semantic).astype(np.int64)
    palette = np.array([matplotlib.colors.to_rgb(colour) for colour in BEV_CLASS_COLOURS])
    if semantic.size and (semantic.min() < 0 or semantic.max() >= len(palette)):
        raise ValueError(f"BEV classes must lie in [0, {len(palette)}), got [{semantic.min()}, {semantic.max()}]")
    return palette[semantic]


def camera_image_hwc(camera_feature: np.ndarray) -> np.ndarray:
    """(3, H, W) camera feature, float in [0, 1] or uint8 as cached (features.storage), or an
    (H, W, 3) picture -> (H, W, 3) float [0, 1]."""
    stored_as_uint8 = str(getattr(camera_feature, "dtype", "")).endswith("uint8")
    image = to_numpy(camera_feature)
    if image.ndim != 3:
        raise ValueError(f"camera image must be 3-D, got {image.shape}")
    if image.shape[0] == 3 and image.shape[2] != 3:
        image = np.transpose(image, (1, 2, 0))
    image = image.astype(np.float64)
    if stored_as_uint8 or image.max(initial=0.0) > 1.0:
        image = image / UINT8_MAX
    return np.clip(image, 0.0, 1.0)


def save_sample_figure(
    path: Path,
    camera_feature: Any,
    lidar_feature: Any = None,
    bev_semantic: Any = None,
    predicted: Any = None,
    ground_truth: Any = None,
    modes: Any = None,
    mode_scores: Any = None,
    anchors: Any = None,
    cameras: Optional[Dict[str, PinholeCamera]] = None,
    camera_config: Any = None,
    lidar_range: Tuple[float, float] = LIDAR_RANGE,
    title: Optional[str] = None,
) -> Path:
    """One PNG: the stitched camera with projected trajectories (top), the LiDAR max-z pillars and the
    BEV semantic map with anchors, every mode (opacity = score), the chosen and the GT trajectory (bottom).

    Every argument but ``path`` and ``camera_feature`` may be None (that layer is left out).
    Trajectories are (P, >=2) ego-frame metres; ``modes`` (K, P, >=2) with ``mode_scores`` (K,) logits.
    """
    predicted, ground_truth = to_numpy(predicted), to_numpy(ground_truth)
    modes, mode_scores, anchors = to_numpy(modes), to_numpy(mode_scores), to_numpy(anchors)
    image = camera_image_hwc(camera_feature)
    fig = plt.figure(figsize=(FIGURE_WIDTH_INCHES, FIGURE_HEIGHT_INCHES))
    grid = fig.add_gridspec(2, 3, height_ratios=(1.0, 2.2))
    ax_camera = fig.add_subplot(grid[0, :])
    ax_camera.imshow(image, interpolation="bilinear")
    ax_camera.set_xlim(-0.5, image.shape[1] - 0.5)
    ax_camera.set_ylim(image.shape[0] - 0.5, -0.5)
    ax_camera.set_title("stitched cam_l0 | cam_f0 | cam_r0 with projected trajectories", fontsize=9)
    ax_camera.axis("off")
    if cameras is not None:
        for name, trajectory in (("gt", ground_truth), ("pred", predicted)):
            if trajectory is None:
                continue
            pixels, visible = project_to_stitched(densify_trajectory(trajectory), cameras, camera_config)
            pixels[~visible] = np.nan  # NaNs break the drawn line where the trajectory leaves the view
            ax_camera.plot(pixels[:, 0], pixels[:, 1], "-", lw=1.5, color=TRAJECTORY_COLOURS[name], label=name)
        ax_camera.legend(loc="lower right", fontsize=7)

    ax_lidar = fig.add_subplot(grid[1, 0])
    if lidar_feature is not None:
        lidar = to_numpy(lidar_feature)
        channel = lidar[min(SUMMARY_PILLAR_CHANNEL, lidar.shape[0] - 1)]
        show_bev(ax_lidar, np.ma.masked_where(channel == 0, channel), lidar_range, lidar_range, cmap="viridis")
    ax_lidar.set_title("LiDAR pillars (max z)", fontsize=9)
    plot_trajectories(ax_lidar, predicted, ground_truth, None, None, anchors)
    ax_lidar.set_xlim(lidar_range[1], lidar_range[0])
    ax_lidar.set_ylim(*lidar_range)

    ax_bev = fig.add_subplot(grid[1, 1])
    if bev_semantic is not None:
        show_bev(ax_bev, bev_semantic_rgb(to_numpy(bev_semantic)), BEV_TARGET_X_RANGE, LIDAR_RANGE)
    ax_bev.set_title("BEV semantic map, anchors, modes, plan, GT", fontsize=9)
    plot_trajectories(ax_bev, predicted, ground_truth, modes, mode_scores, anchors)
    ax_bev.set_xlim(LIDAR_RANGE[1], LIDAR_RANGE[0])
    ax_bev.set_ylim(-4.0, BEV_TARGET_X_RANGE[1] + 4.0)
    ax_bev.legend(loc="lower right", fontsize=7)

    ax_text = fig.add_subplot(grid[1, 2])
    ax_text.axis("off")
    ax_text.text(0.0, 1.0, _mode_summary(predicted, ground_truth, modes, mode_scores), va="top",
                 family="monospace", fontsize=8, transform=ax_text.transAxes)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def _mode_summary(predicted, ground_truth, modes, mode_scores) -> str:
    lines: List[str] = []
    if predicted is not None and ground_truth is not None:
        error = np.linalg.norm(predicted[:, :2] - ground_truth[:, :2], axis=-1)
        lines.append(f"L2 plan vs GT: final {error[-1]:.2f} m, mean {error.mean():.2f} m")
    if ground_truth is not None:
        lines.append(f"GT final (x, y) = ({ground_truth[-1, 0]:.1f}, {ground_truth[-1, 1]:.1f}) m")
    if modes is not None and mode_scores is not None:
        probabilities = 1.0 / (1.0 + np.exp(-mode_scores))
        lines.append("top modes (score, final x, final y):")
        for index in np.argsort(-mode_scores)[:MAX_LISTED_MODES]:
            lines.append(f"  {index:2d}: {probabilities[index]:.2f}  ({modes[index, -1, 0]:5.1f}, {modes[index, -1, 1]:5.1f})")
    return "\n".join(lines) or "no trajectories"


def save_loss_curves(path: Path, histories: Dict[str, Dict[str, Sequence[float]]], title: str = "training loss") -> Path:
    """Loss curves: ``histories[run][component]`` lists one value per step (total = "loss")."""
    components = sorted({name for history in histories.values() for name in history})
    if not components:
        raise ValueError("save_loss_curves needs at least one loss history")
    columns = min(len(components), MAX_PANEL_COLUMNS)
    rows = math.ceil(len(components) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(PANEL_SIZE_INCHES * 1.4 * columns, PANEL_SIZE_INCHES * rows),
                             squeeze=False)
    for ax, component in zip(axes.flat, components):
        for run, history in histories.items():
            values = np.asarray(history.get(component, []), np.float64)
            if values.size:
                ax.plot(np.arange(1, values.size + 1), values, lw=0.6, alpha=0.35)
                ax.plot(np.arange(1, values.size + 1), _running_mean(values), lw=1.4, label=run,
                        color=ax.lines[-1].get_color())
        ax.set_title(component, fontsize=8)
        ax.set_xlabel("step", fontsize=7)
        ax.set_yscale("log" if np.all([np.all(np.asarray(h.get(component, [1.0])) > 0) for h in histories.values()]) else "linear")
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(components):]:
        ax.axis("off")
    fig.suptitle(title)
    return save_figure(fig, path)


RUNNING_MEAN_WINDOW = 10


def _running_mean(values: np.ndarray, window: int = RUNNING_MEAN_WINDOW) -> np.ndarray:
    cumulative = np.cumsum(np.concatenate([[0.0], values]))
    counts = np.minimum(np.arange(1, values.size + 1), window)
    return (cumulative[1:] - cumulative[np.arange(1, values.size + 1) - counts]) / counts
