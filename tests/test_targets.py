"""Targets: trajectory, agent boxes and TransFuser's BEV semantic map on hand-made inputs."""

from __future__ import annotations

import enum
import inspect
import math
from types import SimpleNamespace

import numpy as np
import pytest
from shapely.geometry import LineString, Polygon

from navsim_gmf.features.targets import (
    BEV_CENTERLINE,
    BEV_PEDESTRIANS,
    BEV_ROAD,
    BEV_STATIC_OBJECTS,
    BEV_VEHICLES,
    BEV_WALKWAYS,
    TargetConfig,
    agent_targets,
    bev_pixel_to_ego,
    bev_semantic_target,
    box_corners,
    relative_poses,
    trajectory_target,
)
from navsim_gmf.navsim_api import SemanticMapLayer


class DuckMap:
    """get_proximal_map_objects over a dict {layer name: [objects]} (global frame), recording calls."""

    def __init__(self, objects_by_layer_name, key_enum=None):
        self.objects = objects_by_layer_name
        self.key_enum = key_enum
        self.calls = []

    def get_proximal_map_objects(self, point, radius, layers):
        self.calls.append((point.x, point.y, radius, [layer.name for layer in layers]))
        result = {}
        for layer in layers:
            key = self.key_enum[layer.name] if self.key_enum is not None else layer
            result[key] = list(self.objects.get(layer.name, []))
        return result


def map_object(polygon_coords=None, baseline_coords=None):
    fields = {}
    if polygon_coords is not None:
        fields["polygon"] = Polygon(polygon_coords)
    if baseline_coords is not None:
        fields["baseline_path"] = SimpleNamespace(linestring=LineString(baseline_coords))
    return SimpleNamespace(**fields)


BEHIND_BASELINE = [(-20.1, 0.1), (-10.1, 0.1)]


def to_global(ego_pose, local_points):
    """Ego-frame points -> global points for an ego at (x, y, heading)."""
    x0, y0, heading = ego_pose
    cos_h, sin_h = math.cos(heading), math.sin(heading)
    return [(x0 + cos_h * x - sin_h * y, y0 + sin_h * x + cos_h * y) for x, y in local_points]


def box(x, y, length, width, heading=0.0, z=0.5, height=1.5):
    return [x, y, z, length, width, height, heading]


# ---------------------------------------------------------------- trajectory


def test_trajectory_target_is_float32_copy_of_poses():
    poses = np.arange(24, dtype=np.float64).reshape(8, 3) / 7.0
    target = trajectory_target(poses)
    assert target.dtype == np.float32
    np.testing.assert_array_equal(target, poses.astype(np.float32))


@pytest.mark.parametrize("shape", [(7, 3), (8, 2), (8,)])
def test_trajectory_target_rejects_wrong_shape(shape):
    with pytest.raises(ValueError, match="future_poses"):
        trajectory_target(np.zeros(shape))


def test_trajectory_target_rejects_nan():
    poses = np.zeros((8, 3))
    poses[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        trajectory_target(poses)


def test_relative_poses_rotates_translates_and_wraps_heading():
    origin = np.array([10.0, 5.0, math.pi / 2])
    poses = np.array([[10.0, 7.0, math.pi / 2], [9.0, 5.0, math.pi / 2 + 3.0], [10.0, 5.0, -math.pi]])
    local = relative_poses(origin, poses)
    # The ego faces global +y: global +y is straight ahead and global -x is the ego's left (+y).
    np.testing.assert_allclose(local[0], [2.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(local[1, :2], [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(local[1, 2], 3.0, atol=1e-12)
    # -pi - pi/2 = -3 pi / 2 wraps to +pi / 2.
    np.testing.assert_allclose(local[2], [0.0, 0.0, math.pi / 2], atol=1e-12)


# ---------------------------------------------------------------- agents


def test_agent_targets_keep_nearest_vehicles_in_range_sorted_and_padded():
    boxes = np.array(
        [
            box(10.0, 0.0, 4.0, 2.0, heading=0.1),  # vehicle, d = 10
            box(1.0, 1.0, 1.0, 1.0),  # pedestrian: filtered by name
            box(-3.0, 4.0, 4.5, 1.9, heading=-0.2),  # vehicle, d = 5
            box(32.0, -32.0, 4.0, 2.0),  # vehicle on the inclusive corner, d = 45.25
            box(32.5, 0.0, 4.0, 2.0),  # vehicle outside x: filtered
            box(0.0, -33.0, 4.0, 2.0),  # vehicle outside y: filtered
            box(0.0, 7.0, 5.0, 2.2, heading=3.0),  # vehicle, d = 7
        ]
    )
    names = ["vehicle", "pedestrian", "vehicle", "vehicle", "vehicle", "vehicle", "vehicle"]
    states, labels = agent_targets(boxes, names)
    assert states.shape == (30, 5) and states.dtype == np.float32
    assert labels.shape == (30,) and labels.dtype == np.bool_
    expected = np.array(
        [
            [-3.0, 4.0, -0.2, 4.5, 1.9],
            [0.0, 7.0, 3.0, 5.0, 2.2],
            [10.0, 0.0, 0.1, 4.0, 2.0],
            [32.0, -32.0, 0.0, 4.0, 2.0],
        ],
        dtype=np.float32,
    )
    np.testing.assert_array_equal(states[:4], expected)
    np.testing.assert_array_equal(states[4:], 0.0)
    np.testing.assert_array_equal(labels, [True] * 4 + [False] * 26)


def test_agent_targets_truncate_to_max_agents_keeping_the_nearest():
    distances = np.arange(40, 0, -1) * 0.5  # 20 m down to 0.5 m
    boxes = np.array([box(d, 0.0, 4.0, 2.0) for d in distances])
    config = TargetConfig(max_agents=5)
    states, labels = agent_targets(boxes, ["vehicle"] * 40, config)
    np.testing.assert_array_equal(states[:, 0], [0.5, 1.0, 1.5, 2.0, 2.5])
    assert labels.all()


def test_agent_targets_empty_inputs_give_all_padding():
    states, labels = agent_targets(np.zeros((0, 7)), [])
    assert not labels.any() and not states.any()
    states, labels = agent_targets(np.array([box(1.0, 1.0, 1.0, 1.0)]), ["pedestrian"])
    assert not labels.any()


def test_agent_targets_reject_bad_boxes():
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        agent_targets(np.zeros((2, 6)), ["vehicle", "vehicle"])
    with pytest.raises(ValueError, match="names"):
        agent_targets(np.zeros((2, 7)), ["vehicle"])


# ---------------------------------------------------------------- BEV semantic map


def test_bev_lane_polygon_and_vehicle_box_land_on_expected_cells():
    ego = (0.0, 0.0, 0.0)
    # Its baseline lies behind the ego, outside the front-half grid, so it draws nothing.
    lane = map_object([(4.1, -1.9), (8.1, -1.9), (8.1, 2.1), (4.1, 2.1)], BEHIND_BASELINE)
    duck = DuckMap({"LANE": [lane]})
    boxes = np.array([box(10.1, -5.1, 4.0, 2.0)])
    bev = bev_semantic_target(duck, ego, boxes, ["vehicle"])
    assert bev.shape == (128, 256) and bev.dtype == np.int64
    # x 4.1..8.1 m -> rows 16..32; y -1.9..2.1 m -> columns 120..136 (0.25 m, column 128 = y 0).
    expected_road = np.zeros((128, 256), dtype=bool)
    expected_road[16:33, 120:137] = True
    np.testing.assert_array_equal(bev == BEV_ROAD, expected_road)
    # The box spans x 8.1..12.1 (rows 32..48) and y -6.1..-4.1 (columns 103..111: right of the ego).
    expected_vehicle = np.zeros((128, 256), dtype=bool)
    expected_vehicle[32:49, 103:112] = True
    np.testing.assert_array_equal(bev == BEV_VEHICLES, expected_vehicle)
    assert set(np.unique(bev)) == {0, BEV_ROAD, BEV_VEHICLES}


def test_bev_orientation_under_rotated_and_translated_ego():
    # Ego at (100, 50) facing global +y: a lane 10 m ahead and 5 m to the left must land at
    # row 40 (x = 10 m) and column 148 (y = +5 m), whatever the global pose.
    ego = (100.0, 50.0, math.pi / 2)
    square = [(10.1, 5.1), (11.1, 5.1), (11.1, 6.1), (10.1, 6.1)]
    duck = DuckMap({"LANE": [map_object(to_global(ego, square), to_global(ego, BEHIND_BASELINE))]})
    bev = bev_semantic_target(duck, ego, np.zeros((0, 7)), [])
    rows, cols = np.nonzero(bev == BEV_ROAD)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (40, 44, 148, 152)
    assert duck.calls[0][:3] == (100.0, 50.0, 32.0)
    assert bev_pixel_to_ego(40, 148) == (10.0, 5.0)


def test_bev_objects_behind_the_ego_are_not_drawn():
    ego = (0.0, 0.0, 0.0)
    behind = map_object([(-8.1, -1.9), (-4.1, -1.9), (-4.1, 2.1), (-8.1, 2.1)])
    bev = bev_semantic_target(DuckMap({"WALKWAYS": [behind]}), ego, np.zeros((0, 7)), [])
    assert not bev.any()


def test_bev_class_order_later_classes_overwrite_and_centerline_is_two_pixels():
    ego = (0.0, 0.0, 0.0)
    lane = map_object(
        [(0.1, -4.1), (20.1, -4.1), (20.1, 4.1), (0.1, 4.1)], baseline_coords=[(0.1, 0.1), (20.1, 0.1)]
    )
    walkway = map_object([(0.1, 6.1), (20.1, 6.1), (20.1, 8.1), (0.1, 8.1)])
    duck = DuckMap({"LANE": [lane], "WALKWAYS": [walkway]})
    boxes = np.array(
        [
            box(15.1, 2.1, 1.0, 1.0),  # pedestrian on the lane
            box(5.1, 7.1, 0.5, 0.5),  # traffic cone on the walkway
            box(10.1, -2.1, 2.0, 1.0),  # bicycle: no class, the road stays visible
        ]
    )
    bev = bev_semantic_target(duck, ego, boxes, ["pedestrian", "traffic_cone", "bicycle"])
    # Centerline y = 0.1 m -> column 128; thickness 2 -> columns 127..129, over the road.
    assert (bev[40, 127:130] == BEV_CENTERLINE).all()
    assert bev[40, 126] == BEV_ROAD and bev[40, 130] == BEV_ROAD
    assert bev[40, 128 + 28] == BEV_WALKWAYS  # y = 7 m
    assert bev[60, 128 + 8] == BEV_PEDESTRIANS  # x = 15 m, y = 2 m
    assert bev[20, 128 + 28] == BEV_STATIC_OBJECTS  # x = 5 m, y = 7 m
    assert bev[40, 128 - 8] == BEV_ROAD  # the bicycle at x = 10, y = -2 is not drawn
    assert BEV_VEHICLES not in bev


def test_bev_matches_layers_by_name_with_another_enum():
    class OtherLayers(enum.Enum):
        LANE = "lane"
        INTERSECTION = "intersection"
        WALKWAYS = "walkways"
        LANE_CONNECTOR = "lane_connector"

    ego = (0.0, 0.0, 0.0)
    lane = map_object([(4.1, -1.9), (8.1, -1.9), (8.1, 2.1), (4.1, 2.1)])
    bev = bev_semantic_target(DuckMap({"INTERSECTION": [lane]}, OtherLayers), ego, np.zeros((0, 7)), [])
    assert (bev == BEV_ROAD).sum() == 17 * 17


def test_bev_queries_the_configured_layers_in_class_order():
    duck = DuckMap({})
    bev_semantic_target(duck, (1.0, 2.0, 0.3), np.zeros((0, 7)), [])
    assert [call[3] for call in duck.calls] == [
        ["LANE", "INTERSECTION"],
        ["WALKWAYS"],
        ["LANE", "LANE_CONNECTOR"],
    ]
    assert all(call[:3] == (1.0, 2.0, 32.0) for call in duck.calls)


def test_bev_errors():
    with pytest.raises(ValueError, match="map_api"):
        bev_semantic_target(None, (0.0, 0.0, 0.0), np.zeros((0, 7)), [])

    class MissingLayer:
        def get_proximal_map_objects(self, point, radius, layers):
            return {}

    with pytest.raises(ValueError, match="LANE"):
        bev_semantic_target(MissingLayer(), (0.0, 0.0, 0.0), np.zeros((0, 7)), [])
    with pytest.raises(ValueError, match="ego_pose_global"):
        bev_semantic_target(DuckMap({}), (0.0, 0.0), np.zeros((0, 7)), [])


def test_box_corners_order_and_rotation():
    corners = box_corners(np.array(box(1.0, 2.0, 4.0, 2.0, heading=math.pi / 2)))
    # Front-left, rear-left, rear-right, front-right, closed: facing +y, left is -x.
    np.testing.assert_allclose(
        corners, [(0.0, 4.0), (0.0, 0.0), (2.0, 0.0), (2.0, 4.0), (0.0, 4.0)], atol=1e-12
    )


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"max_agents": 0}, "max_agents"),
        ({"bev_pixel_size": 0.0}, "bev_pixel_size"),
        ({"agent_x_min": -30.0, "agent_x_max": -40.0}, "agent_x_max"),
        ({"road_layers": ("LANES",)}, "road_layers"),
        ({"vehicle_names": "vehicle"}, "vehicle_names"),
    ],
)
def test_target_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        TargetConfig(**kwargs)


def test_semantic_layer_names_cover_the_config():
    for name in TargetConfig().road_layers + TargetConfig().centerline_layers:
        assert name in SemanticMapLayer.__members__


# ---------------------------------------------------------------- NAVSIM agreement


def _random_scene_content(seed):
    rng = np.random.default_rng(seed)
    kinds = ["vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object"]
    num = 40
    boxes = np.zeros((num, 7), dtype=np.float32)
    boxes[:, 0] = rng.uniform(-40, 40, num)
    boxes[:, 1] = rng.uniform(-40, 40, num)
    boxes[:, 2] = rng.uniform(0, 2, num)
    boxes[:, 3] = rng.uniform(0.3, 6, num)
    boxes[:, 4] = rng.uniform(0.3, 3, num)
    boxes[:, 5] = rng.uniform(0.5, 3, num)
    boxes[:, 6] = rng.uniform(-math.pi, math.pi, num)
    names = [kinds[i] for i in rng.integers(0, len(kinds), num)]
    ego = (rng.uniform(-500, 500), rng.uniform(-500, 500), rng.uniform(-math.pi, math.pi))
    objects = {}
    for layer in ("LANE", "INTERSECTION", "WALKWAYS", "LANE_CONNECTOR"):
        items = []
        for _ in range(6):
            cx, cy = rng.uniform(-30, 30, 2)
            angle = rng.uniform(0, 2 * math.pi)
            half_l, half_w = rng.uniform(2, 15), rng.uniform(1, 4)
            local = [
                (cx + sx * half_l * math.cos(angle) - sy * half_w * math.sin(angle),
                 cy + sx * half_l * math.sin(angle) + sy * half_w * math.cos(angle))
                for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))
            ]
            baseline = [(cx - half_l * math.cos(angle), cy - half_l * math.sin(angle)),
                        (cx, cy + 0.5), (cx + half_l * math.cos(angle), cy + half_l * math.sin(angle))]
            items.append(map_object(to_global(ego, local), to_global(ego, baseline)))
        objects[layer] = items
    return boxes, names, np.array(ego), objects


@pytest.mark.navsim
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_targets_match_navsim_transfuser(seed):
    pytest.importorskip("navsim")
    from navsim.agents.transfuser.transfuser_config import TransfuserConfig
    from navsim.agents.transfuser.transfuser_features import TransfuserTargetBuilder
    from navsim.common.dataclasses import Annotations
    from nuplan.common.actor_state.state_representation import StateSE2

    boxes, names, ego, objects = _random_scene_content(seed)
    annotations = Annotations(
        boxes=boxes,
        names=names,
        velocity_3d=np.zeros((len(names), 3), dtype=np.float32),
        instance_tokens=[str(i) for i in range(len(names))],
        track_tokens=[str(i) for i in range(len(names))],
    )
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    config = TransfuserConfig()
    if "trajectory_sampling" in inspect.signature(TransfuserTargetBuilder.__init__).parameters:
        sampling = TrajectorySampling(time_horizon=4, interval_length=0.5)
        reference = TransfuserTargetBuilder(sampling, config)
    else:
        reference = TransfuserTargetBuilder(config)
    ref_states, ref_labels = reference._compute_agent_targets(annotations)
    ref_bev = reference._compute_bev_semantic_map(annotations, DuckMap(objects), StateSE2(*ego))

    states, labels = agent_targets(boxes, names)
    np.testing.assert_array_equal(states, ref_states.numpy())
    np.testing.assert_array_equal(labels, ref_labels.numpy())
    bev = bev_semantic_target(DuckMap(objects), ego, boxes, names)
    assert len(np.unique(bev)) >= 5  # the random world really exercises most classes
    np.testing.assert_array_equal(bev, ref_bev.numpy().astype(np.int64))


@pytest.mark.navsim
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_box_corners_are_bit_identical_to_nuplan_oriented_box(dtype):
    pytest.importorskip("navsim")
    from nuplan.common.actor_state.oriented_box import OrientedBox
    from nuplan.common.actor_state.state_representation import StateSE2

    rng = np.random.default_rng(5)
    boxes = rng.uniform(-40, 40, (500, 7)).astype(dtype)
    boxes[:, 3:6] = np.abs(boxes[:, 3:6]) / 5
    for values in boxes:
        reference = OrientedBox(StateSE2(values[0], values[1], values[6]), values[3], values[4], values[5])
        expected = np.asarray(reference.geometry.exterior.coords)
        np.testing.assert_array_equal(box_corners(values.astype(np.float64), dtype), expected)
