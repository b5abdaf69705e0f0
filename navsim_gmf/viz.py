"""Pictures shared by the CLI, the demo report and the Lightning visualisation callback.

BEV conventions (docs/contributing.md): array rows = x (forward, row 0 behind), columns = y (column
0 at the right). Plots show the ego's forward direction UP and its left to the LEFT, so an array is
drawn flipped vertically and horizontally (``origin="lower"`` plus an inverted y axis).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional, Sequence, Tuple

import matplotlib

matplotlib.use("Agg")  # headless: scoring machines and CI have no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

# Figure geometry.
PANEL_SIZE_INCHES = 2.6
DPI = 110
MAX_PANEL_COLUMNS = 5
# Robust colour limits: the 1st..99th percentile of occupied cells, so one tall return does not
# flatten a whole channel.
LOW_PERCENTILE, HIGH_PERCENTILE = 1.0, 99.0
TRAJECTORY_COLOURS = {"gt": "#2ca02c", "pred": "#d62728", "anchor": "#bbbbbb", "mode": "#1f77b4"}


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
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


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
