"""Geometric pillar LiDAR features (GMF-Drive Sec. 3.1) and NAVSIM's TransFuser histogram.

A point cloud ``(N, 5|6)`` = x, y, z, intensity, ring[, lidar_id] in the ego frame is turned into a
BEV map ``(C, H, W)`` on NAVSIM's histogram layout: axis 1 (H) is x, row 0 at ``x_min`` (behind),
axis 2 (W) is y, column 0 at ``y_min`` (right). Three variants share that grid and API:

``"14d"`` (default), channels in this order, raw physical units (see docs/pillars.md):
    f1..f8  per-pillar max of x, y, z, intensity, ring, dx, dy, dz with dx = x - x_c, dy = y - y_c
            ((x_c, y_c) = the cell's geometric centre) and dz = z - mean z of the pillar
    f9      mean intensity
    f10     population variance of intensity (1/m)
    f11..14 linearity (l1-l2)/l1, planarity (l2-l3)/l1, sphericity l3/l1, anisotropy (l1-l3)/l1 of
            the population covariance of the pillar's (x, y, z); 0 with < 3 points or l1 <= 1e-9
``"8d"``    f1..f8 only.
``"histogram"`` NAVSIM v1.1 TransFuser's ``_get_lidar_feature``: counts of points with z > split
            height (and optionally of the rest, first), clipped at ``hist_max_per_pixel`` and
            divided by it. Bit-identical to NAVSIM on the same points.

Empty pillars are 0 in every channel. ``compute_pillar_features`` is the fast path (a numba kernel,
or sorted-segment numpy reductions when numba is missing); ``compute_pillar_features_ref`` is the
plain per-pillar loop the tests compare it with. ``normalize_pillar_features`` is the separate
per-channel scaling the NAVSIM feature builder applies.
"""

from __future__ import annotations

import logging
import math
import sys
from dataclasses import dataclass
from typing import Any, Dict, List, Tuple

import numpy as np

from navsim_gmf.common.validation import reject_non_finite, require_less, require_positive

try:  # numba is a declared dependency; the numpy path keeps the module usable without it.
    import numba
except ImportError:  # pragma: no cover - exercised by forcing backend="numpy" in the tests
    numba = None

logger = logging.getLogger(__name__)

NUMBA_AVAILABLE = numba is not None

KIND_14D = "14d"
KIND_8D = "8d"
KIND_HISTOGRAM = "histogram"
PILLAR_KINDS = (KIND_14D, KIND_8D, KIND_HISTOGRAM)

BACKEND_AUTO = "auto"
BACKEND_NUMBA = "numba"
BACKEND_NUMPY = "numpy"
PILLAR_BACKENDS = (BACKEND_AUTO, BACKEND_NUMBA, BACKEND_NUMPY)

# Point columns (NAVSIM's LidarIndex order); a sixth column (lidar_id) is accepted and ignored.
COL_X, COL_Y, COL_Z, COL_INTENSITY, COL_RING = 0, 1, 2, 3, 4
ACCEPTED_POINT_COLUMNS = (5, 6)
# Columns each variant reads: a point is dropped when any of them is non-finite. The histogram reads
# only x, y, z, as NAVSIM does, so a NaN intensity never changes its counts.
GEOMETRIC_COLUMNS = (COL_X, COL_Y, COL_Z, COL_INTENSITY, COL_RING)
HISTOGRAM_COLUMNS = (COL_X, COL_Y, COL_Z)

CHANNEL_NAMES_14D = (
    "max_x",
    "max_y",
    "max_z",
    "max_intensity",
    "max_ring",
    "max_dx",
    "max_dy",
    "max_dz",
    "mean_intensity",
    "var_intensity",
    "linearity",
    "planarity",
    "sphericity",
    "anisotropy",
)
NUM_CHANNELS_14D = len(CHANNEL_NAMES_14D)
NUM_CHANNELS_8D = 8
CHANNEL_NAMES_8D = CHANNEL_NAMES_14D[:NUM_CHANNELS_8D]
HISTOGRAM_CHANNEL_ABOVE = "above_split"
HISTOGRAM_CHANNEL_BELOW = "below_split"

# Below this many points a 3x3 covariance has rank <= 1 by construction: its shape ratios say only
# "collinear", which is noise for 1-2 points, so they are zeroed (the brief's rule).
MIN_POINTS_FOR_SHAPE = 3
# l1 (m^2) at or below this counts as a point-like pillar whose ratios are undefined -> 0.
MIN_EIGENVALUE = 1e-9
# (max - min) / resolution must be an integer to this relative tolerance.
GRID_INTEGER_TOLERANCE = 1e-9
# Normalisation: population variance of values confined to [0, s] is at most (s / 2)^2.
INTENSITY_VARIANCE_BOUND_FACTOR = 0.5
# Normalisation: |dx|, |dy| <= half a cell because x_c, y_c are the cell centre.
HALF_CELL_FACTOR = 0.5
TWO_PI_OVER_THREE = 2.0 * math.pi / 3.0
# The numba binning re-checks a floor estimate against the real edges only this close (in cells) to
# an edge: far above float64 round-off (~1e-13 cell), rare enough to cost nothing.
NEAR_EDGE_FRACTION = 1e-6


@dataclass
class PillarConfig:
    """Grid, variant and normalisation of the LiDAR BEV features.

    Defaults reproduce NAVSIM v1.1's TransFuser grid (``transfuser_config.py``): +-32 m at 4 px/m.
    """

    # Which features: "14d" (GMF-Drive), "8d" (its pooled-only ablation), "histogram" (TransFuser).
    kind: str = KIND_14D
    # Grid extent in the ego frame (m). x rows from x_min (behind) forward, y columns from y_min
    # (right) leftward; both closed on the far edge exactly like np.histogramdd (see docs).
    x_min: float = -32.0
    x_max: float = 32.0
    y_min: float = -32.0
    y_max: float = 32.0
    # Cell size (m); 0.25 m = NAVSIM's pixels_per_meter 4 and the paper's 0.25 m.
    resolution: float = 0.25
    # Points with z >= this (m) are dropped in every variant: NAVSIM's max_height_lidar (100 m)
    # removes only spurious returns, and sharing it keeps the variants' occupancy identical.
    max_height: float = 100.0
    # Physically impossible values (a corrupt sweep, a unit error): points with z below this (m)
    # are dropped, and intensities / ring indices outside [0, max_intensity] / [0, max_ring] are
    # clipped into them, so one absurd value cannot turn a pillar's statistics into inf or NaN.
    # Counted in a log line (sanitize_points). 256 is more rings than any LiDAR has.
    min_height: float = -100.0
    max_intensity: float = 255.0
    max_ring: float = 255.0
    # Histogram only: points with z > this (m) form the "above" channel (NAVSIM lidar_split_height).
    split_height: float = 0.2
    # Histogram only: also emit the z <= split_height channel, first (NAVSIM's use_ground_plane,
    # off by default as in NAVSIM).
    use_ground_plane: bool = False
    # Histogram only: counts are clipped at this and divided by it (NAVSIM hist_max_per_pixel).
    hist_max_per_pixel: int = 5
    # Normalisation of intensity channels (f4, f9; f10 by (scale / 2)^2): the sensor's full
    # intensity range. 255 = nuScenes and nuPlan's 8-bit reflectivity.
    intensity_scale: float = 255.0
    # Normalisation of the ring channel (f5): the largest ring index, 63 for a 64-beam sensor;
    # a 32-beam nuScenes cloud lands in [0, 0.5].
    ring_scale: float = 63.0
    # Normalisation of max z (f3, m): on the real nuScenes sweep the 99th percentile of pillar max z
    # is 6.8 m (trees, facades), so 8 m keeps almost every pillar in [-0.1, 1]; taller ones exceed 1
    # (not clipped: the height is the information).
    z_scale: float = 8.0
    # Normalisation of max dz = max z - mean z (f8, m): the 99th percentile on that sweep is 2.0 m.
    dz_scale: float = 2.0
    # "auto": numba kernel when numba imports, else numpy; "numba" / "numpy" force one.
    backend: str = BACKEND_AUTO

    def __post_init__(self) -> None:
        reject_non_finite(self)
        if self.kind not in PILLAR_KINDS:
            raise ValueError(f"PillarConfig.kind must be one of {PILLAR_KINDS}, got {self.kind!r}")
        if self.backend not in PILLAR_BACKENDS:
            raise ValueError(
                f"PillarConfig.backend must be one of {PILLAR_BACKENDS}, got {self.backend!r}"
            )
        if self.backend == BACKEND_NUMBA and not NUMBA_AVAILABLE:
            raise ValueError("PillarConfig.backend='numba' but numba is not importable")
        if not self.resolution > 0:
            raise ValueError(f"PillarConfig.resolution must be > 0, got {self.resolution}")
        for lo_name, hi_name in (("x_min", "x_max"), ("y_min", "y_max")):
            lo, hi = getattr(self, lo_name), getattr(self, hi_name)
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ValueError(
                    f"PillarConfig.{hi_name} ({hi}) must be finite and > {lo_name} ({lo})"
                )
            cells = (hi - lo) / self.resolution
            if abs(cells - round(cells)) > GRID_INTEGER_TOLERANCE * max(1.0, cells):
                raise ValueError(
                    f"PillarConfig.resolution ({self.resolution}) must divide "
                    f"{hi_name} - {lo_name} ({hi - lo}) into whole cells"
                )
        if not math.isfinite(self.max_height):
            raise ValueError(f"PillarConfig.max_height must be finite, got {self.max_height}")
        require_less(self, "min_height", "max_height")
        require_positive(self, "max_intensity", "max_ring")
        if not math.isfinite(self.split_height):
            raise ValueError(f"PillarConfig.split_height must be finite, got {self.split_height}")
        if int(self.hist_max_per_pixel) != self.hist_max_per_pixel or self.hist_max_per_pixel < 1:
            raise ValueError(
                f"PillarConfig.hist_max_per_pixel must be an integer >= 1, got "
                f"{self.hist_max_per_pixel}"
            )
        for name in ("intensity_scale", "ring_scale", "z_scale", "dz_scale"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"PillarConfig.{name} must be finite and > 0, got {value}")

    @property
    def grid_shape(self) -> Tuple[int, int]:
        """(H, W) = (cells along x, cells along y)."""
        return (
            int(round((self.x_max - self.x_min) / self.resolution)),
            int(round((self.y_max - self.y_min) / self.resolution)),
        )

    @property
    def num_channels(self) -> int:
        """C of the feature map, the LiDAR backbone's in_chans."""
        return len(self.channel_names)

    @property
    def channel_names(self) -> Tuple[str, ...]:
        """Names of the C channels, in order."""
        if self.kind == KIND_14D:
            return CHANNEL_NAMES_14D
        if self.kind == KIND_8D:
            return CHANNEL_NAMES_8D
        if self.use_ground_plane:
            return (HISTOGRAM_CHANNEL_BELOW, HISTOGRAM_CHANNEL_ABOVE)
        return (HISTOGRAM_CHANNEL_ABOVE,)

    @property
    def uses_numba(self) -> bool:
        """Whether the fast path runs the numba kernel."""
        return self.backend == BACKEND_NUMBA or (self.backend == BACKEND_AUTO and NUMBA_AVAILABLE)


def num_channels(config: PillarConfig | None = None) -> int:
    """Number of channels ``compute_pillar_features`` returns for ``config``."""
    return (config or PillarConfig()).num_channels


def grid_edges(config: PillarConfig) -> Tuple[np.ndarray, np.ndarray]:
    """Cell edges (float64) along x and y, built as NAVSIM builds its histogram bins."""
    height, width = config.grid_shape
    return (
        np.linspace(config.x_min, config.x_max, height + 1),
        np.linspace(config.y_min, config.y_max, width + 1),
    )


def _edge_centres(edges: np.ndarray) -> np.ndarray:
    return 0.5 * (edges[:-1] + edges[1:])


# ----------------------------------------------------------------------------------------------
# Input handling
# ----------------------------------------------------------------------------------------------


def _as_point_array(points: Any) -> np.ndarray:
    """(N, 5|6) C-contiguous float32/float64 array; rejects anything else with the shape."""
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] not in ACCEPTED_POINT_COLUMNS:
        raise ValueError(
            f"points must have shape (N, 5) or (N, 6) = x, y, z, intensity, ring[, lidar_id]; got "
            f"shape {tuple(array.shape)} (NAVSIM's lidar_pc is (6, N): transpose it)"
        )
    if array.dtype not in (np.float32, np.float64):
        # float16 would bin differently from NAVSIM's float32; integers carry no fraction to lose.
        array = array.astype(np.float64 if array.dtype.kind in "iub" else np.float32)
    return np.ascontiguousarray(array)


def _resolve(points: Any, config: PillarConfig | None) -> Tuple[np.ndarray, PillarConfig]:
    config = config or PillarConfig()
    if not isinstance(config, PillarConfig):
        raise TypeError(f"config must be a PillarConfig, got {type(config).__name__}")
    return _as_point_array(points), config


def _read_columns(config: PillarConfig) -> Tuple[int, ...]:
    return HISTOGRAM_COLUMNS if config.kind == KIND_HISTOGRAM else GEOMETRIC_COLUMNS


def _log_nonfinite(num_nonfinite: int, num_points: int) -> None:
    if num_nonfinite:
        logger.debug("pillars: dropped %d non-finite points of %d", num_nonfinite, num_points)


def sanitize_points(points: np.ndarray, config: PillarConfig) -> Tuple[np.ndarray, int, int]:
    """Drop points below ``min_height`` and clip intensity / ring into their physical ranges.

    Non-finite values are left to the binning (dropped and counted there). Returns the cloud
    (the input itself when nothing is wrong, so a clean sweep costs one pass of comparisons),
    the number of dropped points and the number of clipped values; both are logged.
    """
    z = points[:, COL_Z]
    too_low = z < config.min_height
    clip_columns = () if config.kind == KIND_HISTOGRAM else (
        (COL_INTENSITY, config.max_intensity), (COL_RING, config.max_ring))
    # Non-finite values are not clipped: the binning drops their points, as for any other column.
    out_of_range = [(column, high, ((points[:, column] < 0) | (points[:, column] > high)) & np.isfinite(points[:, column]))
                    for column, high in clip_columns]
    num_dropped = int(np.count_nonzero(too_low))
    num_clipped = sum(int(np.count_nonzero(mask)) for _, _, mask in out_of_range)
    if not num_dropped and not num_clipped:
        return points, 0, 0
    cleaned = points.copy() if num_clipped else points
    for column, high, mask in out_of_range:
        if mask.any():
            np.clip(cleaned[:, column], 0.0, high, out=cleaned[:, column])
    if num_dropped:
        cleaned = cleaned[~too_low]
    logger.warning(
        "pillars: dropped %d of %d LiDAR points below z = %g m and clipped %d intensity / ring values into "
        "[0, %g] / [0, %g] (PillarConfig.min_height, max_intensity, max_ring): physically impossible values",
        num_dropped, points.shape[0], config.min_height, num_clipped, config.max_intensity, config.max_ring)
    return cleaned, num_dropped, num_clipped


# ----------------------------------------------------------------------------------------------
# Shape descriptors
# ----------------------------------------------------------------------------------------------


def symmetric_eigenvalues_3x3(
    cxx: np.ndarray,
    cyy: np.ndarray,
    czz: np.ndarray,
    cxy: np.ndarray,
    cxz: np.ndarray,
    cyz: np.ndarray,
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form (trigonometric) eigenvalues l1 >= l2 >= l3 of batched symmetric 3x3 matrices.

    Inputs are the six unique entries, any broadcastable float64 arrays. Results are clamped to
    >= 0 because the callers feed covariances, where a negative value is round-off.
    """
    mean_diag = (cxx + cyy + czz) / 3.0
    off_sq = cxy * cxy + cxz * cxz + cyz * cyz
    dxx, dyy, dzz = cxx - mean_diag, cyy - mean_diag, czz - mean_diag
    spread = np.sqrt((dxx * dxx + dyy * dyy + dzz * dzz + 2.0 * off_sq) / 6.0)
    # spread == 0 means A = mean_diag * I: any angle gives the triple eigenvalue.
    safe = np.where(spread > 0.0, spread, 1.0)
    bxx, byy, bzz = dxx / safe, dyy / safe, dzz / safe
    bxy, bxz, byz = cxy / safe, cxz / safe, cyz / safe
    half_det = 0.5 * (
        bxx * (byy * bzz - byz * byz)
        - bxy * (bxy * bzz - byz * bxz)
        + bxz * (bxy * byz - byy * bxz)
    )
    angle = np.arccos(np.clip(half_det, -1.0, 1.0)) / 3.0
    l1 = mean_diag + 2.0 * spread * np.cos(angle)
    l3 = mean_diag + 2.0 * spread * np.cos(angle + TWO_PI_OVER_THREE)
    l2 = 3.0 * mean_diag - l1 - l3
    return np.maximum(l1, 0.0), np.maximum(l2, 0.0), np.maximum(l3, 0.0)


def _shape_descriptors(
    l1: np.ndarray, l2: np.ndarray, l3: np.ndarray, count: np.ndarray
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Linearity, planarity, sphericity, anisotropy; 0 where undefined (see module docstring)."""
    defined = (count >= MIN_POINTS_FOR_SHAPE) & (l1 > MIN_EIGENVALUE)
    inv = np.where(defined, 1.0 / np.where(defined, l1, 1.0), 0.0)
    return (l1 - l2) * inv, (l2 - l3) * inv, l3 * inv, (l1 - l3) * inv


# ----------------------------------------------------------------------------------------------
# Numpy fast path (fallback when numba is unavailable)
# ----------------------------------------------------------------------------------------------


def _bin_axis_numpy(values: np.ndarray, edges: np.ndarray, inv_res: float) -> np.ndarray:
    """np.histogramdd's bin of each finite value (-1 outside): search 'right', last edge closed.

    A floor estimate is corrected by one step against the actual edges, so the result is the
    histogramdd bin even where linspace edges are not exact multiples of the resolution.
    """
    cells = edges.size - 1
    position = values - edges[0]
    position *= inv_res
    # Clamping to cells - 0.5 (in float, before the int cast) keeps far-off values castable and
    # puts value == edges[-1] in the last cell, as histogramdd does.
    np.maximum(position, 0.0, out=position)
    np.minimum(position, cells - 0.5, out=position)
    index = position.astype(np.int64)
    index -= values < edges[index]
    index += (values >= edges[index + 1]) & (index < cells - 1)
    index[(values < edges[0]) | (values > edges[-1])] = -1
    return index


def _valid_cells_numpy(
    points: np.ndarray, config: PillarConfig
) -> Tuple[np.ndarray, np.ndarray, int]:
    """Indices of kept points, their flat cell ids, and the number of non-finite points."""
    x_edges, y_edges = grid_edges(config)
    # Column by column: numpy's all(axis=1) over 5 entries is several times slower.
    finite = np.isfinite(points[:, COL_X])
    for column in _read_columns(config)[1:]:
        finite &= np.isfinite(points[:, column])
    num_nonfinite = int(points.shape[0] - np.count_nonzero(finite))
    keep = np.flatnonzero(finite)
    kept = points[keep] if num_nonfinite else points
    inv_res = 1.0 / config.resolution
    ix = _bin_axis_numpy(kept[:, COL_X].astype(np.float64), x_edges, inv_res)
    iy = _bin_axis_numpy(kept[:, COL_Y].astype(np.float64), y_edges, inv_res)
    inside = np.flatnonzero((ix >= 0) & (iy >= 0) & (kept[:, COL_Z] < config.max_height))
    width = config.grid_shape[1]
    return keep[inside], ix[inside] * width + iy[inside], num_nonfinite


def _histogram_from_cells(
    cells: np.ndarray, z: np.ndarray, config: PillarConfig, dtype: np.dtype
) -> np.ndarray:
    """Clip-and-scale counts of NAVSIM's split channels from flat cell ids."""
    height, width = config.grid_shape
    above = z > config.split_height
    groups = [~above, above] if config.use_ground_plane else [above]
    limit = float(config.hist_max_per_pixel)
    channels = []
    for members in groups:
        counts = np.bincount(cells[members], minlength=height * width).astype(np.float64)
        channels.append(np.minimum(counts, limit) / limit)
    return np.stack(channels).reshape(len(groups), height, width).astype(dtype)


def _segment_order(cells: np.ndarray, num_cells: int) -> np.ndarray:
    # A stable sort of 16-bit keys is a linear-time radix sort in numpy; NAVSIM's 256 x 256 fits.
    if num_cells <= np.iinfo(np.uint16).max + 1:
        return np.argsort(cells.astype(np.uint16), kind="stable")
    return np.argsort(cells, kind="stable")


def _geometric_numpy(
    points: np.ndarray, keep: np.ndarray, cells: np.ndarray, config: PillarConfig, dtype: np.dtype
) -> np.ndarray:
    height, width = config.grid_shape
    channels = config.num_channels
    out = np.zeros((channels, height * width), dtype=dtype)
    if cells.size == 0:
        return out.reshape(channels, height, width)
    order = _segment_order(cells, height * width)
    sorted_cells = cells[order]
    new_segment = np.empty(sorted_cells.size, dtype=bool)
    new_segment[0] = True
    np.not_equal(sorted_cells[1:], sorted_cells[:-1], out=new_segment[1:])
    starts = np.flatnonzero(new_segment)
    # segment[i] = index of point i's pillar among the occupied ones; bincount over it is a
    # one-pass scatter-sum, several times faster than add.reduceat.
    segment = np.cumsum(new_segment) - 1
    occupied = sorted_cells[starts]
    num_occupied = occupied.size
    counts = np.bincount(segment, minlength=num_occupied).astype(np.float64)

    def segment_sum(values: np.ndarray) -> np.ndarray:
        return np.bincount(segment, weights=values, minlength=num_occupied)

    rows = points[keep[order]]
    x_edges, y_edges = grid_edges(config)
    # Offsets from the cell centre are < one cell, so float64 sums of them keep sub-mm spreads even
    # at 30 m; z and intensity are centred on their pillar mean in the second pass.
    u = rows[:, COL_X] - _edge_centres(x_edges)[sorted_cells // width]
    v = rows[:, COL_Y] - _edge_centres(y_edges)[sorted_cells % width]
    z = rows[:, COL_Z].astype(np.float64)
    mean_z = segment_sum(z) / counts

    features = np.empty((channels, num_occupied))
    for channel, column in enumerate(GEOMETRIC_COLUMNS):
        features[channel] = np.maximum.reduceat(rows[:, column], starts)
    # max(x) - x_c == max(x - x_c): subtracting a constant is monotonic, also after rounding.
    features[5] = features[0] - _edge_centres(x_edges)[occupied // width]
    features[6] = features[1] - _edge_centres(y_edges)[occupied % width]
    features[7] = features[2] - mean_z
    if config.kind == KIND_14D:
        intensity = rows[:, COL_INTENSITY].astype(np.float64)
        mean_u, mean_v = segment_sum(u) / counts, segment_sum(v) / counts
        mean_r = segment_sum(intensity) / counts
        du = u - mean_u[segment]
        dv = v - mean_v[segment]
        dz = z - mean_z[segment]
        dr = intensity - mean_r[segment]
        moments = [segment_sum(a * b) / counts for a, b in ((du, du), (dv, dv), (dz, dz),
                                                             (du, dv), (du, dz), (dv, dz))]
        features[8] = mean_r
        features[9] = segment_sum(dr * dr) / counts
        features[10:14] = _shape_descriptors(*symmetric_eigenvalues_3x3(*moments), counts)
    out[:, occupied] = features
    return out.reshape(channels, height, width)


# ----------------------------------------------------------------------------------------------
# Numba fast path
# ----------------------------------------------------------------------------------------------

if NUMBA_AVAILABLE:

    @numba.njit(cache=True, nogil=True, inline="always")
    def _bin_axis_nb(value, edges, inv_res):  # pragma: no cover - compiled
        """np.histogramdd's bin of a finite value, and whether it is inside the edges.

        Branch-free except for values within NEAR_EDGE_FRACTION of a cell edge, where the floor
        estimate is checked against the actual edges (rare, so the branch predicts well).
        """
        cells = edges.size - 1
        lo, hi = edges[0], edges[cells]
        inside = (value >= lo) & (value <= hi)
        # Clamping to cells - 0.5 puts value == hi in the last cell, as histogramdd does.
        position = min(max((value - lo) * inv_res, 0.0), cells - 0.5)
        index = int(position)
        fraction = position - index
        if fraction < NEAR_EDGE_FRACTION or fraction > 1.0 - NEAR_EDGE_FRACTION:
            while index > 0 and value < edges[index]:
                index -= 1
            while index < cells - 1 and value >= edges[index + 1]:
                index += 1
        return index, inside

    @numba.njit(cache=True, nogil=True)
    def _bin_points_nb(points, x_edges, y_edges, inv_res, max_height, num_read_columns):
        """Flat cell id per point (-1 = dropped) and the number of non-finite points."""
        num_points = points.shape[0]
        width = y_edges.size - 1
        cells = np.empty(num_points, dtype=np.int64)
        num_nonfinite = 0
        for i in range(num_points):
            x = np.float64(points[i, COL_X])
            y = np.float64(points[i, COL_Y])
            z = np.float64(points[i, COL_Z])
            # 0 * v is NaN exactly when v is NaN or inf: one compare checks every read column.
            probe = 0.0 * x + 0.0 * y + 0.0 * z
            if num_read_columns > len(HISTOGRAM_COLUMNS):
                probe += 0.0 * points[i, COL_INTENSITY] + 0.0 * points[i, COL_RING]
            finite = probe == 0.0
            num_nonfinite += not finite
            # Non-finite points are binned as the origin and discarded by `keep` below.
            ix, inside_x = _bin_axis_nb(x if finite else 0.0, x_edges, inv_res)
            iy, inside_y = _bin_axis_nb(y if finite else 0.0, y_edges, inv_res)
            keep = finite & inside_x & inside_y & (z < max_height)
            cells[i] = ix * width + iy if keep else -1
        return cells, num_nonfinite

    @numba.njit(cache=True, nogil=True)
    def _histogram_nb(points, cells, split_height, use_ground_plane, limit, out):
        """NAVSIM's clipped, scaled counts: channel 0 = z <= split (if kept), last = z > split."""
        width = out.shape[2]
        counts = np.zeros((out.shape[0], out.shape[1] * width), dtype=np.int64)
        for i in range(cells.size):
            c = cells[i]
            if c >= 0:
                above = points[i, COL_Z] > split_height
                if above:
                    counts[counts.shape[0] - 1, c] += 1
                elif use_ground_plane:
                    counts[0, c] += 1
        for k in range(counts.shape[0]):
            for c in range(counts.shape[1]):
                # min(count, limit) / limit in float64, then cast: NAVSIM's exact arithmetic.
                out[k, c // width, c % width] = min(counts[k, c], limit) / np.float64(limit)

    @numba.njit(cache=True, nogil=True, inline="always")
    def _symmetric_eigenvalues_3x3_nb(cxx, cyy, czz, cxy, cxz, cyz):  # pragma: no cover
        mean_diag = (cxx + cyy + czz) / 3.0
        dxx, dyy, dzz = cxx - mean_diag, cyy - mean_diag, czz - mean_diag
        spread = math.sqrt(
            (dxx * dxx + dyy * dyy + dzz * dzz + 2.0 * (cxy * cxy + cxz * cxz + cyz * cyz)) / 6.0
        )
        if spread <= 0.0:
            value = max(mean_diag, 0.0)
            return value, value, value
        bxx, byy, bzz = dxx / spread, dyy / spread, dzz / spread
        bxy, bxz, byz = cxy / spread, cxz / spread, cyz / spread
        half_det = 0.5 * (
            bxx * (byy * bzz - byz * byz)
            - bxy * (bxy * bzz - byz * bxz)
            + bxz * (bxy * byz - byy * bxz)
        )
        half_det = min(max(half_det, -1.0), 1.0)
        angle = math.acos(half_det) / 3.0
        l1 = mean_diag + 2.0 * spread * math.cos(angle)
        l3 = mean_diag + 2.0 * spread * math.cos(angle + TWO_PI_OVER_THREE)
        l2 = 3.0 * mean_diag - l1 - l3
        return max(l1, 0.0), max(l2, 0.0), max(l3, 0.0)

    @numba.njit(cache=True, nogil=True)
    def _geometric_nb(points, cells, centre_x, centre_y, with_statistics, out):
        """Counting sort of the kept points by cell, then two exact passes over each pillar."""
        width = centre_y.size
        num_cells = centre_x.size * width
        starts = np.zeros(num_cells + 1, dtype=np.int64)
        for i in range(cells.size):
            if cells[i] >= 0:
                starts[cells[i] + 1] += 1
        for c in range(num_cells):
            starts[c + 1] += starts[c]
        # Copy the read columns into cell order once, so the per-pillar passes read sequentially
        # instead of gathering scattered rows twice.
        fill = starts[:-1].copy()
        ordered = np.empty((starts[num_cells], len(GEOMETRIC_COLUMNS)), dtype=points.dtype)
        for i in range(cells.size):
            c = cells[i]
            if c >= 0:
                slot = fill[c]
                for k in range(len(GEOMETRIC_COLUMNS)):
                    ordered[slot, k] = points[i, k]
                fill[c] = slot + 1

        for c in range(num_cells):
            first, last = starts[c], starts[c + 1]
            count = last - first
            if count == 0:
                continue
            row = c // width
            col = c - row * width
            xc, yc = centre_x[row], centre_y[col]
            max_x, max_y = ordered[first, COL_X], ordered[first, COL_Y]
            max_z, max_r = ordered[first, COL_Z], ordered[first, COL_INTENSITY]
            max_ring = ordered[first, COL_RING]
            sum_u = 0.0
            sum_v = 0.0
            sum_z = 0.0
            sum_r = 0.0
            for j in range(first, last):
                x, y, z = ordered[j, COL_X], ordered[j, COL_Y], ordered[j, COL_Z]
                r, ring = ordered[j, COL_INTENSITY], ordered[j, COL_RING]
                max_x = max(max_x, x)
                max_y = max(max_y, y)
                max_z = max(max_z, z)
                max_r = max(max_r, r)
                max_ring = max(max_ring, ring)
                # Offsets from the cell centre (< one cell): sums of raw 30 m coordinates would
                # cancel the sub-mm spread away.
                sum_u += np.float64(x) - xc
                sum_v += np.float64(y) - yc
                sum_z += np.float64(z)
                sum_r += np.float64(r)
            mean_z = sum_z / count
            out[0, row, col] = max_x
            out[1, row, col] = max_y
            out[2, row, col] = max_z
            out[3, row, col] = max_r
            out[4, row, col] = max_ring
            out[5, row, col] = np.float64(max_x) - xc
            out[6, row, col] = np.float64(max_y) - yc
            out[7, row, col] = np.float64(max_z) - mean_z
            if not with_statistics:
                continue
            mean_u, mean_v, mean_r = sum_u / count, sum_v / count, sum_r / count
            cuu = 0.0
            cvv = 0.0
            czz = 0.0
            cuv = 0.0
            cuz = 0.0
            cvz = 0.0
            crr = 0.0
            for j in range(first, last):
                du = (np.float64(ordered[j, COL_X]) - xc) - mean_u
                dv = (np.float64(ordered[j, COL_Y]) - yc) - mean_v
                dz = np.float64(ordered[j, COL_Z]) - mean_z
                dr = np.float64(ordered[j, COL_INTENSITY]) - mean_r
                cuu += du * du
                cvv += dv * dv
                czz += dz * dz
                cuv += du * dv
                cuz += du * dz
                cvz += dv * dz
                crr += dr * dr
            out[8, row, col] = mean_r
            out[9, row, col] = crr / count
            if count < MIN_POINTS_FOR_SHAPE:
                continue
            l1, l2, l3 = _symmetric_eigenvalues_3x3_nb(
                cuu / count, cvv / count, czz / count, cuv / count, cuz / count, cvz / count
            )
            if l1 <= MIN_EIGENVALUE:
                continue
            out[10, row, col] = (l1 - l2) / l1
            out[11, row, col] = (l2 - l3) / l1
            out[12, row, col] = l3 / l1
            out[13, row, col] = (l1 - l3) / l1


def _valid_cells_numba(
    points: np.ndarray, config: PillarConfig
) -> Tuple[np.ndarray, int]:
    x_edges, y_edges = grid_edges(config)
    cells, num_nonfinite = _bin_points_nb(
        points,
        x_edges,
        y_edges,
        1.0 / config.resolution,
        float(config.max_height),
        len(_read_columns(config)),
    )
    return cells, int(num_nonfinite)


# ----------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------


def compute_pillar_features(
    points: Any, config: PillarConfig | None = None, *, dtype: Any = np.float32
) -> np.ndarray:
    """BEV LiDAR features ``(C, H, W)`` of one cloud (fast path).

    :param points: (N, 5) or (N, 6) numpy array or torch tensor, x, y, z, intensity, ring[,
        lidar_id] in the ego frame (metres). Points outside the grid or with z >= max_height are
        dropped; points with a non-finite value in a column the variant reads are dropped and
        counted in a DEBUG log line.
    :param config: grid and variant; default PillarConfig() (14-D, NAVSIM's 256 x 256 grid).
    :param dtype: output dtype; float32 for the model, float64 for agreement tests.
    :return: (config.num_channels, H, W) array in raw physical units (see module docstring);
        empty pillars are 0.
    :raises ValueError: for a points array that is not (N, 5) or (N, 6).
    """
    points, config = _resolve(points, config)
    points = sanitize_points(points, config)[0]
    dtype = np.dtype(dtype)
    height, width = config.grid_shape
    num_points = points.shape[0]
    if config.uses_numba and num_points:
        cells, num_nonfinite = _valid_cells_numba(points, config)
        _log_nonfinite(num_nonfinite, num_points)
        out = np.zeros((config.num_channels, height, width), dtype=dtype)
        if config.kind == KIND_HISTOGRAM:
            _histogram_nb(
                points,
                cells,
                float(config.split_height),
                config.use_ground_plane,
                int(config.hist_max_per_pixel),
                out,
            )
            return out
        x_edges, y_edges = grid_edges(config)
        _geometric_nb(
            points,
            cells,
            _edge_centres(x_edges),
            _edge_centres(y_edges),
            config.kind == KIND_14D,
            out,
        )
        return out
    keep, cells, num_nonfinite = _valid_cells_numpy(points, config)
    _log_nonfinite(num_nonfinite, num_points)
    if config.kind == KIND_HISTOGRAM:
        return _histogram_from_cells(cells, points[keep, COL_Z], config, dtype)
    return _geometric_numpy(points, keep, cells, config, dtype)


def compute_pillar_features_ref(
    points: Any, config: PillarConfig | None = None, *, dtype: Any = np.float32
) -> np.ndarray:
    """Plain reference of ``compute_pillar_features``: group points per pillar, loop over pillars.

    Same contract and output; used only by the tests (it is slow).
    """
    points, config = _resolve(points, config)
    points = sanitize_points(points, config)[0]
    height, width = config.grid_shape
    out = np.zeros((config.num_channels, height, width), dtype=np.float64)
    x_edges, y_edges = grid_edges(config)
    centres_x, centres_y = _edge_centres(x_edges), _edge_centres(y_edges)

    finite = np.isfinite(points[:, list(_read_columns(config))]).all(axis=1)
    _log_nonfinite(int(np.count_nonzero(~finite)), points.shape[0])
    pillars: Dict[Tuple[int, int], List[int]] = {}
    for i in np.flatnonzero(finite):
        x, y, z = (float(v) for v in points[i, :3])
        if not z < config.max_height:
            continue
        if not (x_edges[0] <= x <= x_edges[-1] and y_edges[0] <= y <= y_edges[-1]):
            continue
        # np.histogramdd's rule: side='right' search, the last edge belongs to the last cell.
        row = min(int(np.searchsorted(x_edges, x, side="right")) - 1, height - 1)
        col = min(int(np.searchsorted(y_edges, y, side="right")) - 1, width - 1)
        pillars.setdefault((row, col), []).append(i)

    for (row, col), members in pillars.items():
        pillar = points[members].astype(np.float64)
        x, y, z = pillar[:, COL_X], pillar[:, COL_Y], pillar[:, COL_Z]
        if config.kind == KIND_HISTOGRAM:
            above = int(np.count_nonzero(z > config.split_height))
            counts = [len(members) - above, above] if config.use_ground_plane else [above]
            for channel, count in enumerate(counts):
                out[channel, row, col] = min(count, config.hist_max_per_pixel)
            continue
        intensity, ring = pillar[:, COL_INTENSITY], pillar[:, COL_RING]
        dx = x - centres_x[row]
        dy = y - centres_y[col]
        dz = z - z.mean()
        pooled = [x, y, z, intensity, ring, dx, dy, dz]
        out[:NUM_CHANNELS_8D, row, col] = [values.max() for values in pooled]
        if config.kind == KIND_8D:
            continue
        out[8, row, col] = intensity.mean()
        out[9, row, col] = intensity.var()
        if len(members) < MIN_POINTS_FOR_SHAPE:
            continue
        covariance = np.cov(np.stack([dx, dy, z]), bias=True)
        l3, l2, l1 = np.clip(np.linalg.eigvalsh(covariance), 0.0, None)
        if l1 <= MIN_EIGENVALUE:
            continue
        out[10:14, row, col] = [(l1 - l2) / l1, (l2 - l3) / l1, l3 / l1, (l1 - l3) / l1]
    if config.kind == KIND_HISTOGRAM:
        out /= config.hist_max_per_pixel
    return out.astype(dtype)


def pillar_channel_scales(config: PillarConfig | None = None) -> np.ndarray:
    """Per-channel divisors (float64, (C,)) that ``normalize_pillar_features`` applies.

    14-D / 8-D: x and y by the grid half-extent, z by z_scale, intensity by intensity_scale, ring
    by ring_scale, dx and dy by half a cell, dz by dz_scale, mean intensity by intensity_scale,
    intensity variance by (intensity_scale / 2)^2 (its bound), shape ratios by 1 (already in
    [0, 1]). Histogram: 1 (NAVSIM already scales it to [0, 1]).
    """
    config = config or PillarConfig()
    if config.kind == KIND_HISTOGRAM:
        return np.ones(config.num_channels)
    half_cell = HALF_CELL_FACTOR * config.resolution
    intensity_std_bound = INTENSITY_VARIANCE_BOUND_FACTOR * config.intensity_scale
    scales = (
        max(abs(config.x_min), abs(config.x_max)),
        max(abs(config.y_min), abs(config.y_max)),
        config.z_scale,
        config.intensity_scale,
        config.ring_scale,
        half_cell,
        half_cell,
        config.dz_scale,
        config.intensity_scale,
        intensity_std_bound * intensity_std_bound,
        1.0,
        1.0,
        1.0,
        1.0,
    )
    return np.asarray(scales[: config.num_channels], dtype=np.float64)


def normalize_pillar_features(features: Any, config: PillarConfig | None = None) -> Any:
    """Divide each channel by its scale (``pillar_channel_scales``) so it lands near [-1, 1].

    A pure per-channel scaling (no offset), so empty pillars stay 0.

    :param features: (C, H, W) or (B, C, H, W) numpy array or torch tensor from
        ``compute_pillar_features`` with the same config.
    :return: same type, shape and dtype (float32 input stays float32).
    :raises ValueError: when the channel axis (-3) does not have config.num_channels entries.
    """
    config = config or PillarConfig()
    shape = tuple(features.shape)
    if len(shape) not in (3, 4) or shape[-3] != config.num_channels:
        raise ValueError(
            f"features must be (C, H, W) or (B, C, H, W) with C = {config.num_channels} for kind "
            f"{config.kind!r}; got shape {shape}"
        )
    scales = pillar_channel_scales(config).reshape(-1, 1, 1)
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(features, torch.Tensor):
        divisor = torch.as_tensor(scales, device=features.device)
        return (features.double() / divisor).to(features.dtype)
    features = np.asarray(features)
    return (features / scales).astype(features.dtype, copy=False)


__all__ = [
    "PillarConfig",
    "compute_pillar_features",
    "compute_pillar_features_ref",
    "normalize_pillar_features",
    "pillar_channel_scales",
    "num_channels",
    "grid_edges",
    "symmetric_eigenvalues_3x3",
    "CHANNEL_NAMES_14D",
    "PILLAR_KINDS",
    "NUMBA_AVAILABLE",
]
