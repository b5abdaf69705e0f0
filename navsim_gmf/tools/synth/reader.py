"""Reads a NAVSIM-format split without NAVSIM: scenes, agent inputs and a duck-typed nuPlan map API.

The objects mirror NAVSIM v1.1's `navsim.common.dataclasses` closely enough for code that only reads
attributes (`scene.frames[i].annotations.boxes`, `agent_input.cameras[-1].cam_f0.image`,
`scene.get_future_trajectory(8).poses`, `scene.map_api.get_proximal_map_objects(...)`). Scenes are cut from
logs exactly like NAVSIM's `filter_scenes` (windows of num_history + num_future frames, stride
`frame_interval`, default the window length; windows with no roadblock_ids at the current frame are
dropped). Sensor data is loaded lazily, on first access of `.image` / `.lidar_pc`.

The map API reads the GPKG written by `nuplan_map.py` (geopandas/pyogrio), so BEV targets built from it
agree with what NAVSIM's own nuPlan map API returns for the same file.
"""

from __future__ import annotations

import enum
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional

import numpy as np

from navsim_gmf.common.safe_pickle import safe_load
from navsim_gmf.tools.synth.manifest import check_split

from navsim_gmf.tools.synth.cameras import CAMERA_NAMES, decode_jpeg
from navsim_gmf.tools.synth.lidar import decode_pcd

NAVSIM_INTERVAL_LENGTH = 0.5
DEFAULT_NUM_HISTORY_FRAMES = 4
DEFAULT_NUM_FUTURE_FRAMES = 10
NUPLAN_MAP_VERSION = "nuplan-maps-v1.0"


class SemanticMapLayer(enum.Enum):
    """Names of nuPlan's map layers (consumers compare `.name`, so nuplan's own enum works too)."""

    LANE = 0
    ROADBLOCK = 1
    INTERSECTION = 2
    STOP_LINE = 3
    CROSSWALK = 4
    DRIVABLE_AREA = 5
    WALKWAYS = 7
    CARPARK_AREA = 8
    LANE_CONNECTOR = 11
    ROADBLOCK_CONNECTOR = 12
    BASELINE_PATHS = 13
    BOUNDARIES = 14


LAYER_TABLES = {  # layer name -> (gpkg table, id column or None for the fid)
    "LANE": ("lanes_polygons", None),
    "ROADBLOCK": ("lane_groups_polygons", None),
    "INTERSECTION": ("intersections", None),
    "STOP_LINE": ("stop_polygons", None),
    "CROSSWALK": ("crosswalks", None),
    "WALKWAYS": ("walkways", None),
    "CARPARK_AREA": ("carpark_areas", None),
    "LANE_CONNECTOR": ("gen_lane_connectors_scaled_width_polygons", "lane_connector_fid"),
    "ROADBLOCK_CONNECTOR": ("lane_group_connectors", None),
    "BOUNDARIES": ("boundaries", None),
}
DRIVABLE_TABLES = ("road_segments", "intersections", "generic_drivable_areas", "carpark_areas")


@dataclass
class PoseSE2:
    x: float
    y: float
    heading: float


class BaselinePath:
    """Centre line of a lane or connector: `.linestring` (shapely, global) and `.discrete_path`."""

    def __init__(self, linestring):
        self.linestring = linestring

    @property
    def discrete_path(self) -> List[PoseSE2]:
        xy = np.asarray(self.linestring.coords)[:, :2]
        d = np.gradient(xy, axis=0)
        heading = np.arctan2(d[:, 1], d[:, 0])
        return [PoseSE2(float(x), float(y), float(h)) for (x, y), h in zip(xy, heading)]

    @property
    def length(self) -> float:
        return float(self.linestring.length)


class MapObject:
    """A map element: `.id` (str), `.polygon` (shapely, global), `.baseline_path` for lanes/connectors."""

    def __init__(self, object_id: str, layer_name: str, polygon, baseline_path: Optional[BaselinePath],
                 properties: Dict[str, Any]):
        self.id = object_id
        self.layer_name = layer_name
        self.polygon = polygon
        self.baseline_path = baseline_path
        self.properties = properties

    def __repr__(self) -> str:
        return f"MapObject({self.layer_name}, id={self.id})"


class SynthMapAPI:
    """The subset of nuplan's AbstractMap the BEV target and visualisation use, read from a GPKG."""

    def __init__(self, gpkg_path: Path, map_name: str):
        import pyogrio
        from shapely.strtree import STRtree

        self.map_name = map_name
        self._path = Path(gpkg_path)
        if not self._path.is_file():
            raise FileNotFoundError(f"map {self._path} not found (write it with navsim_gmf.tools.synth.nuplan_map)")
        self._frames = {}
        self._trees = {}
        for name, (table, _) in LAYER_TABLES.items():
            frame = pyogrio.read_dataframe(str(self._path), layer=table, fid_as_index=True)
            self._frames[name] = frame
            self._trees[name] = STRtree(list(frame.geometry.values))
        baselines = pyogrio.read_dataframe(str(self._path), layer="baseline_paths", fid_as_index=True)
        self._baselines: Dict[int, Any] = {}
        for column in ("lane_fid", "lane_connector_fid"):
            for value, geometry in zip(baselines[column].values, baselines.geometry.values):
                if value == value:  # not NaN
                    self._baselines[int(value)] = geometry
        drivable = [pyogrio.read_dataframe(str(self._path), layer=t).geometry.values for t in DRIVABLE_TABLES]
        self._drivable = [g for values in drivable for g in values]
        self._drivable_tree = STRtree(self._drivable)

    @staticmethod
    def _name(layer) -> str:
        name = getattr(layer, "name", layer)
        if name not in LAYER_TABLES and name != "DRIVABLE_AREA":
            raise ValueError(f"layer {name} is not supported; supported: {sorted(LAYER_TABLES)} + DRIVABLE_AREA")
        return name

    def _object(self, name: str, row_index: int) -> MapObject:
        frame = self._frames[name]
        id_column = LAYER_TABLES[name][1]
        row = frame.iloc[row_index]
        object_id = int(row[id_column]) if id_column else int(frame.index[row_index])
        baseline = None
        if name in ("LANE", "LANE_CONNECTOR") and object_id in self._baselines:
            baseline = BaselinePath(self._baselines[object_id])
        props = {k: row[k] for k in frame.columns if k != "geometry"}
        return MapObject(str(object_id), name, row.geometry, baseline, props)

    def get_proximal_map_objects(self, point, radius: float, layers: Iterable) -> Dict[Any, List[MapObject]]:
        """Objects whose geometry intersects the square of half-size `radius` around `point` (global x, y)."""
        from shapely.geometry import box

        patch = box(point.x - radius, point.y - radius, point.x + radius, point.y + radius)
        result: Dict[Any, List[MapObject]] = {}
        for layer in layers:
            name = self._name(layer)
            if name == "DRIVABLE_AREA":
                hits = self._drivable_tree.query(patch, predicate="intersects")
                result[layer] = [MapObject(str(int(i)), name, self._drivable[int(i)], None, {}) for i in sorted(hits)]
                continue
            hits = self._trees[name].query(patch, predicate="intersects")
            result[layer] = [self._object(name, int(i)) for i in sorted(hits)]
        return result

    def get_map_object(self, object_id: str, layer) -> Optional[MapObject]:
        name = self._name(layer)
        frame = self._frames[name]
        id_column = LAYER_TABLES[name][1]
        ids = frame[id_column].to_numpy().astype(int) if id_column else frame.index.to_numpy().astype(int)
        matches = np.flatnonzero(ids == int(object_id))
        return self._object(name, int(matches[0])) if len(matches) else None


@lru_cache(maxsize=8)
def load_map_api(maps_root: str, map_name: str) -> SynthMapAPI:
    """Cached map API of one location under a NUPLAN_MAPS_ROOT."""
    meta = json.loads((Path(maps_root) / f"{NUPLAN_MAP_VERSION}.json").read_text())
    if map_name not in meta:
        raise ValueError(f"map {map_name!r} not in {sorted(meta)}")
    return SynthMapAPI(Path(maps_root) / map_name / meta[map_name]["version"] / "map.gpkg", map_name)


def _yaw_from_quaternion(q) -> float:
    w, x, y, z = (float(v) for v in q)
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def absolute_to_relative_poses(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """SE(2) poses (N, 3) expressed in the frame of `origin` (3,)."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    rel = poses[:, :2] - origin[:2]
    out = np.empty_like(poses, dtype=np.float64)
    out[:, 0] = c * rel[:, 0] + s * rel[:, 1]
    out[:, 1] = -s * rel[:, 0] + c * rel[:, 1]
    out[:, 2] = np.angle(np.exp(1j * (poses[:, 2] - origin[2])))
    return out


@dataclass
class TrajectorySampling:
    num_poses: int
    interval_length: float

    @property
    def time_horizon(self) -> float:
        return self.num_poses * self.interval_length


@dataclass
class Trajectory:
    poses: np.ndarray  # (num_poses, 3) float32, ego frame
    trajectory_sampling: TrajectorySampling


@dataclass
class EgoStatus:
    ego_pose: np.ndarray
    ego_velocity: np.ndarray
    ego_acceleration: np.ndarray
    driving_command: np.ndarray
    in_global_frame: bool = False


class Camera:
    """Camera with a lazily decoded `image` (uint8 H x W x 3 RGB); None when no file is given."""

    def __init__(self, image_path: Optional[Path], cam: Optional[Dict[str, Any]]):
        self._path = image_path
        self._image: Optional[np.ndarray] = None
        cam = cam or {}
        self.sensor2lidar_rotation = cam.get("sensor2lidar_rotation")
        self.sensor2lidar_translation = cam.get("sensor2lidar_translation")
        self.intrinsics = cam.get("cam_intrinsic")
        self.distortion = cam.get("distortion")

    @property
    def image(self) -> Optional[np.ndarray]:
        if self._image is None and self._path is not None:
            self._image = decode_jpeg(Path(self._path).read_bytes())
        return self._image


class Cameras:
    def __init__(self, blobs: Path, cams: Dict[str, Dict[str, Any]]):
        for name in CAMERA_NAMES:
            cam = cams.get(name)
            setattr(self, name.lower(), Camera(blobs / cam["data_path"] if cam else None, cam))


class Lidar:
    """Merged point cloud, lazily read: `lidar_pc` float32 (6, N) in the ego frame."""

    def __init__(self, path: Optional[Path]):
        self._path = path
        self._pc: Optional[np.ndarray] = None

    @property
    def lidar_pc(self) -> Optional[np.ndarray]:
        if self._pc is None and self._path is not None:
            self._pc = decode_pcd(Path(self._path).read_bytes())
        return self._pc


@dataclass
class Annotations:
    boxes: np.ndarray
    names: List[str]
    velocity_3d: np.ndarray
    instance_tokens: List[str]
    track_tokens: List[str]


@dataclass
class Frame:
    token: str
    timestamp: int
    roadblock_ids: List[str]
    traffic_lights: list
    annotations: Annotations
    ego_status: EgoStatus
    lidar: Lidar
    cameras: Cameras


@dataclass
class SceneMetadata:
    log_name: str
    scene_token: str
    map_name: str
    initial_token: str
    num_history_frames: int
    num_future_frames: int


@dataclass
class AgentInput:
    ego_statuses: List[EgoStatus]
    cameras: List[Cameras]
    lidars: List[Lidar]


def _global_pose(frame: Dict[str, Any]) -> np.ndarray:
    t = frame["ego2global_translation"]
    return np.array([t[0], t[1], _yaw_from_quaternion(frame["ego2global_rotation"])], dtype=np.float64)


class Scene:
    """A window of frames; ego statuses in `frames` are global, like NAVSIM's."""

    def __init__(self, metadata: SceneMetadata, map_api: Optional[SynthMapAPI], frames: List[Frame]):
        self.scene_metadata = metadata
        self.map_api = map_api
        self.frames = frames

    def get_future_trajectory(self, num_trajectory_frames: Optional[int] = None) -> Trajectory:
        num = self.scene_metadata.num_future_frames if num_trajectory_frames is None else num_trajectory_frames
        start = self.scene_metadata.num_history_frames - 1
        if start + num >= len(self.frames):
            raise ValueError(f"scene has {len(self.frames) - start - 1} future frames, asked for {num}")
        poses = np.array([f.ego_status.ego_pose for f in self.frames[start:start + num + 1]])
        local = absolute_to_relative_poses(poses[0], poses[1:])
        return Trajectory(local.astype(np.float32), TrajectorySampling(num, NAVSIM_INTERVAL_LENGTH))

    def get_history_trajectory(self, num_trajectory_frames: Optional[int] = None) -> Trajectory:
        num = self.scene_metadata.num_history_frames if num_trajectory_frames is None else num_trajectory_frames
        poses = np.array([f.ego_status.ego_pose for f in self.frames[:num]])
        local = absolute_to_relative_poses(poses[-1], poses)
        return Trajectory(local.astype(np.float32), TrajectorySampling(num, NAVSIM_INTERVAL_LENGTH))

    def get_agent_input(self) -> AgentInput:
        history = self.get_history_trajectory().poses
        statuses, cameras, lidars = [], [], []
        for index in range(self.scene_metadata.num_history_frames):
            status = self.frames[index].ego_status
            statuses.append(EgoStatus(history[index], status.ego_velocity, status.ego_acceleration,
                                      status.driving_command))
            cameras.append(self.frames[index].cameras)
            lidars.append(self.frames[index].lidar)
        return AgentInput(statuses, cameras, lidars)


class SynthSceneLoader:
    """NAVSIM-like scene loader over `<data_root>/navsim_logs/<split>` and `<data_root>/sensor_blobs/<split>`."""

    def __init__(self, data_root, split: str, maps_root=None, num_history_frames: int = DEFAULT_NUM_HISTORY_FRAMES,
                 num_future_frames: int = DEFAULT_NUM_FUTURE_FRAMES, frame_interval: Optional[int] = None,
                 max_scenes: Optional[int] = None, load_map: bool = True):
        if num_history_frames < 1 or num_future_frames < 0:
            raise ValueError("num_history_frames must be >= 1 and num_future_frames >= 0")
        self.data_root = Path(data_root)
        self.logs_path = self.data_root / "navsim_logs" / split
        self.blobs_path = self.data_root / "sensor_blobs" / split
        if not self.logs_path.is_dir():
            raise FileNotFoundError(f"no logs folder {self.logs_path}")
        self.maps_root = Path(maps_root) if maps_root is not None else self.data_root / "maps"
        self.num_history_frames, self.num_future_frames = num_history_frames, num_future_frames
        window = num_history_frames + num_future_frames
        stride = frame_interval or window
        self.scene_frames: Dict[str, List[Dict[str, Any]]] = {}
        log_names = check_split(self.logs_path, self.blobs_path)  # refuses incomplete or mixed splits
        for log in (self.logs_path / f"{name}.pkl" for name in log_names):
            with open(log, "rb") as handle:
                frames = safe_load(handle, what=str(log))
            for start in range(0, len(frames), stride):
                chunk = frames[start:start + window]
                if len(chunk) < window or not chunk[num_history_frames - 1]["roadblock_ids"]:
                    continue
                self.scene_frames[chunk[num_history_frames - 1]["token"]] = chunk
                if max_scenes is not None and len(self.scene_frames) >= max_scenes:
                    break
            if max_scenes is not None and len(self.scene_frames) >= max_scenes:
                break
        self._load_map = load_map

    @property
    def tokens(self) -> List[str]:
        return list(self.scene_frames)

    def __len__(self) -> int:
        return len(self.scene_frames)

    def __getitem__(self, index: int) -> str:
        return self.tokens[index]

    def get_tokens_list_per_log(self) -> Dict[str, List[str]]:
        per_log: Dict[str, List[str]] = {}
        for token, chunk in self.scene_frames.items():
            per_log.setdefault(chunk[0]["log_name"], []).append(token)
        return per_log

    def _frame(self, frame: Dict[str, Any]) -> Frame:
        anns = frame["anns"]
        dyn = np.asarray(frame["ego_dynamic_state"], dtype=np.float32)
        status = EgoStatus(_global_pose(frame), dyn[:2], dyn[2:], np.asarray(frame["driving_command"]), True)
        lidar_path = self.blobs_path / frame["lidar_path"]
        return Frame(frame["token"], frame["timestamp"], frame["roadblock_ids"], frame["traffic_lights"],
                     Annotations(anns["gt_boxes"], anns["gt_names"], anns["gt_velocity_3d"], anns["instance_tokens"],
                                 anns["track_tokens"]),
                     status, Lidar(lidar_path if lidar_path.is_file() else None),
                     Cameras(self.blobs_path, frame["cams"]))

    def get_scene_from_token(self, token: str) -> Scene:
        if token not in self.scene_frames:
            raise KeyError(f"unknown scene token {token}")
        chunk = self.scene_frames[token]
        current = chunk[self.num_history_frames - 1]
        meta = SceneMetadata(current["log_name"], current["scene_token"], current["map_location"], current["token"],
                             self.num_history_frames, self.num_future_frames)
        map_api = load_map_api(str(self.maps_root), current["map_location"]) if self._load_map else None
        return Scene(meta, map_api, [self._frame(f) for f in chunk])

    def get_agent_input_from_token(self, token: str) -> AgentInput:
        if token not in self.scene_frames:
            raise KeyError(f"unknown scene token {token}")
        history = self.scene_frames[token][:self.num_history_frames]
        meta = SceneMetadata(history[-1]["log_name"], history[-1]["scene_token"], history[-1]["map_location"], token,
                             self.num_history_frames, self.num_future_frames)
        return Scene(meta, None, [self._frame(f) for f in history]).get_agent_input()
