"""Feature / target builders on duck-typed AgentInput / Scene objects, and against NAVSIM TransFuser."""

from __future__ import annotations

import inspect
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from shapely.geometry import LineString, Polygon

from navsim_gmf.features.builders import (
    FEATURE_BUILDER_NAME,
    TARGET_BUILDER_NAME,
    FeatureConfig,
    GMFFeatureBuilder,
    GMFTargetBuilder,
    future_poses_of_scene,
    lidar_points_from_pc,
)
from navsim_gmf.features.camera import CameraConfig, stitch_front_cameras
from navsim_gmf.features.pillars import PillarConfig, compute_pillar_features, normalize_pillar_features
from navsim_gmf.features.storage import decode_features, transfuser_layout
from navsim_gmf.features.targets import BEV_ROAD, BEV_VEHICLES, TargetConfig
from navsim_gmf.navsim_api import AbstractFeatureBuilder, AbstractTargetBuilder

CAMERA_NAMES = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
SMALL_CAMERA = CameraConfig(output_width=64, output_height=16)
SMALL_PILLARS = PillarConfig(kind="14d", x_min=-8.0, x_max=8.0, y_min=-8.0, y_max=8.0, resolution=0.5, backend="numpy")


def small_feature_config(**overrides):
    return FeatureConfig(camera=SMALL_CAMERA, pillars=SMALL_PILLARS, **overrides)


def lidar_pc(seed, num_points=300):
    rng = np.random.default_rng(seed)
    cloud = np.empty((6, num_points), dtype=np.float32)
    cloud[0:2] = rng.uniform(-10, 10, (2, num_points))
    cloud[2] = rng.uniform(-1, 3, num_points)
    cloud[3] = rng.uniform(0, 255, num_points)
    cloud[4] = rng.integers(0, 32, num_points)
    cloud[5] = rng.integers(0, 5, num_points)
    return cloud


def duck_agent_input(num_frames=4, height=54, width=96):
    """AgentInput look-alike whose frames differ, so the history index is observable."""
    cameras, lidars, statuses = [], [], []
    for frame in range(num_frames):
        rng = np.random.default_rng(frame)
        images = {name: SimpleNamespace(image=None) for name in CAMERA_NAMES}
        for name in ("cam_l0", "cam_f0", "cam_r0"):
            images[name] = SimpleNamespace(image=rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
        cameras.append(SimpleNamespace(**images))
        lidars.append(SimpleNamespace(lidar_pc=lidar_pc(frame)))
        statuses.append(
            SimpleNamespace(
                ego_pose=np.zeros(3),
                ego_velocity=np.array([float(frame), 0.5], dtype=np.float32),
                ego_acceleration=np.array([0.1, -0.2], dtype=np.float32),
                driving_command=np.eye(4, dtype=np.int64)[frame % 4],
            )
        )
    return SimpleNamespace(ego_statuses=statuses, cameras=cameras, lidars=lidars)


def test_builders_are_navsim_api_bases_with_unique_names():
    features, targets = GMFFeatureBuilder(small_feature_config()), GMFTargetBuilder()
    assert isinstance(features, AbstractFeatureBuilder) and isinstance(targets, AbstractTargetBuilder)
    assert features.get_unique_name() == FEATURE_BUILDER_NAME == "gmf_drive_feature"
    assert targets.get_unique_name() == TARGET_BUILDER_NAME == "gmf_drive_target"


def test_feature_builder_outputs_last_frame_features():
    agent_input = duck_agent_input()
    features = GMFFeatureBuilder(small_feature_config()).compute_features(agent_input)
    assert set(features) == {"camera_feature", "lidar_feature", "status_feature"}
    # The default storage (features/storage.py): the camera as its uint8 image, LiDAR as float16.
    assert {key: value.dtype for key, value in features.items()} == {
        "camera_feature": torch.uint8, "lidar_feature": torch.float16, "status_feature": torch.float32}
    last = agent_input.cameras[-1]
    expected_camera = stitch_front_cameras(last.cam_l0.image, last.cam_f0.image, last.cam_r0.image, SMALL_CAMERA)
    np.testing.assert_array_equal(decode_features(features)["camera_feature"].numpy(), expected_camera)
    points = agent_input.lidars[-1].lidar_pc.T
    expected_lidar = normalize_pillar_features(compute_pillar_features(points, SMALL_PILLARS), SMALL_PILLARS)
    assert features["lidar_feature"].shape == (14, 32, 32)
    np.testing.assert_array_equal(features["lidar_feature"].numpy(), expected_lidar.astype(np.float16))
    np.testing.assert_array_equal(
        features["status_feature"].numpy(), np.float32([0, 0, 0, 1, 3.0, 0.5, 0.1, -0.2])
    )


def test_feature_builder_history_index_and_raw_lidar():
    agent_input = duck_agent_input()
    config = small_feature_config(history_index=1, normalize_lidar=False, storage=transfuser_layout())
    features = GMFFeatureBuilder(config).compute_features(agent_input)
    np.testing.assert_array_equal(features["status_feature"].numpy()[:5], [0, 1, 0, 0, 1.0])
    raw = compute_pillar_features(agent_input.lidars[1].lidar_pc.T, SMALL_PILLARS)
    np.testing.assert_array_equal(features["lidar_feature"].numpy(), raw)
    assert config.sensor_history_index == 1


def test_feature_builder_without_lidar_has_no_lidar_key_and_ignores_missing_cloud():
    agent_input = duck_agent_input()
    for lidar in agent_input.lidars:
        lidar.lidar_pc = None
    config = small_feature_config(use_lidar=False)
    features = GMFFeatureBuilder(config).compute_features(agent_input)
    assert set(features) == {"camera_feature", "status_feature"}
    assert config.sensor_config().get_sensors_at_iteration(3) == ["cam_f0", "cam_l0", "cam_r0"]


def test_feature_builder_errors_name_the_missing_sensor():
    agent_input = duck_agent_input()
    agent_input.lidars[-1].lidar_pc = None
    with pytest.raises(ValueError, match="lidar_pc"):
        GMFFeatureBuilder(small_feature_config()).compute_features(agent_input)
    agent_input = duck_agent_input()
    agent_input.cameras[-1].cam_r0.image = None
    with pytest.raises(ValueError, match="cam_r0"):
        GMFFeatureBuilder(small_feature_config()).compute_features(agent_input)
    with pytest.raises(ValueError, match="history frame"):
        GMFFeatureBuilder(small_feature_config()).compute_features(duck_agent_input(num_frames=0))


def test_sensor_config_default_loads_three_cameras_and_lidar_at_index_3():
    sensors = FeatureConfig(camera=SMALL_CAMERA, pillars=SMALL_PILLARS).sensor_config()
    assert sensors.get_sensors_at_iteration(3) == ["cam_f0", "cam_l0", "cam_r0", "lidar_pc"]
    assert sensors.get_sensors_at_iteration(2) == []


def test_lidar_points_from_pc_transposes_and_validates():
    cloud = lidar_pc(0, 10)
    np.testing.assert_array_equal(lidar_points_from_pc(cloud), cloud.T)
    with pytest.raises(ValueError, match=r"\(6, N\)"):
        lidar_points_from_pc(cloud.T)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"cameras": ("cam_l0", "cam_f0")}, "cameras"),
        ({"cameras": ("cam_l0", "cam_f9", "cam_r0")}, "cameras"),
        ({"history_index": 4}, "history_index"),
        ({"num_history_frames": 0}, "num_history_frames"),
    ],
)
def test_feature_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        small_feature_config(**kwargs)


# ---------------------------------------------------------------- targets


class DuckMap:
    def __init__(self, objects):
        self.objects = objects

    def get_proximal_map_objects(self, point, radius, layers):
        return {layer: list(self.objects.get(layer.name, [])) for layer in layers}


def ego_to_global(ego, x, y):
    return (ego[0] + math.cos(ego[2]) * x - math.sin(ego[2]) * y, ego[1] + math.sin(ego[2]) * x + math.cos(ego[2]) * y)


def duck_scene():
    """4 history + 8 future frames; the ego drives 2 m per frame along global +y from (100, 50)."""
    heading = math.pi / 2
    frames = []
    for index in range(12):
        pose = np.array([100.0, 50.0 + 2.0 * (index - 3), heading])
        frames.append(
            SimpleNamespace(
                ego_status=SimpleNamespace(ego_pose=pose),
                annotations=SimpleNamespace(
                    boxes=np.array([[10.1, -5.1, 0.5, 4.0, 2.0, 1.5, 0.0]], dtype=np.float32),
                    names=["vehicle"],
                ),
            )
        )
    current = frames[3].ego_status.ego_pose
    lane_local = [(4.1, -1.9), (8.1, -1.9), (8.1, 2.1), (4.1, 2.1)]
    lane = SimpleNamespace(
        polygon=Polygon([ego_to_global(current, x, y) for x, y in lane_local]),
        baseline_path=SimpleNamespace(
            linestring=LineString([ego_to_global(current, -20.1, 0.1), ego_to_global(current, -10.1, 0.1)])
        ),
    )
    return SimpleNamespace(
        scene_metadata=SimpleNamespace(num_history_frames=4, num_future_frames=8),
        map_api=DuckMap({"LANE": [lane]}),
        frames=frames,
    )


def test_target_builder_on_duck_scene():
    targets = GMFTargetBuilder().compute_targets(duck_scene())
    assert set(targets) == {"trajectory", "agent_states", "agent_labels", "bev_semantic_map"}
    expected_trajectory = np.stack([2.0 * np.arange(1, 9), np.zeros(8), np.zeros(8)], axis=1)
    np.testing.assert_allclose(targets["trajectory"].numpy(), expected_trajectory, atol=1e-5)
    assert targets["trajectory"].dtype == torch.float32
    assert targets["agent_states"].shape == (30, 5) and targets["agent_labels"].dtype == torch.bool
    np.testing.assert_array_equal(targets["agent_states"][0].numpy(), np.float32([10.1, -5.1, 0.0, 4.0, 2.0]))
    assert targets["agent_labels"].sum() == 1
    bev = targets["bev_semantic_map"]
    assert bev.shape == (128, 256) and bev.dtype == torch.int64
    assert (bev[16:33, 120:137] == BEV_ROAD).all() and (bev == BEV_ROAD).sum() == 17 * 17
    assert (bev[32:49, 103:112] == BEV_VEHICLES).all() and (bev == BEV_VEHICLES).sum() == 17 * 9


def test_future_poses_prefers_scene_method_and_checks_length():
    calls = []
    scene = SimpleNamespace(
        get_future_trajectory=lambda num_trajectory_frames: calls.append(num_trajectory_frames)
        or SimpleNamespace(poses=np.ones((num_trajectory_frames, 3)))
    )
    np.testing.assert_array_equal(future_poses_of_scene(scene, 8), np.ones((8, 3)))
    assert calls == [8]
    short = duck_scene()
    short.frames = short.frames[:10]
    with pytest.raises(ValueError, match="future frames"):
        future_poses_of_scene(short, 8)


def test_target_builder_respects_config():
    config = TargetConfig(num_trajectory_poses=4, max_agents=3)
    targets = GMFTargetBuilder(config).compute_targets(duck_scene())
    assert targets["trajectory"].shape == (4, 3) and targets["agent_states"].shape == (3, 5)


# ---------------------------------------------------------------- NAVSIM agreement


def _navsim_cameras(images):
    from navsim.common.dataclasses import Camera, Cameras

    return Cameras(**{name: Camera(image=images.get(name)) for name in CAMERA_NAMES})


@pytest.mark.navsim
def test_builders_subclass_navsim_bases():
    pytest.importorskip("navsim")
    from navsim.planning.training.abstract_feature_target_builder import (
        AbstractFeatureBuilder as NavsimFeatureBuilder,
    )
    from navsim.planning.training.abstract_feature_target_builder import (
        AbstractTargetBuilder as NavsimTargetBuilder,
    )

    assert isinstance(GMFFeatureBuilder(small_feature_config()), NavsimFeatureBuilder)
    assert isinstance(GMFTargetBuilder(), NavsimTargetBuilder)


@pytest.mark.navsim
def test_feature_builder_matches_navsim_transfuser_with_histogram_lidar():
    pytest.importorskip("navsim")
    from navsim.agents.transfuser.transfuser_config import TransfuserConfig
    from navsim.agents.transfuser.transfuser_features import TransfuserFeatureBuilder
    from navsim.common.dataclasses import AgentInput, EgoStatus, Lidar

    rng = np.random.default_rng(11)
    cameras, lidars, statuses = [], [], []
    for frame in range(4):
        images = {name: rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8) for name in ("cam_l0", "cam_f0", "cam_r0")}
        cameras.append(_navsim_cameras(images if frame == 3 else {}))
        cloud = lidar_pc(frame, 5000) * np.float32(3.0)
        lidars.append(Lidar(cloud if frame == 3 else None))
        statuses.append(
            EgoStatus(
                ego_pose=rng.normal(size=3),
                ego_velocity=rng.normal(size=2).astype(np.float32),
                ego_acceleration=rng.normal(size=2).astype(np.float32),
                driving_command=np.array([0, 1, 0, 0]),
            )
        )
    agent_input = AgentInput(ego_statuses=statuses, cameras=cameras, lidars=lidars)
    reference = TransfuserFeatureBuilder(TransfuserConfig()).compute_features(agent_input)
    layout = FeatureConfig(pillars=PillarConfig(kind="histogram"), storage=transfuser_layout())
    ours = GMFFeatureBuilder(layout).compute_features(agent_input)
    # The default (uint8 camera) decodes to TransFuser's float32 camera bit for bit.
    compact = GMFFeatureBuilder(FeatureConfig(pillars=PillarConfig(kind="histogram"))).compute_features(agent_input)
    assert compact["camera_feature"].dtype == torch.uint8
    np.testing.assert_array_equal(decode_features(compact)["camera_feature"].numpy(), reference["camera_feature"].numpy())
    assert set(ours) == set(reference)
    for key in reference:
        assert ours[key].shape == reference[key].shape, key
        np.testing.assert_array_equal(ours[key].numpy(), reference[key].numpy(), err_msg=key)


def _navsim_scene(seed):
    from navsim.common.dataclasses import Annotations, EgoStatus, Frame, Lidar, Scene, SceneMetadata

    rng = np.random.default_rng(seed)
    kinds = ["vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object"]
    ego_poses = np.cumsum(rng.normal(scale=(1.5, 1.5, 0.1), size=(12, 3)), axis=0) + np.array([300.0, -200.0, 1.0])
    current = ego_poses[3]
    frames = []
    for index in range(12):
        num = 35
        boxes = np.concatenate(
            [rng.uniform(-40, 40, (num, 2)), rng.uniform(0, 2, (num, 1)), rng.uniform(0.3, 6, (num, 1)),
             rng.uniform(0.3, 3, (num, 1)), rng.uniform(0.5, 3, (num, 1)), rng.uniform(-3.1, 3.1, (num, 1))],
            axis=1,
        ).astype(np.float32)
        names = [kinds[i] for i in rng.integers(0, len(kinds), num)]
        annotations = Annotations(
            boxes=boxes,
            names=names,
            velocity_3d=np.zeros((num, 3), dtype=np.float32),
            instance_tokens=[f"i{i}" for i in range(num)],
            track_tokens=[f"t{i}" for i in range(num)],
        )
        frames.append(
            Frame(
                token=f"frame{index}",
                timestamp=index * 500_000,
                roadblock_ids=["r"],
                traffic_lights=[],
                annotations=annotations,
                ego_status=EgoStatus(
                    ego_pose=ego_poses[index],
                    ego_velocity=np.zeros(2, dtype=np.float32),
                    ego_acceleration=np.zeros(2, dtype=np.float32),
                    driving_command=np.array([1, 0, 0, 0]),
                    in_global_frame=True,
                ),
                lidar=Lidar(),
                cameras=_navsim_cameras({}),
            )
        )
    objects = {}
    for layer in ("LANE", "INTERSECTION", "WALKWAYS", "LANE_CONNECTOR"):
        items = []
        for _ in range(5):
            cx, cy = rng.uniform(-30, 30, 2)
            half_l, half_w, angle = rng.uniform(3, 15), rng.uniform(1, 3), rng.uniform(0, math.pi)
            direction = np.array([math.cos(angle), math.sin(angle)])
            normal = np.array([-direction[1], direction[0]])
            local = [np.array([cx, cy]) + sx * half_l * direction + sy * half_w * normal
                     for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
            baseline = [np.array([cx, cy]) - half_l * direction, np.array([cx, cy]) + half_l * direction]
            items.append(
                SimpleNamespace(
                    polygon=Polygon([ego_to_global(current, *point) for point in local]),
                    baseline_path=SimpleNamespace(linestring=LineString([ego_to_global(current, *p) for p in baseline])),
                )
            )
        objects[layer] = items
    metadata = SceneMetadata(
        log_name="log", scene_token="scene", map_name="us-nv-las-vegas-strip", initial_token="frame0",
        num_history_frames=4, num_future_frames=8,
    )
    return Scene(scene_metadata=metadata, map_api=DuckMap(objects), frames=frames)


@pytest.mark.navsim
@pytest.mark.parametrize("seed", [0, 1])
def test_target_builder_matches_navsim_transfuser(seed):
    pytest.importorskip("navsim")
    from navsim.agents.transfuser.transfuser_config import TransfuserConfig
    from navsim.agents.transfuser.transfuser_features import TransfuserTargetBuilder

    scene = _navsim_scene(seed)
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    config = TransfuserConfig()
    if "trajectory_sampling" in inspect.signature(TransfuserTargetBuilder.__init__).parameters:
        sampling = TrajectorySampling(time_horizon=4, interval_length=0.5)
        reference_builder = TransfuserTargetBuilder(sampling, config)
    else:
        reference_builder = TransfuserTargetBuilder(config)
    reference = reference_builder.compute_targets(scene)
    ours = GMFTargetBuilder().compute_targets(scene)
    assert set(ours) == set(reference)
    # NAVSIM keeps the trajectory in float64 and the BEV map as float; ours are float32 / int64.
    np.testing.assert_array_equal(ours["trajectory"].numpy(), reference["trajectory"].numpy().astype(np.float32))
    np.testing.assert_array_equal(ours["agent_states"].numpy(), reference["agent_states"].numpy())
    np.testing.assert_array_equal(ours["agent_labels"].numpy(), reference["agent_labels"].numpy())
    np.testing.assert_array_equal(ours["bev_semantic_map"].numpy(), reference["bev_semantic_map"].numpy().astype(np.int64))
    assert len(np.unique(ours["bev_semantic_map"].numpy())) >= 5
    # The duck scene without get_future_trajectory gives the same trajectory from the raw frames.
    duck = SimpleNamespace(scene_metadata=scene.scene_metadata, map_api=scene.map_api, frames=scene.frames)
    np.testing.assert_allclose(GMFTargetBuilder().compute_targets(duck)["trajectory"].numpy(),
                               ours["trajectory"].numpy(), atol=1e-6)
