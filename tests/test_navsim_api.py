"""The NAVSIM boundary: stand-ins, version helpers, and (with NAVSIM) the real classes."""

from __future__ import annotations

import inspect
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from navsim_gmf import navsim_api as api

PACKAGE_ROOT = Path(api.__file__).resolve().parent
NAVSIM_IMPORT = re.compile(r"^\s*(from|import)\s+(navsim|nuplan)\b", re.MULTILINE)


def test_only_navsim_api_imports_navsim_or_nuplan():
    offenders = [
        str(path.relative_to(PACKAGE_ROOT))
        for path in PACKAGE_ROOT.rglob("*.py")
        if path.name != "navsim_api.py" and NAVSIM_IMPORT.search(path.read_text(encoding="utf-8"))
    ]
    assert offenders == []


def test_availability_flags_are_consistent():
    if api.NAVSIM_AVAILABLE:
        assert api.NAVSIM_VERSION in (api.VERSION_V1, api.VERSION_V2)
        assert api.NAVSIM_IMPORT_ERROR is None
    else:
        assert api.NAVSIM_VERSION is None
        assert api.NAVSIM_IMPORT_ERROR
        assert api.AbstractAgent is api._StandInAbstractAgent
        assert api.Trajectory is api._StandInTrajectory


def test_standin_trajectory_sampling_derives_the_missing_field():
    sampling = api._StandInTrajectorySampling(time_horizon=4, interval_length=0.5)
    assert sampling.num_poses == 8 and sampling.step_time == 0.5
    assert api._StandInTrajectorySampling(num_poses=10, interval_length=0.1).time_horizon == pytest.approx(1.0)
    assert api._StandInTrajectorySampling(num_poses=8, time_horizon=4.0).interval_length == 0.5
    with pytest.raises(ValueError, match="two of"):
        api._StandInTrajectorySampling(num_poses=8)
    with pytest.raises(ValueError, match="multiple"):
        api._StandInTrajectorySampling(time_horizon=4.0, interval_length=0.3)
    with pytest.raises(ValueError, match="num_poses"):
        api._StandInTrajectorySampling(num_poses=7, time_horizon=4.0, interval_length=0.5)


def test_standin_trajectory_checks_poses_against_sampling():
    api._StandInTrajectory(np.zeros((8, 3)))
    with pytest.raises(ValueError, match="num_poses"):
        api._StandInTrajectory(np.zeros((6, 3)))
    with pytest.raises(ValueError, match=r"\(num_poses, 3\)"):
        api._StandInTrajectory(np.zeros((8, 2)))


def test_standin_sensor_config_methods():
    config = api._StandInSensorConfig.build_all_sensors(include=[3])
    assert config.get_sensors_at_iteration(3) == list(api.CAMERA_NAMES) + ["lidar_pc"]
    assert config.get_sensors_at_iteration(2) == []
    assert api._StandInSensorConfig.build_no_sensors().get_sensors_at_iteration(3) == []


def test_make_trajectory_returns_float32_numpy_poses():
    poses = torch.arange(24, dtype=torch.float64).reshape(8, 3)
    trajectory = api.make_trajectory(poses)
    assert isinstance(trajectory, api.Trajectory)
    assert isinstance(trajectory.poses, np.ndarray) and trajectory.poses.dtype == np.float32
    np.testing.assert_array_equal(trajectory.poses, poses.numpy().astype(np.float32))
    assert trajectory.trajectory_sampling.num_poses == 8


def test_make_trajectory_with_sampling_and_errors():
    sampling = api.TrajectorySampling(num_poses=10, interval_length=0.1)
    trajectory = api.make_trajectory(np.zeros((10, 3)), sampling)
    assert trajectory.trajectory_sampling.num_poses == 10
    with pytest.raises(ValueError, match="10"):
        api.make_trajectory(np.zeros((8, 3)), sampling)
    with pytest.raises(ValueError, match=r"\(num_poses, 3\)"):
        api.make_trajectory(np.zeros((8, 4)))


def test_build_sensor_config_loads_only_the_named_sensors_at_one_index():
    config = api.build_sensor_config(("cam_l0", "cam_f0", "cam_r0"), lidar=True, history_index=3)
    assert isinstance(config, api.SensorConfig)
    assert config.get_sensors_at_iteration(3) == ["cam_f0", "cam_l0", "cam_r0", "lidar_pc"]
    assert config.get_sensors_at_iteration(0) == []
    camera_only = api.build_sensor_config(("cam_f0",), lidar=False, history_index=0)
    assert camera_only.get_sensors_at_iteration(0) == ["cam_f0"] and camera_only.lidar_pc is False
    with pytest.raises(ValueError, match="cam_x9"):
        api.build_sensor_config(("cam_x9",), lidar=False, history_index=3)
    with pytest.raises(ValueError, match="history_index"):
        api.build_sensor_config(("cam_f0",), lidar=False, history_index=-1)


def test_abstract_agent_init_kwargs_follow_the_version():
    sampling = api.TrajectorySampling(time_horizon=4, interval_length=0.5)
    kwargs = api.abstract_agent_init_kwargs(sampling)
    if api.NAVSIM_VERSION == api.VERSION_V1:
        assert kwargs == {}
    else:
        assert kwargs == {"trajectory_sampling": sampling}
    assert "trajectory_sampling" in api.abstract_agent_init_kwargs(None) or api.NAVSIM_VERSION == api.VERSION_V1


class _ConstantBuilder:
    def get_unique_name(self):
        return "constant"

    def compute_features(self, agent_input):
        return {"x": torch.full((3,), float(agent_input))}


class _TinyAgent(api._StandInAbstractAgent):
    def __init__(self):
        super().__init__(trajectory_sampling=api._StandInTrajectorySampling(num_poses=4, interval_length=0.5))
        self.scale = torch.nn.Parameter(torch.ones(()))
        self.seen_shape = None

    def name(self):
        return "tiny"

    def get_sensor_config(self):
        return api._StandInSensorConfig.build_no_sensors()

    def initialize(self):
        pass

    def get_feature_builders(self):
        return [_ConstantBuilder()]

    def forward(self, features):
        self.seen_shape = tuple(features["x"].shape)
        return {"trajectory": self.scale * features["x"].sum() * torch.ones(1, 4, 3)}


def test_standin_agent_compute_trajectory_batches_and_runs_without_grad():
    agent = _TinyAgent()
    assert isinstance(agent, torch.nn.Module)
    agent.train()
    trajectory = agent.compute_trajectory(2.0)
    assert not agent.training and agent.seen_shape == (1, 3)
    np.testing.assert_array_equal(trajectory.poses, np.full((4, 3), 6.0, dtype=np.float32))
    assert trajectory.trajectory_sampling.num_poses == 4


def test_semantic_map_layer_standin_mirrors_nuplan_names():
    names = [member.name for member in api._StandInSemanticMapLayer]
    assert names[:2] == ["LANE", "INTERSECTION"] and "LANE_CONNECTOR" in names and "WALKWAYS" in names
    assert [member.name for member in api.SemanticMapLayer] == names
    assert [int(member) for member in api.SemanticMapLayer] == [int(m) for m in api._StandInSemanticMapLayer]


def test_make_point_has_x_and_y():
    point = api.make_point(1.5, -2.0)
    assert (point.x, point.y) == (1.5, -2.0)


# ---------------------------------------------------------------- with NAVSIM


@pytest.mark.navsim
def test_real_navsim_classes_and_version_detection():
    pytest.importorskip("navsim")
    from navsim.agents.abstract_agent import AbstractAgent
    from navsim.common.dataclasses import SensorConfig, Trajectory
    from navsim.planning.training.abstract_feature_target_builder import (
        AbstractFeatureBuilder,
        AbstractTargetBuilder,
    )
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer

    assert api.NAVSIM_AVAILABLE
    assert api.AbstractAgent is AbstractAgent
    assert api.AbstractFeatureBuilder is AbstractFeatureBuilder
    assert api.AbstractTargetBuilder is AbstractTargetBuilder
    assert api.SensorConfig is SensorConfig and api.Trajectory is Trajectory
    assert api.SemanticMapLayer is SemanticMapLayer
    has_sampling = "trajectory_sampling" in inspect.signature(AbstractAgent.__init__).parameters
    assert api.NAVSIM_VERSION == (api.VERSION_V2 if has_sampling else api.VERSION_V1)


@pytest.mark.navsim
def test_navsim_trajectory_pickles_without_torch_objects():
    pytest.importorskip("navsim")
    trajectory = api.make_trajectory(torch.ones(8, 3))
    restored = pickle.loads(pickle.dumps(trajectory))
    assert type(restored).__module__ == "navsim.common.dataclasses"
    assert type(restored.poses) is np.ndarray
    np.testing.assert_array_equal(restored.poses, np.ones((8, 3), dtype=np.float32))


@pytest.mark.navsim
def test_abstract_agent_init_kwargs_construct_navsim_agents():
    pytest.importorskip("navsim")

    class Minimal(api.AbstractAgent):
        def __init__(self):
            super().__init__(**api.abstract_agent_init_kwargs(api.TrajectorySampling(time_horizon=4, interval_length=0.5)))

        def name(self):
            return "minimal"

        def get_sensor_config(self):
            return api.build_sensor_config(("cam_f0",), lidar=True, history_index=3)

        def initialize(self):
            pass

    agent = Minimal()
    assert agent.requires_scene is False
    assert agent.get_sensor_config().get_sensors_at_iteration(3) == ["cam_f0", "lidar_pc"]


def test_split_helpers_need_navsim():
    if api.NAVSIM_AVAILABLE:
        pytest.skip("NAVSIM is installed")
    with pytest.raises(RuntimeError, match="NAVSIM"):
        api.split_tokens("navtest", Path("."))


@pytest.mark.navsim
def test_split_tokens_apply_navsims_scene_filter(tmp_path):
    pytest.importorskip("navsim")
    scene_filter = api.split_scene_filter("navtest")
    assert len(scene_filter.tokens) == 12146 and scene_filter.num_history_frames == 4
    wanted_token = scene_filter.tokens[0]
    frames = [{"token": f"other{i}", "roadblock_ids": ["r"]} for i in range(scene_filter.num_frames)]
    frames[scene_filter.num_history_frames - 1]["token"] = wanted_token
    (tmp_path / f"{scene_filter.log_names[0]}.pkl").write_bytes(pickle.dumps(frames))
    # A log outside the split's log list is ignored even when it holds a split token.
    (tmp_path / "not_a_navtest_log.pkl").write_bytes(pickle.dumps(frames))
    assert api.split_tokens("navtest", tmp_path) == [wanted_token]
    with pytest.raises(ValueError, match="navtset"):
        api.split_tokens("navtset", tmp_path)
    with pytest.raises(ValueError, match="does not exist"):
        api.split_tokens("navtest", tmp_path / "missing")


@pytest.mark.navsim
def test_navtest_tokens_come_from_the_scene_filter_without_data(monkeypatch):
    pytest.importorskip("navsim")
    monkeypatch.delenv("OPENSCENE_DATA_ROOT", raising=False)
    tokens = api.split_tokens("navtest")
    assert len(tokens) == 12146 and len(set(tokens)) == len(tokens)  # NAVSIM's navtest size
