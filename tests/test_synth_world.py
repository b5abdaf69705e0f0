"""Road network geometry and the expert of navsim_gmf.tools.synth."""

import numpy as np
import pytest

from navsim_gmf.tools.synth.roadmap import MapConfig, build_road_map
from navsim_gmf.tools.synth.world import (
    EGO_LENGTH_M, EGO_REAR_AXLE_TO_CENTER_M, ExpertConfig, WorldConfig, simulate_log,
)

QUIET = dict(num_vehicles=0, num_pedestrians=0, num_static_objects=0, lead_vehicle_probability=0.0,
             blocking_obstacle_probability=0.0)


@pytest.fixture(scope="module")
def road_map():
    return build_road_map(MapConfig(grid_size=(2, 2)))


@pytest.fixture(scope="module")
def straight_map():
    return build_road_map(MapConfig(grid_size=(3, 3), max_curve_amplitude_m=0.0))


def _local_end(sim):
    p0, p1 = sim.frames[0].ego_pose, sim.frames[-1].ego_pose
    c, s = np.cos(p0[2]), np.sin(p0[2])
    d = p1[:2] - p0[:2]
    return c * d[0] + s * d[1], -s * d[0] + c * d[1], float(np.angle(np.exp(1j * (p1[2] - p0[2]))))


def test_connectors_join_lanes_and_turn_radii(road_map):
    radii = {"left": [], "right": []}
    for c in road_map.connectors.values():
        exit_end = road_map.lanes[c.exit_lane_fid].baseline[-1]
        entry_start = road_map.lanes[c.entry_lane_fid].baseline[0]
        assert np.linalg.norm(c.baseline[0] - exit_end) < 0.02
        assert np.linalg.norm(c.baseline[-1] - entry_start) < 0.02
        if c.turn != "straight":
            chord = np.linalg.norm(c.baseline[-1] - c.baseline[0])
            radii[c.turn].append(chord / np.sqrt(2.0))  # quarter circle: chord = r * sqrt(2)
    np.testing.assert_allclose(radii["right"], 12.75, atol=1e-6)
    np.testing.assert_allclose(radii["left"], 19.75, atol=1e-6)
    # 2x2 grid: 4 intersections x 4 arms x (2 straight + 1 left + 1 right)
    assert len(road_map.connectors) == 4 * 4 * 4


def test_fids_unique_across_layers(road_map):
    fids = (list(road_map.lanes) + list(road_map.connectors) + list(road_map.lane_groups)
            + list(road_map.lane_group_connectors) + list(road_map.intersections) + list(road_map.boundaries)
            + list(road_map.walkways) + list(road_map.crosswalks) + list(road_map.stop_polygons)
            + list(road_map.road_segments) + list(road_map.generic_drivable_areas) + list(road_map.carpark_areas))
    assert len(fids) == len(set(fids))


def test_lane_groups_abut_intersections(road_map):
    for group in road_map.lane_groups.values():
        touching = [p for p in road_map.intersections.values() if p.distance(group.polygon) < 1e-6]
        assert touching, "lane group must touch an intersection (PDM's drivable-area check)"


@pytest.mark.parametrize("turn,sign", [("left", 1.0), ("right", -1.0)])
def test_expert_turns_as_commanded(road_map, turn, sign):
    sim = simulate_log(WorldConfig(map=road_map.config, **QUIET), 7, 16, road_map, forced_turn=turn)
    expected = {"left": [1, 0, 0, 0], "right": [0, 0, 1, 0]}[turn]
    assert sim.frames[0].driving_command.tolist() == expected
    x, y, dh = _local_end(sim)
    assert sign * y > 10.0 and sign * dh > 1.2


def test_expert_straight_keeps_heading(straight_map):
    sim = simulate_log(WorldConfig(map=straight_map.config, **QUIET), 7, 16, straight_map, forced_turn="straight")
    x, y, dh = _local_end(sim)
    assert sim.frames[0].driving_command.tolist() == [0, 1, 0, 0]
    assert x > 40.0 and abs(y) < 0.05 and abs(dh) < 0.01


def test_same_seed_same_log_and_different_seed_differs(road_map):
    config = WorldConfig(map=road_map.config)
    a, b = simulate_log(config, 3, 6, road_map), simulate_log(config, 3, 6, road_map)
    c = simulate_log(config, 4, 6, road_map)
    for fa, fb in zip(a.frames, b.frames):
        np.testing.assert_array_equal(fa.ego_pose, fb.ego_pose)
        np.testing.assert_array_equal(fa.boxes, fb.boxes)
        assert fa.track_tokens == fb.track_tokens
    assert not np.allclose(a.frames[-1].ego_pose, c.frames[-1].ego_pose)


def test_expert_stops_behind_stopping_lead(straight_map):
    lead = dict(QUIET, lead_vehicle_probability=1.0, lead_stops_probability=1.0)
    config = WorldConfig(map=straight_map.config, **lead)
    sim = simulate_log(config, 11, 30, straight_map)
    free = simulate_log(WorldConfig(map=straight_map.config, **QUIET), 11, 30, straight_map)
    np.testing.assert_array_equal(sim.frames[0].ego_pose, free.frames[0].ego_pose)  # same route and start
    progress = lambda s: np.linalg.norm(s.frames[-1].ego_pose[:2] - s.frames[0].ego_pose[:2])  # noqa: E731
    assert progress(sim) < progress(free) - 20.0
    assert sim.frames[-1].ego_velocity[0] < 0.5
    for frame in sim.frames:  # never overlaps the lead vehicle
        pose = frame.ego_pose
        centre = pose[:2] + EGO_REAR_AXLE_TO_CENTER_M * np.array([np.cos(pose[2]), np.sin(pose[2])])
        lead_box = frame.boxes[0]
        assert np.linalg.norm(lead_box[:2] - centre) > 0.5 * (EGO_LENGTH_M + lead_box[3])


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="lane_width_m"):
        MapConfig(lane_width_m=0.0)
    with pytest.raises(ValueError, match="time_headway_s"):
        ExpertConfig(time_headway_s=-1.0)
    with pytest.raises(ValueError, match="lead_vehicle_probability"):
        WorldConfig(lead_vehicle_probability=1.5)
    with pytest.raises(ValueError, match="forced_turn"):
        simulate_log(WorldConfig(), 0, 2, forced_turn="u-turn")
