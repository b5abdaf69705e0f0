"""Training targets, as NAVSIM TransFuser's target builder, on plain arrays (no NAVSIM needed).

- ``trajectory_target``: (8, 3) future ego poses x, y, heading in the current ego frame.
- ``agent_targets``: (30, 5) [x, y, heading, length, width] of the nearest vehicles whose centre is
  inside the +-32 m LiDAR square (bounds inclusive), nearest first, zero-padded, and (30,) bool
  labels (True for a real agent).
- ``bev_semantic_target``: (128, 256) int64 class ids on the *front half* of the BEV grid
  (row r <-> x in [0.25 r, 0.25 (r + 1)) m ahead, column c <-> y in [0.25 c - 32, 0.25 (c + 1) - 32) m,
  column 0 = right), 7 classes drawn in this order, later ones overwriting earlier ones:
  0 background, 1 road (LANE + INTERSECTION polygons), 2 walkways (WALKWAYS polygons),
  3 centerline (LANE + LANE_CONNECTOR baselines, 2 px wide), 4 static objects (czone_sign, barrier,
  traffic_cone, generic_object boxes), 5 vehicles, 6 pedestrians.

The rasterisation reproduces TransFuser's exactly: geometries go to the ego frame, metres to pixels
by ``coord / 0.25 + (0, 128)`` truncated toward zero, OpenCV fills polygons / draws polylines on a
canvas whose image rows are y and columns x, and the canvas is transposed (TransFuser writes it as
``rot90`` then a row flip, which is the same permutation) so rows are x and columns y.

``map_api`` is duck-typed: ``get_proximal_map_objects(point, radius, layers)`` with ``point.x``,
``point.y`` and ``layers`` a list of ``SemanticMapLayer`` members, returning ``{layer: [object]}``;
objects have ``.polygon`` (shapely Polygon, global frame) and, for lanes and lane connectors,
``.baseline_path.linestring`` (shapely LineString). nuplan's map API is one; the synthetic world
provides another. Layers are matched by ``.name`` so a stand-in enum works too.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
from shapely import affinity

from navsim_gmf.features.keys import BEV_CLASS_NAMES
from navsim_gmf.navsim_api import SemanticMapLayer, make_point
from navsim_gmf.geometry import NAVSIM_GEOMETRY, NAVSIM_RESOLUTION_M, POSE_DIMS, BEVGeometry, fill_unset
from navsim_gmf.common.validation import reject_non_finite, require_at_least, require_less, require_positive

# Box layout of NAVSIM Annotations.boxes (BoundingBoxIndex): x, y, z, length, width, height, heading.
BOX_SIZE = 7
BOX_X, BOX_Y, BOX_Z, BOX_LENGTH, BOX_WIDTH, BOX_HEIGHT, BOX_HEADING = range(BOX_SIZE)
# Agent target layout (TransFuser BoundingBox2DIndex): x, y, heading, length, width.
AGENT_STATE_COLUMNS = (BOX_X, BOX_Y, BOX_HEADING, BOX_LENGTH, BOX_WIDTH)
AGENT_STATE_SIZE = len(AGENT_STATE_COLUMNS)
# A BEV pixel size must divide the LiDAR extent into whole pixels, up to float rounding.
PIXEL_TOLERANCE = 1e-6

logger = logging.getLogger(__name__)


def finite_boxes(boxes: np.ndarray) -> np.ndarray:
    """(N,) bool: the boxes whose x, y, heading, length and width are all finite. A box with a NaN
    or inf in any of them is no target (it would become a NaN label or an arbitrary polygon)."""
    return np.isfinite(boxes[:, list(AGENT_STATE_COLUMNS)]).all(axis=1)


def _log_dropped_boxes(num_dropped: int, num_boxes: int, what: str) -> None:
    if num_dropped:
        logger.warning("targets: dropped %d of %d annotation boxes with non-finite x, y, heading, length or "
                       "width from the %s", num_dropped, num_boxes, what)
MASK_ON = 255
HALF = 0.5
QUARTER_TURN = np.pi / 2.0

# BEV class ids (TransFuser's bev_semantic_classes keys).
BEV_BACKGROUND = 0
BEV_ROAD = 1
BEV_WALKWAYS = 2
BEV_CENTERLINE = 3
BEV_STATIC_OBJECTS = 4
BEV_VEHICLES = 5
BEV_PEDESTRIANS = 6
NUM_BEV_CLASSES = len(BEV_CLASS_NAMES)


@dataclass
class TargetConfig:
    """Targets of the perception heads and the planner (defaults = NAVSIM v1.1 TransFuser).

    The geometry fields (``agent_*``, ``bev_height``, ``bev_width``, ``bev_radius``) are derived by
    ``GMFDriveConfig`` from the LiDAR grid (navsim_gmf.geometry); left unset (None) in a config
    built on its own, they take NAVSIM's +-32 m grid (:meth:`resolved`).
    """

    # Future poses in the trajectory target: 8 = 4 s at NAVSIM's 0.5 s (TransFuser's sampling).
    num_trajectory_poses: int = 8
    # Agent slots (TransFuser num_bounding_boxes = 30); fewer agents are zero-padded, label False.
    max_agents: int = 30
    # Square in which an agent's centre must lie (m, ego frame, bounds inclusive): TransFuser uses
    # its LiDAR range. Derived from the LiDAR grid.
    agent_x_min: Optional[float] = None
    agent_x_max: Optional[float] = None
    agent_y_min: Optional[float] = None
    agent_y_max: Optional[float] = None
    # Annotation names detected by the agent head: TransFuser keeps vehicles only.
    agent_names: Tuple[str, ...] = ("vehicle",)
    # BEV semantic grid: rows along x from the ego forward, columns along y centred on the ego, at
    # bev_pixel_size: the front half of the LiDAR square (derived: R / pixel rows, 2R / pixel columns;
    # 128 x 256 at 0.25 m for TransFuser's +-32 m).
    bev_height: Optional[int] = None
    bev_width: Optional[int] = None
    bev_pixel_size: float = NAVSIM_RESOLUTION_M
    # Map query radius (m) around the ego: TransFuser's bev_radius, the LiDAR half extent (derived).
    bev_radius: Optional[float] = None
    # Centerline width (pixels) in cv2.polylines (TransFuser: 2).
    centerline_thickness: int = 2
    # Map layers (SemanticMapLayer member names) and annotation names of each class.
    road_layers: Tuple[str, ...] = ("LANE", "INTERSECTION")
    walkway_layers: Tuple[str, ...] = ("WALKWAYS",)
    centerline_layers: Tuple[str, ...] = ("LANE", "LANE_CONNECTOR")
    static_object_names: Tuple[str, ...] = ("czone_sign", "barrier", "traffic_cone", "generic_object")
    vehicle_names: Tuple[str, ...] = ("vehicle",)
    pedestrian_names: Tuple[str, ...] = ("pedestrian",)

    def __post_init__(self) -> None:
        reject_non_finite(self)
        require_at_least(self, 1, "num_trajectory_poses", "max_agents", "centerline_thickness")
        require_at_least(self, 1, *(name for name in ("bev_height", "bev_width") if getattr(self, name) is not None))
        for lo_name, hi_name in (("agent_x_min", "agent_x_max"), ("agent_y_min", "agent_y_max")):
            if getattr(self, lo_name) is not None and getattr(self, hi_name) is not None:
                require_less(self, lo_name, hi_name)
        require_positive(self, "bev_pixel_size", *(["bev_radius"] if self.bev_radius is not None else []))
        known_layers = set(SemanticMapLayer.__members__)
        for name in ("road_layers", "walkway_layers", "centerline_layers"):
            unknown = [layer for layer in getattr(self, name) if layer not in known_layers]
            if unknown:
                raise ValueError(f"TargetConfig.{name} has unknown SemanticMapLayer names {unknown}")
        for name in ("agent_names", "static_object_names", "vehicle_names", "pedestrian_names"):
            value = getattr(self, name)
            if isinstance(value, str) or not all(isinstance(item, str) for item in value):
                raise ValueError(f"TargetConfig.{name} must be a tuple of str, got {value!r}")

    def geometry_fields(self, geometry: BEVGeometry) -> dict:
        """The geometry fields as ``geometry`` implies them (GMFDriveConfig derives them from it)."""
        radius = geometry.half_extent
        rows, columns = radius / self.bev_pixel_size, 2 * radius / self.bev_pixel_size
        if abs(rows - round(rows)) > PIXEL_TOLERANCE or abs(columns - round(columns)) > PIXEL_TOLERANCE:
            raise ValueError(f"TargetConfig.bev_pixel_size ({self.bev_pixel_size} m) must divide the LiDAR half "
                             f"extent ({radius} m) into whole pixels")
        return {"agent_x_min": geometry.x_min, "agent_x_max": geometry.x_max, "agent_y_min": geometry.y_min,
                "agent_y_max": geometry.y_max, "bev_height": int(round(rows)), "bev_width": int(round(columns)),
                "bev_radius": radius}

    def resolved(self) -> "TargetConfig":
        """This config with every unset geometry field at NAVSIM's grid."""
        return fill_unset(self, self.geometry_fields(NAVSIM_GEOMETRY))

    @property
    def bev_shape(self) -> Tuple[int, int]:
        """(H, W) of the BEV semantic target."""
        resolved = self.resolved()
        return (int(resolved.bev_height), int(resolved.bev_width))


def _boxes_array(boxes: Any, names: Sequence[str]) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, BOX_SIZE)
    if boxes.ndim != 2 or boxes.shape[1] != BOX_SIZE:
        raise ValueError(f"boxes must be (N, 7) [x, y, z, l, w, h, heading], got shape {boxes.shape}")
    if len(names) != boxes.shape[0]:
        raise ValueError(f"got {boxes.shape[0]} boxes but {len(names)} names")
    return boxes


def relative_poses(origin: Any, poses: Any) -> np.ndarray:
    """Global SE(2) poses ``(N, 3)`` in the frame of ``origin`` (3,), heading wrapped to [-pi, pi].

    The same transform as NAVSIM's ``Scene.get_future_trajectory`` (float64).
    """
    origin = np.asarray(origin, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    if origin.shape != (POSE_DIMS,) or poses.ndim != 2 or poses.shape[1] != POSE_DIMS:
        raise ValueError(
            f"relative_poses: origin must be (3,) and poses (N, 3); got {origin.shape}, {poses.shape}"
        )
    cos_h, sin_h = np.cos(origin[2]), np.sin(origin[2])
    delta = poses - origin[None, :]
    local = np.empty_like(delta)
    local[:, 0] = cos_h * delta[:, 0] + sin_h * delta[:, 1]
    local[:, 1] = -sin_h * delta[:, 0] + cos_h * delta[:, 1]
    local[:, 2] = np.arctan2(np.sin(delta[:, 2]), np.cos(delta[:, 2]))
    return local


def trajectory_target(future_poses: Any, config: Optional[TargetConfig] = None) -> np.ndarray:
    """The planner's target: ``(num_trajectory_poses, 3)`` float32 x, y, heading (ego frame).

    :raises ValueError: for a wrong shape or non-finite poses.
    """
    config = (config or TargetConfig()).resolved()
    poses = np.asarray(future_poses, dtype=np.float64)
    expected = (int(config.num_trajectory_poses), POSE_DIMS)
    if poses.shape != expected:
        raise ValueError(f"trajectory_target: future_poses must be {expected}, got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("trajectory_target: future_poses has non-finite values")
    return poses.astype(np.float32)


def agent_targets(
    boxes: Any, names: Sequence[str], config: Optional[TargetConfig] = None
) -> Tuple[np.ndarray, np.ndarray]:
    """Nearest ``max_agents`` agents of ``config.agent_names`` inside the agent square.

    :param boxes: (N, 7) [x, y, z, length, width, height, heading] in the ego frame.
    :param names: N annotation names ("vehicle", "pedestrian", ...).
    :return: agent_states (max_agents, 5) float32 [x, y, heading, length, width], nearest first
        by centre distance to the ego (ties keep annotation order), rows past the last agent 0;
        agent_labels (max_agents,) bool.
    """
    config = (config or TargetConfig()).resolved()
    boxes = _boxes_array(boxes, names)
    states = np.zeros((int(config.max_agents), AGENT_STATE_SIZE), dtype=np.float32)
    labels = np.zeros(int(config.max_agents), dtype=bool)
    finite = finite_boxes(boxes)
    _log_dropped_boxes(int(np.count_nonzero(~finite)), len(boxes), "agent targets")
    keep = [
        index
        for index, name in enumerate(names)
        if name in config.agent_names
        and finite[index]
        and config.agent_x_min <= boxes[index, BOX_X] <= config.agent_x_max
        and config.agent_y_min <= boxes[index, BOX_Y] <= config.agent_y_max
    ]
    if not keep:
        return states, labels
    # float32 before ranking, as TransFuser ranks its float32 state array.
    candidates = boxes[keep][:, AGENT_STATE_COLUMNS].astype(np.float32)
    distances = np.linalg.norm(candidates[:, :2], axis=-1)
    order = np.argsort(distances, kind="stable")[: int(config.max_agents)]
    states[: len(order)] = candidates[order]
    labels[: len(order)] = True
    return states, labels


def _to_pixels(coords: np.ndarray, config: TargetConfig) -> np.ndarray:
    """Ego-frame metres (K, 2) -> OpenCV points (K, 1, 2) int32 (x -> image column, y -> row)."""
    offset = np.array([[0.0, config.bev_width * HALF]])
    # Truncation toward zero (not floor) is TransFuser's astype(np.int32); kept for exactness.
    return (coords[:, :2] / config.bev_pixel_size + offset).astype(np.int32).reshape(-1, 1, 2)


def _canvas(config: TargetConfig) -> np.ndarray:
    # Image rows = y pixels, columns = x pixels: transposed into (x rows, y columns) at the end.
    return np.zeros((int(config.bev_width), int(config.bev_height)), dtype=np.uint8)


def _canvas_to_mask(canvas: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(canvas.T) > 0


def _to_ego_frame(geometry: Any, ego_pose: np.ndarray) -> Any:
    cos_h, sin_h = np.cos(ego_pose[2]), np.sin(ego_pose[2])
    translated = affinity.affine_transform(geometry, [1, 0, 0, 1, -ego_pose[0], -ego_pose[1]])
    return affinity.affine_transform(translated, [cos_h, sin_h, -sin_h, cos_h, 0, 0])


def _layer_members(layer_names: Sequence[str]) -> List[Any]:
    return [SemanticMapLayer[name] for name in layer_names]


def _layer_name(layer: Any) -> str:
    return layer if isinstance(layer, str) else getattr(layer, "name", str(layer))


def _objects_of_layer(result: Dict[Any, List[Any]], layer: Any) -> List[Any]:
    """The objects of one layer in a map query result, matching keys by member name."""
    if layer in result:
        return list(result[layer])
    wanted = _layer_name(layer)
    for key, objects in result.items():
        if _layer_name(key) == wanted:
            return list(objects)
    raise ValueError(f"map_api.get_proximal_map_objects returned no entry for layer {wanted}")


def _query(map_api: Any, ego_pose: np.ndarray, layer_names: Sequence[str], config: TargetConfig) -> List[Any]:
    layers = _layer_members(layer_names)
    result = map_api.get_proximal_map_objects(
        point=make_point(ego_pose[0], ego_pose[1]), radius=config.bev_radius, layers=layers
    )
    objects: List[Any] = []
    for layer in layers:
        objects.extend(_objects_of_layer(result, layer))
    return objects


def _polygon_mask(map_api: Any, ego_pose: np.ndarray, layer_names: Sequence[str], config: TargetConfig) -> np.ndarray:
    canvas = _canvas(config)
    for map_object in _query(map_api, ego_pose, layer_names, config):
        polygon = _to_ego_frame(map_object.polygon, ego_pose)
        # Exterior only (holes are not cut out), as TransFuser.
        exterior = np.asarray(polygon.exterior.coords, dtype=np.float64)
        cv2.fillPoly(canvas, [_to_pixels(exterior, config)], color=MASK_ON)
    return _canvas_to_mask(canvas)


def _linestring_mask(map_api: Any, ego_pose: np.ndarray, layer_names: Sequence[str], config: TargetConfig) -> np.ndarray:
    canvas = _canvas(config)
    for map_object in _query(map_api, ego_pose, layer_names, config):
        line = _to_ego_frame(map_object.baseline_path.linestring, ego_pose)
        points = np.asarray(line.coords, dtype=np.float64)
        cv2.polylines(
            canvas,
            [_to_pixels(points, config)],
            isClosed=False,
            color=MASK_ON,
            thickness=int(config.centerline_thickness),
        )
    return _canvas_to_mask(canvas)


def box_corners(box: np.ndarray, trig_dtype: Any = np.float64) -> np.ndarray:
    """(5, 2) corners front-left, rear-left, rear-right, front-right, front-left of one box.

    Written with the arithmetic nuplan's OrientedBox performs under NAVSIM's numpy 1.x, so the
    truncated pixel corners are bit-identical to TransFuser's: the lateral offset goes along
    heading + pi/2 (evaluated in float64), while cos/sin of the heading itself are evaluated in the
    annotation's dtype (``trig_dtype``: float32 for NAVSIM's float32 boxes), everything else in
    float64. Python floats keep this independent of the installed numpy's promotion rules.
    """
    x, y, heading = float(box[BOX_X]), float(box[BOX_Y]), float(box[BOX_HEADING])
    half_length, half_width = float(box[BOX_LENGTH]) / 2.0, float(box[BOX_WIDTH]) / 2.0
    heading_in_dtype = np.asarray(heading, dtype=trig_dtype)
    cos_h, sin_h = float(np.cos(heading_in_dtype)), float(np.sin(heading_in_dtype))
    cos_lateral, sin_lateral = math.cos(heading + QUARTER_TURN), math.sin(heading + QUARTER_TURN)
    corners = []
    for lon, lat in (
        (half_length, half_width),
        (-half_length, half_width),
        (-half_length, -half_width),
        (half_length, -half_width),
    ):
        corners.append((x + (lat * cos_lateral + lon * cos_h), y + (lat * sin_lateral + lon * sin_h)))
    corners.append(corners[0])
    return np.asarray(corners, dtype=np.float64)


def _trig_dtype(boxes: Any) -> Any:
    dtype = np.asarray(boxes).dtype
    return dtype if np.issubdtype(dtype, np.floating) else np.float64


def _box_mask(
    boxes: np.ndarray, names: Sequence[str], wanted: Sequence[str], trig_dtype: Any, config: TargetConfig
) -> np.ndarray:
    canvas = _canvas(config)
    finite = finite_boxes(boxes) if len(boxes) else np.zeros(0, bool)
    for box, name, usable in zip(boxes, names, finite):
        if name in wanted and usable:
            cv2.fillPoly(canvas, [_to_pixels(box_corners(box, trig_dtype), config)], color=MASK_ON)
    return _canvas_to_mask(canvas)


def bev_semantic_target(
    map_api: Any,
    ego_pose_global: Any,
    boxes: Any,
    names: Sequence[str],
    config: Optional[TargetConfig] = None,
) -> np.ndarray:
    """TransFuser's BEV semantic map ``(bev_height, bev_width)`` int64 (see the module docstring).

    :param map_api: duck-typed map API (``get_proximal_map_objects``), global frame.
    :param ego_pose_global: (3,) ego x, y, heading in the map (global) frame.
    :param boxes: (N, 7) annotation boxes in the *ego* frame.
    :param names: N annotation names.
    :raises ValueError: for a missing map API, a bad pose or boxes, or a layer missing from a query.
    """
    config = (config or TargetConfig()).resolved()
    if map_api is None:
        raise ValueError("bev_semantic_target: map_api is None (the scene has no map)")
    ego_pose = np.asarray(ego_pose_global, dtype=np.float64)
    if ego_pose.shape != (POSE_DIMS,) or not np.all(np.isfinite(ego_pose)):
        raise ValueError(f"bev_semantic_target: ego_pose_global must be finite (3,), got {ego_pose}")
    trig_dtype = _trig_dtype(boxes)
    boxes = _boxes_array(boxes, names)
    semantic = np.zeros(config.bev_shape, dtype=np.int64)
    # Drawn in class order: a later class overwrites an earlier one where they overlap.
    masks = (
        (BEV_ROAD, lambda: _polygon_mask(map_api, ego_pose, config.road_layers, config)),
        (BEV_WALKWAYS, lambda: _polygon_mask(map_api, ego_pose, config.walkway_layers, config)),
        (BEV_CENTERLINE, lambda: _linestring_mask(map_api, ego_pose, config.centerline_layers, config)),
        (BEV_STATIC_OBJECTS, lambda: _box_mask(boxes, names, config.static_object_names, trig_dtype, config)),
        (BEV_VEHICLES, lambda: _box_mask(boxes, names, config.vehicle_names, trig_dtype, config)),
        (BEV_PEDESTRIANS, lambda: _box_mask(boxes, names, config.pedestrian_names, trig_dtype, config)),
    )
    for label, make_mask in masks:
        semantic[make_mask()] = label
    return semantic


def bev_pixel_to_ego(row: float, column: float, config: Optional[TargetConfig] = None) -> Tuple[float, float]:
    """Ego-frame (x, y) in metres of the lower corner of BEV target cell (row, column)."""
    config = (config or TargetConfig()).resolved()
    return (
        float(row) * config.bev_pixel_size,
        (float(column) - config.bev_width * HALF) * config.bev_pixel_size,
    )


__all__ = [
    "TargetConfig",
    "trajectory_target",
    "agent_targets",
    "bev_semantic_target",
    "relative_poses",
    "box_corners",
    "bev_pixel_to_ego",
    "BEV_CLASS_NAMES",
    "NUM_BEV_CLASSES",
]
