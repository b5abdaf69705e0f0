"""Ego status feature: TransFuser's command | velocity | acceleration vector."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from navsim_gmf.features.status import (
    ACCELERATION_SLICE,
    DRIVING_COMMAND_SLICE,
    VELOCITY_SLICE,
    status_feature,
    status_feature_from_ego_status,
)


def test_concatenates_command_velocity_acceleration_in_order():
    feature = status_feature(np.array([0, 1, 0, 0]), np.array([5.5, -0.25]), np.array([0.75, 0.125]))
    assert feature.dtype == np.float32 and feature.shape == (8,)
    np.testing.assert_array_equal(feature, [0, 1, 0, 0, 5.5, -0.25, 0.75, 0.125])
    np.testing.assert_array_equal(feature[DRIVING_COMMAND_SLICE], [0, 1, 0, 0])
    np.testing.assert_array_equal(feature[VELOCITY_SLICE], [5.5, -0.25])
    np.testing.assert_array_equal(feature[ACCELERATION_SLICE], [0.75, 0.125])


def test_float64_inputs_round_to_float32_like_torch():
    velocity = np.array([1.0 / 3.0, 2.0 / 3.0])
    feature = status_feature([1, 0, 0, 0], velocity, [0.0, 0.0])
    np.testing.assert_array_equal(feature[VELOCITY_SLICE], velocity.astype(np.float32))


def test_from_ego_status_reads_navsim_attribute_names():
    ego = SimpleNamespace(
        ego_pose=np.zeros(3),
        ego_velocity=np.array([1.0, 2.0], dtype=np.float32),
        ego_acceleration=np.array([3.0, 4.0], dtype=np.float32),
        driving_command=np.array([0, 0, 1, 0]),
    )
    np.testing.assert_array_equal(status_feature_from_ego_status(ego), [0, 0, 1, 0, 1, 2, 3, 4])


@pytest.mark.parametrize(
    "args, name",
    [
        (([0, 1, 0], [0, 0], [0, 0]), "driving_command"),
        (([0, 1, 0, 0], [0, 0, 0], [0, 0]), "velocity"),
        (([0, 1, 0, 0], [0, 0], [[0, 0]]), "acceleration"),
        (([0, 1, 0, 0], [np.nan, 0], [0, 0]), "velocity"),
        (([0, 1, 0, 0], None, [0, 0]), "velocity"),
    ],
)
def test_bad_parts_are_named(args, name):
    with pytest.raises(ValueError, match=name):
        status_feature(*args)


def test_missing_attribute_is_named():
    with pytest.raises(ValueError, match="acceleration"):
        status_feature_from_ego_status(
            SimpleNamespace(driving_command=[1, 0, 0, 0], ego_velocity=[0.0, 0.0])
        )


@pytest.mark.navsim
def test_matches_navsim_transfuser_status_feature():
    pytest.importorskip("navsim")
    from navsim.agents.transfuser.transfuser_config import TransfuserConfig
    from navsim.agents.transfuser.transfuser_features import TransfuserFeatureBuilder
    from navsim.common.dataclasses import Camera, EgoStatus, Lidar

    rng = np.random.default_rng(0)
    ego = EgoStatus(
        ego_pose=rng.normal(size=3),
        ego_velocity=rng.normal(size=2).astype(np.float32),
        ego_acceleration=rng.normal(size=2),
        driving_command=np.array([0, 0, 0, 1]),
    )
    image = np.zeros((1080, 1920, 3), dtype=np.uint8)
    cameras = SimpleNamespace(cam_l0=Camera(image=image), cam_f0=Camera(image=image), cam_r0=Camera(image=image))
    agent_input = SimpleNamespace(
        ego_statuses=[ego], cameras=[cameras], lidars=[Lidar(rng.normal(size=(6, 10)).astype(np.float32))]
    )
    reference = TransfuserFeatureBuilder(TransfuserConfig()).compute_features(agent_input)["status_feature"]
    np.testing.assert_array_equal(status_feature_from_ego_status(ego), reference.numpy())
