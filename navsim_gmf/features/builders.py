"""NAVSIM feature and target builders of GMF-Drive.

``GMFFeatureBuilder`` turns an ``AgentInput`` into the model's inputs (from the current frame, the
last of the history by default):

- ``camera_feature`` (3, 256, 1024): TransFuser's stitched cam_l0 | cam_f0 | cam_r0, stored as the
  uint8 image (default, pickled as lossless WebP) or as float32 in [0, 1] (TransFuser's layout);
  ``features.storage``.
- ``lidar_feature`` (C, 256, 256) float16 by default (float32 with ``features.storage``): pillar features of the merged LiDAR cloud
  (``features/pillars.py``; C = 14 for GMF-Drive, 8 for the pooled-only ablation, 1 for TransFuser's
  histogram), per-channel normalised unless ``FeatureConfig.normalize_lidar`` is off.
- ``status_feature`` (8,) float32: driving command (4), velocity (2), acceleration (2).

``GMFTargetBuilder`` turns a ``Scene`` into ``trajectory`` (8, 3) float32, ``agent_states`` (30, 5)
float32, ``agent_labels`` (30,) bool and ``bev_semantic_map`` (128, 256) int64 (see targets.py).

Both subclass NAVSIM's ``AbstractFeatureBuilder`` / ``AbstractTargetBuilder`` when NAVSIM imports
(through ``navsim_api``) and work without NAVSIM on any objects with the same attribute names
(``agent_input.cameras[i].cam_f0.image``, ``agent_input.lidars[i].lidar_pc``,
``agent_input.ego_statuses[i].driving_command``, ``scene.frames``, ``scene.map_api``,
``scene.scene_metadata.num_history_frames``, ...).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

import numpy as np
import torch

from navsim_gmf.features.camera import CameraConfig, camera_images_from_cameras, stitch_front_cameras_uint8
from navsim_gmf.features.pillars import (
    PillarConfig,
    compute_pillar_features,
    normalize_pillar_features,
)
from navsim_gmf.features.status import status_feature_from_ego_status
from navsim_gmf.features.storage import StorageConfig, encode_camera, encode_lidar
from navsim_gmf.features.targets import (
    TargetConfig,
    agent_targets,
    bev_semantic_target,
    relative_poses,
    trajectory_target,
)
from navsim_gmf.navsim_api import (
    CAMERA_NAMES,
    AbstractFeatureBuilder,
    AbstractTargetBuilder,
    build_sensor_config,
)
from navsim_gmf.common.validation import reject_non_finite
from navsim_gmf.geometry import POSE_DIMS
from navsim_gmf.features.keys import (
    AGENT_LABELS_KEY,
    AGENT_STATES_KEY,
    BEV_SEMANTIC_KEY,
    CAMERA_FEATURE_KEY,
    FEATURE_BUILDER_NAME,
    LIDAR_FEATURE_KEY,
    STATUS_FEATURE_KEY,
    TARGET_BUILDER_NAME,
    TRAJECTORY_KEY,
)

# NAVSIM's lidar_pc is (6, N): x, y, z, intensity, ring, lidar_id as rows.
LIDAR_ROWS = (5, 6)
NUM_STITCHED_CAMERAS = 3


@dataclass
class FeatureConfig:
    """What ``GMFFeatureBuilder`` computes and from which sensors."""

    # Crop / stitch / output size of the front image (default: TransFuser's 1024 x 256).
    camera: CameraConfig = field(default_factory=CameraConfig)
    # LiDAR BEV features (default: GMF-Drive's 14-D pillars on NAVSIM's 256 x 256, 0.25 m grid).
    pillars: PillarConfig = field(default_factory=PillarConfig)
    # How the features are stored in NAVSIM's cache (default: the camera's uint8 image as lossless
    # WebP, LiDAR float16 as its occupied cells); the network decodes them to float32.
    storage: StorageConfig = field(default_factory=StorageConfig)
    # Divide each pillar channel by its physical scale (pillars.normalize_pillar_features) so
    # channels land near [-1, 1]; off feeds raw metres / intensities.
    normalize_lidar: bool = True
    # The three cameras stitched left | front | right (TransFuser: cam_l0, cam_f0, cam_r0).
    cameras: Tuple[str, ...] = ("cam_l0", "cam_f0", "cam_r0")
    # Compute the LiDAR feature (off: camera-only ablation; no "lidar_feature" key, no LiDAR loaded).
    use_lidar: bool = True
    # Which history frame the features come from, as a Python index into AgentInput's lists:
    # -1 = the current frame (the last), as TransFuser.
    history_index: int = -1
    # History length NAVSIM loads (SceneFilter.num_history_frames, 4 by default); converts a
    # negative history_index into the non-negative index SensorConfig expects.
    num_history_frames: int = 4

    def __post_init__(self) -> None:
        reject_non_finite(self)
        if len(self.cameras) != NUM_STITCHED_CAMERAS:
            raise ValueError(
                f"FeatureConfig.cameras must name 3 cameras (left, front, right), got {self.cameras}"
            )
        unknown = [name for name in self.cameras if name not in CAMERA_NAMES]
        if unknown:
            raise ValueError(f"FeatureConfig.cameras has unknown names {unknown}; known {CAMERA_NAMES}")
        if int(self.num_history_frames) != self.num_history_frames or self.num_history_frames < 1:
            raise ValueError(
                f"FeatureConfig.num_history_frames must be an int >= 1, got {self.num_history_frames}"
            )
        if int(self.history_index) != self.history_index or not (
            -self.num_history_frames <= self.history_index < self.num_history_frames
        ):
            raise ValueError(
                f"FeatureConfig.history_index must be an int in [-{self.num_history_frames}, "
                f"{self.num_history_frames}), got {self.history_index}"
            )

    @property
    def sensor_history_index(self) -> int:
        """history_index as the non-negative index NAVSIM's SensorConfig uses (-1 -> 3)."""
        return int(self.history_index) % int(self.num_history_frames)

    def sensor_config(self) -> Any:
        """The NAVSIM SensorConfig loading exactly what the builder reads."""
        return build_sensor_config(self.cameras, self.use_lidar, self.sensor_history_index)


def _frame(sequence: Any, index: int, what: str) -> Any:
    try:
        return sequence[index]
    except (IndexError, TypeError) as error:
        raise ValueError(f"agent_input.{what} has no history frame {index}") from error


def lidar_points_from_pc(lidar_pc: Any) -> np.ndarray:
    """NAVSIM's ``Lidar.lidar_pc`` (6, N) (or (5, N)) as the (N, 6) array the pillar code takes.

    :raises ValueError: for a missing cloud or one without 5 or 6 rows.
    """
    if lidar_pc is None:
        raise ValueError("lidar_pc is missing (None): request lidar_pc in the agent's SensorConfig")
    cloud = np.asarray(lidar_pc)
    if cloud.ndim != 2 or cloud.shape[0] not in LIDAR_ROWS:
        raise ValueError(f"lidar_pc must be (6, N) rows x, y, z, intensity, ring, id; got {cloud.shape}")
    return np.ascontiguousarray(cloud.T, dtype=np.float32)


class GMFFeatureBuilder(AbstractFeatureBuilder):
    """AgentInput -> {camera_feature, lidar_feature, status_feature} (see module docstring)."""

    def __init__(self, config: Optional[FeatureConfig] = None) -> None:
        super().__init__()
        self._config = config or FeatureConfig()

    @property
    def config(self) -> FeatureConfig:
        return self._config

    def get_unique_name(self) -> str:
        return FEATURE_BUILDER_NAME

    def compute_features(self, agent_input: Any) -> Dict[str, torch.Tensor]:
        """Unbatched feature tensors of the configured history frame.

        :raises ValueError: for a missing camera image or LiDAR cloud (named) or bad shapes.
        """
        config = self._config
        index = int(config.history_index)
        cameras = _frame(agent_input.cameras, index, "cameras")
        left, front, right = camera_images_from_cameras(cameras, config.cameras)
        features = {
            CAMERA_FEATURE_KEY: encode_camera(stitch_front_cameras_uint8(left, front, right, config.camera), config.storage)
        }
        if config.use_lidar:
            lidar = _frame(agent_input.lidars, index, "lidars")
            points = lidar_points_from_pc(getattr(lidar, "lidar_pc", None))
            lidar_feature = compute_pillar_features(points, config.pillars)
            if config.normalize_lidar:
                lidar_feature = normalize_pillar_features(lidar_feature, config.pillars)
            features[LIDAR_FEATURE_KEY] = encode_lidar(
                torch.from_numpy(np.ascontiguousarray(lidar_feature, dtype=np.float32)), config.storage
            )
        ego_status = _frame(agent_input.ego_statuses, index, "ego_statuses")
        features[STATUS_FEATURE_KEY] = torch.from_numpy(status_feature_from_ego_status(ego_status))
        for key, tensor in features.items():
            if not torch.isfinite(tensor).all():
                raise ValueError(f"feature {key} came out with non-finite values (a corrupt sensor reading?)")
        return features


def current_frame_index(scene: Any) -> int:
    """Index of the scene's current frame (its last history frame), checked against its frames."""
    history = int(scene.scene_metadata.num_history_frames)
    if history < 1:
        raise ValueError(f"scene has num_history_frames = {history}: it needs at least the current frame")
    if len(scene.frames) < history:
        raise ValueError(f"scene has {len(scene.frames)} frames but num_history_frames = {history}")
    return history - 1


def future_poses_of_scene(scene: Any, num_poses: int) -> np.ndarray:
    """(num_poses, 3) future ego poses in the current ego frame.

    NAVSIM's ``Scene.get_future_trajectory`` when the scene has it; otherwise the same transform on
    ``scene.frames[i].ego_status.ego_pose`` (global poses) of the frames after the current one.
    """
    if hasattr(scene, "get_future_trajectory"):
        return np.asarray(scene.get_future_trajectory(num_trajectory_frames=num_poses).poses)
    current = current_frame_index(scene)
    frames = scene.frames[current : current + num_poses + 1]
    if len(frames) != num_poses + 1:
        raise ValueError(
            f"scene has {len(scene.frames) - current - 1} future frames after its current frame "
            f"(frame {current} of {len(scene.frames)}), {num_poses} are needed"
        )
    poses = np.asarray([frame.ego_status.ego_pose for frame in frames], dtype=np.float64)
    if poses.shape[1:] != (POSE_DIMS,):
        raise ValueError(f"ego_status.ego_pose must be (3,), got {poses.shape[1:]}")
    return relative_poses(poses[0], poses[1:])


class GMFTargetBuilder(AbstractTargetBuilder):
    """Scene -> {trajectory, agent_states, agent_labels, bev_semantic_map} (see module docstring)."""

    def __init__(self, config: Optional[TargetConfig] = None) -> None:
        super().__init__()
        self._config = (config or TargetConfig()).resolved()

    @property
    def config(self) -> TargetConfig:
        return self._config

    def get_unique_name(self) -> str:
        return TARGET_BUILDER_NAME

    def compute_targets(self, scene: Any) -> Dict[str, torch.Tensor]:
        """Unbatched target tensors of the scene's current frame (the last history frame)."""
        config = self._config
        frame = scene.frames[current_frame_index(scene)]
        annotations = frame.annotations
        trajectory = trajectory_target(future_poses_of_scene(scene, int(config.num_trajectory_poses)), config)
        agent_states, agent_labels = agent_targets(annotations.boxes, annotations.names, config)
        bev = bev_semantic_target(
            scene.map_api, frame.ego_status.ego_pose, annotations.boxes, annotations.names, config
        )
        return {
            TRAJECTORY_KEY: torch.from_numpy(trajectory),
            AGENT_STATES_KEY: torch.from_numpy(agent_states),
            AGENT_LABELS_KEY: torch.from_numpy(agent_labels),
            BEV_SEMANTIC_KEY: torch.from_numpy(bev),
        }


__all__ = [
    "FeatureConfig",
    "GMFFeatureBuilder",
    "GMFTargetBuilder",
    "future_poses_of_scene",
    "lidar_points_from_pc",
    "FEATURE_BUILDER_NAME",
    "TARGET_BUILDER_NAME",
]
