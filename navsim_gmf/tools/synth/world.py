"""Procedural driving world: ego route + expert (IDM on the route), traffic, pedestrians, static objects.

Everything is reproducible from one seed (`numpy.random.Generator`). The simulation runs at
`WorldConfig.sim_dt_s` and is sampled at 2 Hz (NAVSIM's frame rate). Poses are in the local map frame
(see `roadmap.py`); the writer shifts them into the global frame.

The expert follows its route path at a speed set by an IDM against the nearest object in its corridor
(lead vehicles, stopped cars, static obstacles, crossing pedestrians and vehicles, including their
position predicted `PREDICTION_HORIZON_S` ahead), and by a curve-speed limit, so its trajectory depends on
what its sensors see. The driving command is the next turn of the route within `command_lookahead_m`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from navsim_gmf.tools.synth.roadmap import (
    TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, MapConfig, RoadMap, build_road_map, offset_polyline,
)
from navsim_gmf.common.validation import reject_non_finite

NAVSIM_FRAME_INTERVAL_S = 0.5  # NAVSIM logs are at 2 Hz
PATH_RESAMPLE_M = 0.5  # route path resolution for interpolation and corridor projection
EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M = 5.176, 2.297, 1.777  # nuPlan's Chrysler Pacifica
EGO_REAR_AXLE_TO_CENTER_M = 1.461
VEHICLE_DIMS_RANGE = ((4.2, 5.2), (1.75, 2.1), (1.45, 1.9))  # length, width, height ranges (m)
PEDESTRIAN_DIMS = (0.6, 0.6, 1.75)
CONE_DIMS = (0.4, 0.4, 0.7)
BARRIER_DIMS = (2.0, 0.5, 1.0)
PREDICTION_HORIZON_S = 1.5  # the expert also yields to where an object will be this soon
CORRIDOR_MARGIN_M = 0.4  # lateral clearance added to half the ego width
FOLLOWER_HEADING_LIMIT_RAD = np.pi / 4  # traffic follows only objects heading roughly its way
MAX_ROUTE_SEARCH_STEPS = 5000
FORCED_TURN_START_BEFORE_M = 20.0  # forced-turn logs start this far before the intersection
COMMAND_ONE_HOT = {TURN_LEFT: [1, 0, 0, 0], TURN_STRAIGHT: [0, 1, 0, 0], TURN_RIGHT: [0, 0, 1, 0]}
EGO_START_MAX_LANE_FRACTION = 0.5  # random starts lie in the first half of the first lane
LEAD_GAP_RANGE_M = (15.0, 35.0)  # initial lead-vehicle distance ahead of the ego
LEAD_SPEED_RANGE_MPS = (3.0, 8.0)  # initial lead speed: slower than the ego's desired speed
LEAD_DESIRED_FRACTION = (0.35, 0.8)  # lead cruise speed as a fraction of the speed limit
BLOCKING_DISTANCE_RANGE_M = (30.0, 60.0)  # barrier in the ego lane: far enough to stop comfortably
TRAFFIC_SPAWN_MAX_S_M = 60.0  # traffic starts within this arc length of its route
TRAFFIC_CLEARANCE_M = 10.0  # minimum centre distance between spawned vehicles
TRAFFIC_SPEED_FRACTION = (0.5, 1.0)  # traffic desired speed as a fraction of the limit
EGO_DESIRED_FRACTION = (0.8, 1.0)  # expert desired speed as a fraction of the limit
PEDESTRIAN_SPEED_RANGE_MPS = (1.0, 1.6)
CONE_FRACTION = 0.6  # static objects: cones, otherwise barriers
STATIC_EDGE_INSET_M = 0.1  # static objects stand just inside the outer lane line, on the shoulder


@dataclass
class ExpertConfig:
    """IDM-like longitudinal control of the expert (and of traffic)."""

    max_accel_mps2: float = 1.5  # comfortable acceleration
    comfort_decel_mps2: float = 2.0  # IDM b
    max_decel_mps2: float = 6.0  # hard braking limit
    time_headway_s: float = 1.5
    min_gap_m: float = 3.0  # IDM s0, bumper to bumper
    max_lateral_accel_mps2: float = 2.0  # sets the speed in turns (about 5 m/s at r = 12.75 m)
    lookahead_m: float = 60.0  # corridor length searched for a leader
    command_lookahead_m: float = 40.0  # a turn this close ahead becomes the driving command

    def __post_init__(self) -> None:
        reject_non_finite(self)
        for name, value in vars(self).items():
            if value <= 0:
                raise ValueError(f"{name} must be > 0, got {value}")


@dataclass
class WorldConfig:
    """Population and timing of one log."""

    map: MapConfig = field(default_factory=MapConfig)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    num_vehicles: int = 14  # traffic vehicles besides the lead vehicle
    num_pedestrians: int = 10
    num_static_objects: int = 8  # cones and barriers on shoulders and sidewalks
    lead_vehicle_probability: float = 0.6  # a vehicle ahead in the ego lane
    lead_stops_probability: float = 0.3  # ... that brakes to a standstill during the log
    blocking_obstacle_probability: float = 0.15  # a barrier in the ego lane ahead: the expert stops
    crossing_pedestrian_fraction: float = 0.4  # pedestrians using crosswalks rather than sidewalks
    ego_speed_range_mps: Tuple[float, float] = (6.0, 12.0)  # initial speed
    sim_dt_s: float = 0.1  # integration step; frames are every 0.5 s

    def __post_init__(self) -> None:
        reject_non_finite(self)
        for name in ("num_vehicles", "num_pedestrians", "num_static_objects"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")
        for name in ("lead_vehicle_probability", "lead_stops_probability", "blocking_obstacle_probability",
                     "crossing_pedestrian_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1]")
        lo, hi = self.ego_speed_range_mps
        if not 0 <= lo <= hi:
            raise ValueError("ego_speed_range_mps must be (lo, hi) with 0 <= lo <= hi")
        if not 0 < self.sim_dt_s <= NAVSIM_FRAME_INTERVAL_S or abs(
                NAVSIM_FRAME_INTERVAL_S / self.sim_dt_s - round(NAVSIM_FRAME_INTERVAL_S / self.sim_dt_s)) > 1e-6:
            raise ValueError("sim_dt_s must divide 0.5 s")


class Path:
    """Arc-length parametrised polyline with headings and curvature (resampled)."""

    def __init__(self, points: np.ndarray, element_ids: Optional[List[Tuple[int, float]]] = None):
        seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-6])
        points = points[keep]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        num = max(int(np.ceil(s[-1] / PATH_RESAMPLE_M)), 1) + 1
        self.s = np.linspace(0.0, s[-1], num)
        self.xy = np.stack([np.interp(self.s, s, points[:, 0]), np.interp(self.s, s, points[:, 1])], 1)
        d = np.gradient(self.xy, axis=0)
        self.heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        ds = max(self.s[1] - self.s[0], 1e-6)
        self.curvature = np.gradient(self.heading) / ds
        self.length = float(self.s[-1])
        self.element_ids = element_ids or []  # (element fid, start arc length)

    def pose_at(self, s: float) -> Tuple[float, float, float]:
        s = float(np.clip(s, 0.0, self.length))
        return (float(np.interp(s, self.s, self.xy[:, 0])), float(np.interp(s, self.s, self.xy[:, 1])),
                float(np.interp(s, self.s, self.heading)))

    def curvature_at(self, s: float) -> float:
        return float(np.interp(s, self.s, self.curvature))

    def element_at(self, s: float) -> int:
        starts = [start for _, start in self.element_ids]
        index = int(np.searchsorted(starts, s, side="right")) - 1
        return self.element_ids[max(index, 0)][0]

    def project(self, xy: np.ndarray, s_from: float, s_to: float) -> Tuple[np.ndarray, np.ndarray]:
        """(arc length, signed lateral offset) of points relative to the window [s_from, s_to]."""
        lo = int(np.searchsorted(self.s, s_from))
        hi = max(int(np.searchsorted(self.s, s_to)), lo + 1)
        ref = self.xy[lo:hi]
        diff = xy[:, None, :] - ref[None]
        nearest = np.argmin((diff ** 2).sum(-1), axis=1)
        heading = self.heading[lo:hi][nearest]
        t = np.stack([np.cos(heading), np.sin(heading)], 1)
        rel = xy - ref[nearest]
        along = self.s[lo:hi][nearest] + (rel * t).sum(1)
        lateral = t[:, 0] * rel[:, 1] - t[:, 1] * rel[:, 0]
        return along, lateral


def route_path(road_map: RoadMap, element_fids: List[int]) -> Path:
    points, ids, total = [], [], 0.0
    for fid in element_fids:
        baseline = road_map.element_baseline(fid)
        if points:
            baseline = baseline[1:]
        ids.append((fid, total))
        if points:
            total += float(np.linalg.norm(baseline[0] - points[-1][-1]))
        total += float(np.linalg.norm(np.diff(baseline, axis=0), axis=1).sum())
        points.append(baseline)
    return Path(np.concatenate(points, axis=0), ids)


def random_route(road_map: RoadMap, rng: np.random.Generator, start_lane: int, min_length_m: float,
                 allowed_turns: Tuple[str, ...] = (TURN_LEFT, TURN_STRAIGHT, TURN_RIGHT)) -> List[int]:
    """Randomised depth-first search for a lane/connector chain at least `min_length_m` long."""
    def length(fid: int) -> float:
        return float(np.linalg.norm(np.diff(road_map.element_baseline(fid), axis=0), axis=1).sum())

    stack: List[Tuple[List[int], float]] = [([start_lane], length(start_lane))]
    for _ in range(MAX_ROUTE_SEARCH_STEPS):
        if not stack:
            break
        chain, total = stack.pop()
        if total >= min_length_m:
            return chain
        options = [c for c in road_map.outgoing_connectors(chain[-1]) if c.turn in allowed_turns]
        order = rng.permutation(len(options))
        for index in order:
            c = options[int(index)]
            stack.append((chain + [c.fid, c.entry_lane_fid], total + length(c.fid) + length(c.entry_lane_fid)))
    raise ValueError(f"no route of {min_length_m:.0f} m from lane {start_lane}: enlarge MapConfig.grid_size")


@dataclass
class Actor:
    """A dynamic or static object; dynamic ones move along `path` at arc length `s`."""

    kind: str
    dims: Tuple[float, float, float]  # length, width, height
    track_token: str
    path: Optional[Path] = None
    s: float = 0.0
    speed: float = 0.0
    desired_speed: float = 0.0
    stop_time_s: Optional[float] = None  # lead vehicle brakes to a stop from this time on
    pose: Tuple[float, float, float] = (0.0, 0.0, 0.0)  # static pose
    reverse_at_end: bool = False  # pedestrians walk back and forth
    direction: float = 1.0
    accel: float = 0.0

    def current_pose(self) -> Tuple[float, float, float]:
        if self.path is None:
            return self.pose
        x, y, h = self.path.pose_at(self.s)
        return (x, y, h if self.direction > 0 else h + np.pi)

    def velocity_xy(self) -> np.ndarray:
        _, _, h = self.current_pose()
        return self.speed * np.array([np.cos(h), np.sin(h)])


@dataclass
class FrameState:
    """One 2 Hz sample of the world (local map frame)."""

    time_s: float
    ego_pose: np.ndarray  # (3,) x, y, heading of the rear axle
    ego_velocity: np.ndarray  # (2,) ego frame
    ego_acceleration: np.ndarray  # (2,) ego frame
    driving_command: np.ndarray  # (4,) one-hot [left, straight, right, unknown]
    roadblock_ids: List[int]  # route roadblocks from the current one on
    boxes: np.ndarray  # (N, 7) local map frame: x, y, z centre, length, width, height, heading
    velocities: np.ndarray  # (N, 3) local frame
    names: List[str]
    track_tokens: List[str]


@dataclass
class LogSimulation:
    road_map: RoadMap
    route: List[int]
    ego_path: Path
    frames: List[FrameState]
    actors: List[Actor]


def _hex_token(rng: np.random.Generator) -> str:
    return "".join(f"{int(b):02x}" for b in rng.integers(0, 256, size=8))


def _box_footprint_extent(dims: np.ndarray, rel_heading: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Half extents of boxes along and across a reference direction."""
    c, s = np.abs(np.cos(rel_heading)), np.abs(np.sin(rel_heading))
    along = 0.5 * (dims[:, 0] * c + dims[:, 1] * s)
    across = 0.5 * (dims[:, 0] * s + dims[:, 1] * c)
    return along, across


def _idm_accel(config: ExpertConfig, v: float, v_desired: float, gap: float, v_lead: float) -> float:
    v_desired = max(v_desired, 0.1)
    free = 1.0 - (v / v_desired) ** 4
    if not np.isfinite(gap):
        interaction = 0.0
    else:
        s_star = config.min_gap_m + v * config.time_headway_s + v * (v - v_lead) / (
            2.0 * np.sqrt(config.max_accel_mps2 * config.comfort_decel_mps2))
        interaction = (max(s_star, 0.0) / max(gap, 0.1)) ** 2
    accel = config.max_accel_mps2 * (free - interaction)
    return float(np.clip(accel, -config.max_decel_mps2, config.max_accel_mps2))


def _curve_speed(config: ExpertConfig, path: Path, s: float, cap: float) -> float:
    """Highest speed that can still brake comfortably to each curve speed ahead."""
    lo, hi = np.searchsorted(path.s, s), np.searchsorted(path.s, s + config.lookahead_m)
    kappa = np.abs(path.curvature[lo:hi + 1])
    if kappa.size == 0:
        return cap
    v_curve = np.sqrt(config.max_lateral_accel_mps2 / np.maximum(kappa, 1e-6))
    dist = np.maximum(path.s[lo:hi + 1] - s, 0.0)
    allowed = np.sqrt(v_curve ** 2 + 2.0 * config.comfort_decel_mps2 * dist)
    return float(min(cap, allowed.min()))


class WorldSimulator:
    """Builds and runs one log. `simulate(num_frames)` returns the 2 Hz frames."""

    def __init__(self, config: WorldConfig, road_map: Optional[RoadMap], rng: np.random.Generator):
        self.config = config
        self.road_map = road_map if road_map is not None else build_road_map(config.map)
        self.rng = rng

    def _duration_length(self, num_frames: int) -> float:
        duration = num_frames * NAVSIM_FRAME_INTERVAL_S
        return self.road_map.config.speed_limit_mps * duration + self.config.expert.lookahead_m * 2

    def _spawn_ego(self, num_frames: int, forced_turn: Optional[str]) -> Tuple[List[int], Path, float]:
        road_map = self.road_map
        lanes = [fid for fid, lane in road_map.lanes.items() if lane.end_node is not None and lane.start_node >= 0]
        for index in self.rng.permutation(len(lanes)):  # retry where a lane leads into a dead end
            start_lane = lanes[int(index)]
            lane_length = float(np.linalg.norm(np.diff(road_map.lanes[start_lane].baseline, axis=0), axis=1).sum())
            try:
                if forced_turn is None:
                    route = random_route(road_map, self.rng, start_lane, self._duration_length(num_frames))
                    s0 = float(self.rng.uniform(0.0, EGO_START_MAX_LANE_FRACTION * lane_length))
                else:  # the lane that allows the turn, close to the intersection
                    group = road_map.lane_groups[road_map.lanes[start_lane].lane_group_fid]
                    start_lane = group.lane_fids[0 if forced_turn == TURN_LEFT else -1]
                    first = [c for c in road_map.outgoing_connectors(start_lane) if c.turn == forced_turn][0]
                    rest = random_route(road_map, self.rng, first.entry_lane_fid, self._duration_length(num_frames))
                    route = [start_lane, first.fid] + rest
                    s0 = max(lane_length - FORCED_TURN_START_BEFORE_M, 0.0)
            except (ValueError, IndexError):  # dead end ahead, or no connector of the forced kind
                continue
            return route, route_path(road_map, route), s0
        raise ValueError("no ego route fits the map: enlarge MapConfig.grid_size")

    def _spawn_traffic(self, ego_path: Path, ego_s: float, num_frames: int) -> List[Actor]:
        rng, cfg, road_map = self.rng, self.config, self.road_map
        actors: List[Actor] = []
        occupied: List[np.ndarray] = [np.array(ego_path.pose_at(ego_s)[:2])]

        def vehicle_dims() -> Tuple[float, float, float]:
            return tuple(float(rng.uniform(lo, hi)) for lo, hi in VEHICLE_DIMS_RANGE)

        def free(xy: np.ndarray, clearance: float) -> bool:
            return all(np.linalg.norm(xy - o) > clearance for o in occupied)

        limit = road_map.config.speed_limit_mps
        if rng.random() < cfg.lead_vehicle_probability:
            s = ego_s + float(rng.uniform(*LEAD_GAP_RANGE_M))
            stop = float(rng.uniform(1.0, num_frames * NAVSIM_FRAME_INTERVAL_S)) \
                if rng.random() < cfg.lead_stops_probability else None
            actors.append(Actor("vehicle", vehicle_dims(), _hex_token(rng), path=ego_path, s=s,
                                speed=float(rng.uniform(*LEAD_SPEED_RANGE_MPS)),
                                desired_speed=float(rng.uniform(*LEAD_DESIRED_FRACTION) * limit),
                                stop_time_s=stop))
            occupied.append(np.array(ego_path.pose_at(s)[:2]))
        if rng.random() < cfg.blocking_obstacle_probability:
            s = ego_s + float(rng.uniform(*BLOCKING_DISTANCE_RANGE_M))
            x, y, h = ego_path.pose_at(s)
            actors.append(Actor("barrier", BARRIER_DIMS, _hex_token(rng),
                                pose=(x, y, h + np.pi / 2)))
            occupied.append(np.array([x, y]))
        lane_fids = list(road_map.lanes)
        spawned = 0
        for _ in range(cfg.num_vehicles * 4):  # rejection sampling of free spots
            if spawned >= cfg.num_vehicles:
                break
            lane = lane_fids[int(rng.integers(len(lane_fids)))]
            try:
                chain = random_route(road_map, rng, lane, self._duration_length(num_frames))
            except ValueError:
                chain = [lane]
            path = route_path(road_map, chain)
            s = float(rng.uniform(0.0, min(path.length, TRAFFIC_SPAWN_MAX_S_M)))
            xy = np.array(path.pose_at(s)[:2])
            if not free(xy, TRAFFIC_CLEARANCE_M):
                continue
            occupied.append(xy)
            speed = float(rng.uniform(*TRAFFIC_SPEED_FRACTION) * limit)
            actors.append(Actor("vehicle", vehicle_dims(), _hex_token(rng), path=path, s=s, speed=speed,
                                desired_speed=speed))
            spawned += 1
        walk_fids = list(road_map.walkways)
        cross_fids = list(road_map.crosswalks)
        for _ in range(cfg.num_pedestrians):
            if cross_fids and rng.random() < cfg.crossing_pedestrian_fraction:
                poly = road_map.crosswalks[cross_fids[int(rng.integers(len(cross_fids)))]]
                corners = np.asarray(poly.exterior.coords)[:4]
                # walk across the road: from the middle of one long edge to the opposite one
                a, b = 0.5 * (corners[0] + corners[1]), 0.5 * (corners[2] + corners[3])
                line = np.stack([a, b]) if rng.random() < 0.5 else np.stack([b, a])
            else:
                poly = road_map.walkways[walk_fids[int(rng.integers(len(walk_fids)))]]
                rect = poly.minimum_rotated_rectangle
                corners = np.asarray(rect.exterior.coords)[:4]
                edges = [np.linalg.norm(corners[(k + 1) % 4] - corners[k]) for k in range(2)]
                k = int(np.argmax(edges))
                mid_a = 0.5 * (corners[k] + corners[(k + 3) % 4])
                mid_b = 0.5 * (corners[(k + 1) % 4] + corners[(k + 2) % 4])
                line = np.stack([mid_a, mid_b])
            path = Path(line)
            s = float(rng.uniform(0.0, path.length))
            speed = float(rng.uniform(*PEDESTRIAN_SPEED_RANGE_MPS))
            actors.append(Actor("pedestrian", PEDESTRIAN_DIMS, _hex_token(rng), path=path, s=s, speed=speed,
                                desired_speed=speed, reverse_at_end=True,
                                direction=1.0 if rng.random() < 0.5 else -1.0))
        group_fids = list(road_map.lane_groups)
        for _ in range(cfg.num_static_objects):
            group = road_map.lane_groups[group_fids[int(rng.integers(len(group_fids)))]]
            outer = road_map.lanes[group.lane_fids[-1]].baseline
            edge = offset_polyline(outer, -0.5 * road_map.config.lane_width_m - STATIC_EDGE_INSET_M)
            index = int(rng.integers(len(edge)))
            d = np.gradient(outer, axis=0)[index]
            heading = float(np.arctan2(d[1], d[0]))
            kind = "traffic_cone" if rng.random() < CONE_FRACTION else "barrier"
            dims = CONE_DIMS if kind == "traffic_cone" else BARRIER_DIMS
            actors.append(Actor(kind, dims, _hex_token(rng), pose=(float(edge[index, 0]), float(edge[index, 1]), heading)))
        return actors

    def _leader(self, path: Path, s: float, self_front: float, self_half_width: float,
                others: List[Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], follow_only: bool,
                heading: float) -> Tuple[float, float]:
        """(gap, leader speed along path) of the nearest object in the corridor ahead."""
        if not others:
            return np.inf, 0.0
        xy = np.concatenate([o[0] for o in others])
        dims = np.concatenate([o[1] for o in others])
        headings = np.concatenate([o[2] for o in others])
        velocities = np.concatenate([o[3] for o in others])
        lookahead = self.config.expert.lookahead_m
        best_gap, best_speed = np.inf, 0.0
        for horizon in ((0.0,) if follow_only else (0.0, PREDICTION_HORIZON_S)):
            pts = xy + horizon * velocities
            along, lateral = path.project(pts, s, s + lookahead)
            ref_heading = np.interp(np.clip(along, 0, path.length), path.s, path.heading)
            rel = headings - ref_heading
            ext_along, ext_across = _box_footprint_extent(dims, rel)
            in_corridor = (np.abs(lateral) - ext_across < self_half_width + CORRIDOR_MARGIN_M)
            ahead = along - ext_along - (s + self_front)
            valid = in_corridor & (ahead > -self_front) & (along < s + lookahead)
            if follow_only:
                valid &= np.abs(np.angle(np.exp(1j * (headings - heading)))) < FOLLOWER_HEADING_LIMIT_RAD
            if not valid.any():
                continue
            index = int(np.argmin(np.where(valid, ahead, np.inf)))
            if ahead[index] < best_gap:
                best_gap = float(max(ahead[index], 0.0))
                speed_along = np.cos(rel[index]) * np.linalg.norm(velocities[index])
                best_speed = float(max(speed_along, 0.0)) if horizon == 0.0 else 0.0
        return best_gap, best_speed

    def simulate(self, num_frames: int, forced_turn: Optional[str] = None) -> LogSimulation:
        if num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        cfg, expert = self.config, self.config.expert
        route, ego_path, ego_s = self._spawn_ego(num_frames, forced_turn)
        ego_speed = float(self.rng.uniform(*cfg.ego_speed_range_mps))
        ego_desired = float(self.rng.uniform(*EGO_DESIRED_FRACTION) * self.road_map.config.speed_limit_mps)
        actors = self._spawn_traffic(ego_path, ego_s, num_frames)
        steps_per_frame = int(round(NAVSIM_FRAME_INTERVAL_S / cfg.sim_dt_s))
        frames: List[FrameState] = []
        ego_accel = 0.0
        ego_box_front = EGO_REAR_AXLE_TO_CENTER_M + EGO_LENGTH_M / 2
        time_s = 0.0
        for frame_index in range(num_frames):
            frames.append(self._snapshot(time_s, ego_path, route, ego_s, ego_speed, ego_accel, actors))
            for _ in range(steps_per_frame):
                states = [(np.array([a.current_pose()[:2]]), np.array([a.dims]), np.array([a.current_pose()[2]]),
                           np.array([a.velocity_xy()])) for a in actors]
                ex, ey, eh = ego_path.pose_at(ego_s)
                centre = np.array([ex, ey]) + EGO_REAR_AXLE_TO_CENTER_M * np.array([np.cos(eh), np.sin(eh)])
                ego_state = (centre[None], np.array([[EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M]]), np.array([eh]),
                             np.array([ego_speed * np.array([np.cos(eh), np.sin(eh)])]))
                gap, v_lead = self._leader(ego_path, ego_s, ego_box_front, EGO_WIDTH_M / 2, states, False, eh)
                v_des = _curve_speed(expert, ego_path, ego_s, ego_desired)
                ego_accel = _idm_accel(expert, ego_speed, v_des, gap, v_lead)
                new_speed = max(ego_speed + ego_accel * cfg.sim_dt_s, 0.0)
                ego_accel = (new_speed - ego_speed) / cfg.sim_dt_s
                ego_s = min(ego_s + 0.5 * (ego_speed + new_speed) * cfg.sim_dt_s, ego_path.length)
                ego_speed = new_speed
                for index, actor in enumerate(actors):
                    if actor.path is None:
                        continue
                    if actor.kind == "pedestrian":
                        actor.s += actor.direction * actor.speed * cfg.sim_dt_s
                        if actor.s > actor.path.length or actor.s < 0:
                            actor.direction *= -1.0
                            actor.s = float(np.clip(actor.s, 0.0, actor.path.length))
                        continue
                    others = [st for k, st in enumerate(states) if k != index] + [ego_state]
                    _, _, h = actor.current_pose()
                    gap, v_lead = self._leader(actor.path, actor.s, actor.dims[0] / 2, actor.dims[1] / 2,
                                               others, True, h)
                    desired = actor.desired_speed
                    if actor.stop_time_s is not None and time_s >= actor.stop_time_s:
                        desired = 0.0
                    desired = _curve_speed(expert, actor.path, actor.s, desired)
                    accel = _idm_accel(expert, actor.speed, desired, gap, v_lead) if desired > 0 else \
                        -min(expert.comfort_decel_mps2, actor.speed / cfg.sim_dt_s)
                    new_speed = max(actor.speed + accel * cfg.sim_dt_s, 0.0)
                    actor.s = min(actor.s + 0.5 * (actor.speed + new_speed) * cfg.sim_dt_s, actor.path.length)
                    actor.speed = new_speed if actor.s < actor.path.length else 0.0
                time_s += cfg.sim_dt_s
        return LogSimulation(self.road_map, route, ego_path, frames, actors)

    def _snapshot(self, time_s: float, path: Path, route: List[int], s: float, speed: float, accel: float,
                  actors: List[Actor]) -> FrameState:
        x, y, h = path.pose_at(s)
        kappa = path.curvature_at(s)
        command = TURN_STRAIGHT
        for fid, start in path.element_ids:
            end = start + float(np.linalg.norm(np.diff(self.road_map.element_baseline(fid), axis=0), axis=1).sum())
            if end < s or start > s + self.config.expert.command_lookahead_m:
                continue
            if fid in self.road_map.connectors and self.road_map.connectors[fid].turn != TURN_STRAIGHT:
                command = self.road_map.connectors[fid].turn
                break
        current = path.element_at(s)
        index = route.index(current)
        roadblocks: List[int] = []
        for fid in route[index:]:
            rb = self.road_map.roadblock_of(fid)
            if not roadblocks or roadblocks[-1] != rb:
                roadblocks.append(rb)
        boxes, velocities, names, tokens = [], [], [], []
        for actor in actors:
            ax_, ay_, ah = actor.current_pose()
            length, width, height = actor.dims
            boxes.append([ax_, ay_, height / 2, length, width, height, float(np.angle(np.exp(1j * ah)))])
            v = actor.velocity_xy()
            velocities.append([v[0], v[1], 0.0])
            names.append(actor.kind)
            tokens.append(actor.track_token)
        return FrameState(
            time_s=time_s, ego_pose=np.array([x, y, float(np.angle(np.exp(1j * h)))]),
            ego_velocity=np.array([speed, 0.0]), ego_acceleration=np.array([accel, speed ** 2 * kappa]),
            driving_command=np.array(COMMAND_ONE_HOT[command], dtype=np.int64), roadblock_ids=roadblocks,
            boxes=np.array(boxes, dtype=np.float64).reshape(-1, 7),
            velocities=np.array(velocities, dtype=np.float64).reshape(-1, 3), names=names, track_tokens=tokens)


def simulate_log(config: WorldConfig, seed: int, num_frames: int, road_map: Optional[RoadMap] = None,
                 forced_turn: Optional[str] = None) -> LogSimulation:
    """Runs one log. `forced_turn` fixes the ego's first turn (tests of command following)."""
    if forced_turn not in (None, TURN_LEFT, TURN_STRAIGHT, TURN_RIGHT):
        raise ValueError(f"forced_turn must be left/straight/right or None, got {forced_turn!r}")
    return WorldSimulator(config, road_map, np.random.default_rng(seed)).simulate(num_frames, forced_turn)
