"""The BEV geometry every consumer shares, set once by the LiDAR feature config.

The LiDAR grid (``features.pillars``: extent and cell size) fixes where every BEV map lies: the
backbone's LiDAR features, the FPN map the planner samples, the agent targets' extent, the BEV
semantic target, HCA's bearing prior and BEV-SSM's polar encoding and distance decay.
``GMFDriveConfig`` derives each consumer's field from :class:`BEVGeometry`; a consumer field set by
hand to another value is an error naming both. A consumer config built on its own (a unit test, a
module reused elsewhere) leaves the field unset and falls back to NAVSIM's grid below.

Axes (the convention of NAVSIM's histogram, docs/contributing.md): rows = x (row 0 behind,
``x_min``), columns = y (column 0 right, ``y_min``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, Tuple

import numpy as np

# NAVSIM's (TransFuser's) LiDAR grid: +-32 m at 0.25 m cells, and its BEV target's 0.25 m pixels.
NAVSIM_HALF_EXTENT_M = 32.0
NAVSIM_RESOLUTION_M = 0.25
NAVSIM_EXTENT_M = (-NAVSIM_HALF_EXTENT_M, NAVSIM_HALF_EXTENT_M)
# A ResNet's last stage is 1/32 of its input: the grid of BEV tokens of the perception neck.
RESNET_OUTPUT_STRIDE = 32
# A pose is (x, y, heading) in the ego frame (m, m, rad); an anchor or a sampling point is (x, y).
POSE_DIMS = 3
XY_DIMS = 2
# A cell's centre lies half a cell from its lower edge (cell i spans [i, i + 1) in cell units).
CELL_CENTRE = 0.5


@dataclass(frozen=True)
class BEVGeometry:
    """Extent (m) and cell size (m) of the LiDAR BEV grid, and what follows from them."""

    x_min: float = -NAVSIM_HALF_EXTENT_M
    x_max: float = NAVSIM_HALF_EXTENT_M
    y_min: float = -NAVSIM_HALF_EXTENT_M
    y_max: float = NAVSIM_HALF_EXTENT_M
    resolution: float = NAVSIM_RESOLUTION_M

    @classmethod
    def from_pillars(cls, pillars: Any) -> "BEVGeometry":
        """The geometry of a ``PillarConfig``."""
        return cls(pillars.x_min, pillars.x_max, pillars.y_min, pillars.y_max, pillars.resolution)

    @property
    def x_range(self) -> Tuple[float, float]:  # noqa: D102
        return (float(self.x_min), float(self.x_max))

    @property
    def y_range(self) -> Tuple[float, float]:  # noqa: D102
        return (float(self.y_min), float(self.y_max))

    @property
    def is_centred_square(self) -> bool:
        """Whether the grid is [-R, R] on both axes, which the planner, heads and targets assume."""
        return -self.x_min == self.x_max == -self.y_min == self.y_max

    @property
    def half_extent(self) -> float:
        """R of a centred square grid [-R, R] x [-R, R]."""
        if not self.is_centred_square:
            raise ValueError(
                f"the BEV consumers need a centred square LiDAR grid [-R, R] x [-R, R], got "
                f"x {self.x_range}, y {self.y_range} (features.pillars.x_min/x_max/y_min/y_max)"
            )
        return float(self.x_max)

    @property
    def grid_shape(self) -> Tuple[int, int]:
        """(rows, columns) of the LiDAR grid."""
        return (int(round((self.x_max - self.x_min) / self.resolution)),
                int(round((self.y_max - self.y_min) / self.resolution)))

    @property
    def token_grid(self) -> Tuple[int, int]:
        """(rows, columns) of the BEV tokens after the LiDAR ResNet's stride 32."""
        rows, columns = self.grid_shape
        return (rows // RESNET_OUTPUT_STRIDE, columns // RESNET_OUTPUT_STRIDE)


NAVSIM_GEOMETRY = BEVGeometry()


def fill_unset(config: Any, defaults: Mapping[str, Any]) -> Any:
    """A copy of a consumer config with each unset (None) field of ``defaults`` filled in.

    Modules call it on their config at construction, so a config built outside ``GMFDriveConfig``
    still has concrete values (NAVSIM's geometry, the default widths).
    """
    unset = {name: value for name, value in defaults.items() if getattr(config, name) is None}
    return dataclasses.replace(config, **unset) if unset else config


# The corners of a box in its own frame, in units of (length / 2, width / 2): front-left,
# front-right, rear-right, rear-left (a closed polygon's order).
BOX_CORNER_SIGNS = ((1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0))


def box_corners_xy(x: Any, y: Any, heading: Any, length: Any, width: Any) -> np.ndarray:
    """(..., 4, 2) float64 corners of oriented boxes (centre, heading in rad, full length and width),
    in the order of ``BOX_CORNER_SIGNS``; arguments broadcast against each other.

    NAVSIM's BEV raster needs nuPlan's own arithmetic to reproduce TransFuser's pixels bit for bit:
    that is ``features.targets.box_corners``, not this.
    """
    x, y, heading, length, width = (np.asarray(v, dtype=np.float64) for v in (x, y, heading, length, width))
    signs = np.asarray(BOX_CORNER_SIGNS)
    along = signs[:, 0] * (length[..., None] / 2.0)  # (..., 4) offsets along the heading
    across = signs[:, 1] * (width[..., None] / 2.0)  # (..., 4) offsets to the left
    cos_h, sin_h = np.cos(heading)[..., None], np.sin(heading)[..., None]
    return np.stack((x[..., None] + cos_h * along - sin_h * across, y[..., None] + sin_h * along + cos_h * across), -1)
