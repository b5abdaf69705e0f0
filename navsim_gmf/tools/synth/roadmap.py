"""Road network of the synthetic world: a grid of 4-way intersections joined by gently curved roads.

All geometry is in a *local* metric frame (x east, y north, metres); `RoadMap.origin` shifts it into the
UTM-like global frame of one of NAVSIM's map locations. The element kinds mirror nuPlan's map layers
(lanes, lane groups, lane connectors, lane-group connectors, intersections, ...) and every element gets
a fid that is unique across all layers, as in nuPlan (NAVSIM mixes ids of several layers in one
namespace).

Conventions: right-hand traffic, 2 lanes per direction, lane index 0 = leftmost (next to the centre
line). With an intersection box of 36 m and 3.5 m lanes the right turn from the outer lane has a radius
of 18 - 1.5 * 3.5 = 12.75 m and the left turn from the inner lane 18 + 0.5 * 3.5 = 19.75 m.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np
from shapely.geometry import LineString, Polygon
from shapely.ops import unary_union

from navsim_gmf.common.validation import reject_non_finite

LANES_PER_DIRECTION = 2  # the connector rules (left from lane 0, right from the outer lane) assume 2
INNER_LANE = 0
OUTER_LANE = LANES_PER_DIRECTION - 1
ARC_SAMPLES_PER_RAD = 16  # baseline samples per radian of turn: < 0.05 m chord error at r = 20 m
STOP_POLYGON_DEPTH_M = 2.0  # along-lane depth of a stop polygon, as nuPlan's stop lines
STOP_SIGN_TYPE = 1  # nuPlan StopLineType.STOP_SIGN
BOUNDARY_TYPE_DASHED = 1  # boundary_type_fid, for information and rendering only (NAVSIM never reads it)
BOUNDARY_TYPE_CENTRE = 2  # solid centre line between the two directions
BOUNDARY_TYPE_EDGE = 3  # solid road edge next to the shoulder
TURNAROUND_LENGTH_M = 12.0  # generic drivable area at each dead end of a stub road
CARPARK_SIZE_M = (30.0, 20.0)
TURN_STRAIGHT, TURN_LEFT, TURN_RIGHT = "straight", "left", "right"

# Approximate UTM positions of NAVSIM's four map locations (EPSG codes of their UTM zones).
MAP_LOCATION_ORIGINS: Dict[str, Tuple[float, float]] = {
    "us-nv-las-vegas-strip": (664_300.0, 3_997_400.0),
    "us-ma-boston": (330_000.0, 4_690_000.0),
    "us-pa-pittsburgh-hazelwood": (587_500.0, 4_474_000.0),
    "sg-one-north": (365_400.0, 143_500.0),
}
MAP_LOCATION_EPSG: Dict[str, int] = {
    "us-nv-las-vegas-strip": 32611,
    "us-ma-boston": 32619,
    "us-pa-pittsburgh-hazelwood": 32617,
    "sg-one-north": 32648,
}


@dataclass
class MapConfig:
    """Geometry of the road grid."""

    grid_size: Tuple[int, int] = (3, 3)  # intersections along x and y; 3x3 leaves loops for long routes
    block_length_m: float = 120.0  # distance between neighbouring intersection centres (city block)
    lane_width_m: float = 3.5  # US urban lane width
    intersection_size_m: float = 36.0  # square box; 36 m gives the 12.75 m right-turn radius PDM tracks
    shoulder_m: float = 0.5  # paved margin in the lane group so logged turns stay in the drivable area
    sidewalk_width_m: float = 3.0  # walkway strip outside the shoulder
    crosswalk_width_m: float = 3.0  # crosswalk depth at each intersection arm (inside the box)
    stub_length_m: float = 80.0  # dead-end roads leaving the grid, so every intersection has 4 arms
    max_curve_amplitude_m: float = 4.0  # lateral bulge of a road between intersections ("curves")
    speed_limit_mps: float = 13.4  # 30 mph
    sample_spacing_m: float = 1.0  # spacing of baseline / boundary samples
    map_seed: int = 0  # seeds the curve amplitudes (the map is shared by all logs of a split)

    def __post_init__(self) -> None:
        reject_non_finite(self)
        if len(self.grid_size) != 2 or min(self.grid_size) < 1:
            raise ValueError(f"grid_size must be two positive ints, got {self.grid_size}")
        for name in ("block_length_m", "lane_width_m", "intersection_size_m", "sidewalk_width_m",
                     "crosswalk_width_m", "stub_length_m", "speed_limit_mps", "sample_spacing_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.shoulder_m < 0 or self.max_curve_amplitude_m < 0:
            raise ValueError("shoulder_m and max_curve_amplitude_m must be >= 0")
        if self.intersection_size_m / 2 <= LANES_PER_DIRECTION * self.lane_width_m + self.shoulder_m:
            raise ValueError("intersection_size_m must exceed the road width (2 x lanes x lane_width_m + shoulders)")
        if self.block_length_m <= self.intersection_size_m + 2 * STOP_POLYGON_DEPTH_M:
            raise ValueError("block_length_m must exceed intersection_size_m")
        if self.crosswalk_width_m >= self.intersection_size_m / 2:
            raise ValueError("crosswalk_width_m must be smaller than half the intersection_size_m")

    @property
    def half_box_m(self) -> float:
        return self.intersection_size_m / 2

    @property
    def road_half_width_m(self) -> float:
        """Centre line to the outer edge of the shoulder."""
        return LANES_PER_DIRECTION * self.lane_width_m + self.shoulder_m


@dataclass
class Lane:
    fid: int
    lane_group_fid: int
    lane_index: int
    baseline: np.ndarray  # (N, 2) local, in driving direction
    left_boundary_fid: int
    right_boundary_fid: int
    polygon: Polygon
    start_node: int
    end_node: Optional[int]  # None at a dead end
    direction: Tuple[int, int]  # axis direction of travel at the lane end (unit grid vector)


@dataclass
class Connector:
    fid: int
    exit_lane_fid: int  # predecessor lane (nuPlan naming)
    entry_lane_fid: int  # successor lane
    lane_group_connector_fid: int
    baseline: np.ndarray
    left_boundary_fid: int
    right_boundary_fid: int
    polygon: Polygon
    turn: str
    intersection_fid: int


@dataclass
class LaneGroup:
    fid: int
    lane_fids: List[int]
    polygon: Polygon
    road_segment_fid: int


@dataclass
class LaneGroupConnector:
    fid: int
    from_lane_group_fid: int
    to_lane_group_fid: int
    intersection_fid: int
    polygon: Polygon


@dataclass
class RoadMap:
    """All map elements; polygons and lines in the local frame."""

    config: MapConfig
    nodes: Dict[int, np.ndarray] = field(default_factory=dict)  # node id -> centre (2,)
    intersection_fids: Dict[int, int] = field(default_factory=dict)  # node id -> intersection fid
    intersections: Dict[int, Polygon] = field(default_factory=dict)  # fid -> polygon
    lanes: Dict[int, Lane] = field(default_factory=dict)
    connectors: Dict[int, Connector] = field(default_factory=dict)
    lane_groups: Dict[int, LaneGroup] = field(default_factory=dict)
    lane_group_connectors: Dict[int, LaneGroupConnector] = field(default_factory=dict)
    boundaries: Dict[int, Tuple[LineString, int]] = field(default_factory=dict)  # fid -> (line, type)
    walkways: Dict[int, Polygon] = field(default_factory=dict)
    crosswalks: Dict[int, Polygon] = field(default_factory=dict)
    stop_polygons: Dict[int, Tuple[Polygon, int]] = field(default_factory=dict)  # fid -> (poly, lane fid)
    road_segments: Dict[int, Polygon] = field(default_factory=dict)
    generic_drivable_areas: Dict[int, Polygon] = field(default_factory=dict)
    carpark_areas: Dict[int, Polygon] = field(default_factory=dict)
    _next_fid: int = 1000

    def new_fid(self) -> int:
        self._next_fid += 1
        return self._next_fid

    def outgoing_connectors(self, lane_fid: int) -> List[Connector]:
        return [c for c in self.connectors.values() if c.exit_lane_fid == lane_fid]

    def element_baseline(self, fid: int) -> np.ndarray:
        return self.lanes[fid].baseline if fid in self.lanes else self.connectors[fid].baseline

    def roadblock_of(self, fid: int) -> int:
        """Lane group of a lane, or lane-group connector of a lane connector."""
        if fid in self.lanes:
            return self.lanes[fid].lane_group_fid
        return self.connectors[fid].lane_group_connector_fid


def _rot90(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]], dtype=np.float64)


def polyline_normals(points: np.ndarray) -> np.ndarray:
    """Left unit normals of a polyline from central differences, (N, 2)."""
    tangent = np.gradient(points, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def offset_polyline(points: np.ndarray, offset: float, normals: Optional[np.ndarray] = None) -> np.ndarray:
    """Parallel curve at `offset` to the left (negative = right) of the driving direction."""
    return points + offset * (polyline_normals(points) if normals is None else normals)


def _strip_polygon(left: np.ndarray, right: np.ndarray) -> Polygon:
    return Polygon(np.concatenate([left, right[::-1]], axis=0)).buffer(0)


def arc_points(centre: np.ndarray, radius: float, start_angle: float, sweep: float) -> np.ndarray:
    num = max(int(np.ceil(abs(sweep) * ARC_SAMPLES_PER_RAD)), 2) + 1
    angles = start_angle + np.linspace(0.0, sweep, num)
    return centre + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def _angle(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


AXES = [np.array(a, dtype=np.float64) for a in ((1, 0), (0, 1), (-1, 0), (0, -1))]


def build_road_map(config: MapConfig) -> RoadMap:
    """Builds the grid: nodes, curved road segments with two lane groups each, intersections, connectors."""
    rng = np.random.default_rng(config.map_seed)
    road_map = RoadMap(config=config)
    nx, ny = config.grid_size
    node_ids: Dict[Tuple[int, int], int] = {}
    for i in range(nx):
        for j in range(ny):
            node_id = len(node_ids)
            node_ids[(i, j)] = node_id
            centre = np.array([i * config.block_length_m, j * config.block_length_m])
            road_map.nodes[node_id] = centre
            fid = road_map.new_fid()
            road_map.intersection_fids[node_id] = fid
            h = config.half_box_m
            road_map.intersections[fid] = Polygon(
                [(centre[0] - h, centre[1] - h), (centre[0] + h, centre[1] - h),
                 (centre[0] + h, centre[1] + h), (centre[0] - h, centre[1] + h)])

    # arms[node][axis index] -> (incoming lane fids by index, outgoing lane fids by index, lane group fids)
    incoming: Dict[Tuple[int, int], Tuple[List[int], int]] = {}  # (node, axis of travel) -> lanes, lane group
    outgoing: Dict[Tuple[int, int], Tuple[List[int], int]] = {}
    segments: List[Tuple[int, Optional[int], int]] = []  # (start node, end node or None, axis index)
    for (i, j), node_id in node_ids.items():
        for axis_index, axis in enumerate(AXES):
            ni, nj = i + int(axis[0]), j + int(axis[1])
            if (ni, nj) in node_ids:
                if axis_index < 2:  # each interior road once, from the lower node
                    segments.append((node_id, node_ids[(ni, nj)], axis_index))
            else:
                segments.append((node_id, None, axis_index))

    for start_node, end_node, axis_index in segments:
        axis = AXES[axis_index]
        start = road_map.nodes[start_node] + config.half_box_m * axis
        if end_node is None:
            length = config.stub_length_m
        else:
            length = config.block_length_m - config.intersection_size_m
        num = max(int(np.ceil(length / config.sample_spacing_m)), 2) + 1
        s = np.linspace(0.0, length, num)
        amplitude = 0.0 if end_node is None else rng.uniform(-1.0, 1.0) * config.max_curve_amplitude_m
        # sin^2 bulge: zero offset and zero slope at both ends, so lanes meet the boxes straight
        bulge = amplitude * np.sin(np.pi * s / length) ** 2
        centre_line = start + s[:, None] * axis + bulge[:, None] * _rot90(axis)
        # analytic tangent, so the lanes end exactly straight at the boxes (numeric ends are one-sided)
        slope = amplitude * np.pi / length * np.sin(2 * np.pi * s / length)
        tangent = axis[None, :] + slope[:, None] * _rot90(axis)[None, :]
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        left_normals = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        segment_fid = road_map.new_fid()
        group_polygons = []
        for line, normals, from_node, to_node, travel_axis in (
            (centre_line, left_normals, start_node, end_node, axis_index),
            (centre_line[::-1].copy(), -left_normals[::-1], end_node, start_node, (axis_index + 2) % 4),
        ):
            group_fid = road_map.new_fid()
            w = config.lane_width_m
            boundary_lines = [offset_polyline(line, -k * w, normals) for k in range(LANES_PER_DIRECTION + 1)]
            boundary_fids = []
            for k, bl in enumerate(boundary_lines):
                bfid = road_map.new_fid()
                kind = BOUNDARY_TYPE_CENTRE if k == 0 else (
                    BOUNDARY_TYPE_EDGE if k == LANES_PER_DIRECTION else BOUNDARY_TYPE_DASHED)
                road_map.boundaries[bfid] = (LineString(bl), kind)
                boundary_fids.append(bfid)
            lane_fids = []
            for k in range(LANES_PER_DIRECTION):
                lane_fid = road_map.new_fid()
                road_map.lanes[lane_fid] = Lane(
                    fid=lane_fid, lane_group_fid=group_fid, lane_index=k,
                    baseline=offset_polyline(line, -(k + 0.5) * w, normals),
                    left_boundary_fid=boundary_fids[k], right_boundary_fid=boundary_fids[k + 1],
                    polygon=_strip_polygon(boundary_lines[k], boundary_lines[k + 1]),
                    start_node=from_node if from_node is not None else -1,
                    end_node=to_node, direction=tuple(int(a) for a in AXES[travel_axis]))
                lane_fids.append(lane_fid)
            outer_edge = offset_polyline(line, -config.road_half_width_m, normals)
            group_polygon = _strip_polygon(line, outer_edge)
            group_polygons.append(group_polygon)
            road_map.lane_groups[group_fid] = LaneGroup(group_fid, lane_fids, group_polygon, segment_fid)
            walk_outer = offset_polyline(line, -(config.road_half_width_m + config.sidewalk_width_m), normals)
            road_map.walkways[road_map.new_fid()] = _strip_polygon(outer_edge, walk_outer)
            if to_node is not None:
                incoming[(to_node, travel_axis)] = (lane_fids, group_fid)
                for lane_fid in lane_fids:  # stop polygon at the lane end, inside the lane
                    lane = road_map.lanes[lane_fid]
                    end = lane.baseline[-1]
                    tangent = AXES[travel_axis]
                    half = w / 2
                    normal = _rot90(tangent)
                    corners = [end + half * normal, end - half * normal,
                               end - half * normal - STOP_POLYGON_DEPTH_M * tangent,
                               end + half * normal - STOP_POLYGON_DEPTH_M * tangent]
                    road_map.stop_polygons[road_map.new_fid()] = (Polygon(corners), lane_fid)
            if from_node is not None:
                outgoing[(from_node, travel_axis)] = (lane_fids, group_fid)
            else:  # dead end: a turnaround area beyond the stub end
                end = line[0]
                back = -AXES[travel_axis]
                normal = _rot90(AXES[travel_axis])
                hw = config.road_half_width_m
                corners = [end + hw * normal, end - hw * normal,
                           end - hw * normal + TURNAROUND_LENGTH_M * back,
                           end + hw * normal + TURNAROUND_LENGTH_M * back]
                road_map.generic_drivable_areas[road_map.new_fid()] = Polygon(corners)
        road_map.road_segments[segment_fid] = unary_union(group_polygons)

    _build_connectors(road_map, incoming, outgoing)
    _build_crosswalks(road_map)
    if nx >= 2 and ny >= 2:  # a car park in the first block interior
        centre = np.array([0.5, 0.5]) * config.block_length_m
        half = np.array(CARPARK_SIZE_M) / 2
        road_map.carpark_areas[road_map.new_fid()] = Polygon(
            [centre + half * np.array(c) for c in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    else:  # keep the layer non-empty: a small car park beyond the first stub
        road_map.carpark_areas[road_map.new_fid()] = Polygon(
            [(-200.0, -200.0), (-170.0, -200.0), (-170.0, -180.0), (-200.0, -180.0)])
    return road_map


def _connector_baseline(config: MapConfig, centre: np.ndarray, u: np.ndarray, turn: str, lane_index: int):
    h, w = config.half_box_m, config.lane_width_m
    n = _rot90(u)
    start = centre - h * u - (lane_index + 0.5) * w * n
    if turn == TURN_STRAIGHT:
        end = centre + h * u - (lane_index + 0.5) * w * n
        num = max(int(np.ceil(2 * h / config.sample_spacing_m)), 2) + 1
        return np.linspace(start, end, num), u
    if turn == TURN_LEFT:
        arc_centre = centre - h * u + h * n
        radius = h + (lane_index + 0.5) * w
        return arc_points(arc_centre, radius, _angle(-n), np.pi / 2), n
    arc_centre = centre - h * u - h * n
    radius = h - (lane_index + 0.5) * w
    return arc_points(arc_centre, radius, _angle(n), -np.pi / 2), -n


def _build_connectors(road_map: RoadMap, incoming, outgoing) -> None:
    config = road_map.config
    w = config.lane_width_m
    turns = [(TURN_STRAIGHT, k, k) for k in range(LANES_PER_DIRECTION)]
    turns += [(TURN_LEFT, INNER_LANE, INNER_LANE), (TURN_RIGHT, OUTER_LANE, OUTER_LANE)]
    for (node, axis_index), (in_lanes, in_group) in incoming.items():
        u = AXES[axis_index]
        centre = road_map.nodes[node]
        group_connectors: Dict[int, Tuple[int, List[Polygon]]] = {}
        for turn, from_k, to_k in turns:
            baseline, exit_dir = _connector_baseline(config, centre, u, turn, from_k)
            exit_axis = int(np.argmax([a @ exit_dir for a in AXES]))
            if (node, exit_axis) not in outgoing:
                continue
            out_lanes, out_group = outgoing[(node, exit_axis)]
            if out_group not in group_connectors:
                group_connectors[out_group] = (road_map.new_fid(), [])
            lgc_fid, polys = group_connectors[out_group]
            left, right = offset_polyline(baseline, w / 2), offset_polyline(baseline, -w / 2)
            left_fid, right_fid = road_map.new_fid(), road_map.new_fid()
            road_map.boundaries[left_fid] = (LineString(left), BOUNDARY_TYPE_DASHED)
            road_map.boundaries[right_fid] = (LineString(right), BOUNDARY_TYPE_DASHED)
            polygon = _strip_polygon(left, right)
            polys.append(polygon)
            fid = road_map.new_fid()
            road_map.connectors[fid] = Connector(
                fid=fid, exit_lane_fid=in_lanes[from_k], entry_lane_fid=out_lanes[to_k],
                lane_group_connector_fid=lgc_fid, baseline=baseline, left_boundary_fid=left_fid,
                right_boundary_fid=right_fid, polygon=polygon, turn=turn,
                intersection_fid=road_map.intersection_fids[node])
        for out_group, (lgc_fid, polys) in group_connectors.items():
            road_map.lane_group_connectors[lgc_fid] = LaneGroupConnector(
                lgc_fid, in_group, out_group, road_map.intersection_fids[node], unary_union(polys))


def _build_crosswalks(road_map: RoadMap) -> None:
    config = road_map.config
    h, cw, hw = config.half_box_m, config.crosswalk_width_m, config.road_half_width_m
    for centre in road_map.nodes.values():
        for u in AXES:
            n = _rot90(u)
            corners = [centre + (h - cw) * u + hw * n, centre + h * u + hw * n,
                       centre + h * u - hw * n, centre + (h - cw) * u - hw * n]
            road_map.crosswalks[road_map.new_fid()] = Polygon(corners)
