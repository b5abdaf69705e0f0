"""A generated split: NAVSIM's on-disk format, the GPKG map contract, the standalone reader, NAVSIM itself."""

import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from navsim_gmf.tools.synth import generate_split, synth_main
from navsim_gmf.tools.synth.cameras import CAMERA_NAMES
from navsim_gmf.tools.synth.lidar import LidarConfig, decode_pcd
from navsim_gmf.tools.synth.nuplan_map import GpkgConfig, gpkg_path
from navsim_gmf.tools.synth.reader import SemanticMapLayer, SynthSceneLoader, absolute_to_relative_poses
from navsim_gmf.tools.synth.roadmap import MAP_LOCATION_EPSG, MapConfig
from navsim_gmf.tools.synth.world import WorldConfig
from navsim_gmf.tools.synth.writer import ANNOTATION_KEYS, FRAME_KEYS

FRAMES = 16
IMAGE = (72, 128)
LOCATION = "us-nv-las-vegas-strip"
WORLD = WorldConfig(map=MapConfig(grid_size=(2, 2)), num_vehicles=6, num_pedestrians=4, num_static_objects=3,
                    lead_vehicle_probability=1.0)
LIDAR = LidarConfig(num_beams=32, azimuth_resolution_deg=0.5)
GPKG = GpkgConfig(raster_resolution_m=2.0)
CAM_KEYS = {"data_path", "sensor2lidar_rotation", "sensor2lidar_translation", "cam_intrinsic", "distortion"}


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    return generate_split(root, "mini", 1, FRAMES, seed=5, image_size=IMAGE, world=WORLD, lidar=LIDAR, gpkg=GPKG)


@pytest.fixture(scope="module")
def frames(split):
    with open(split.logs_path / f"{split.log_names[0]}.pkl", "rb") as handle:
        return pickle.load(handle)


def _is_hex(token):
    return isinstance(token, str) and len(token) == 16 and all(c in "0123456789abcdef" for c in token)


def test_frame_dicts_have_exactly_navsim_keys(split, frames):
    assert len(frames) == FRAMES
    for index, frame in enumerate(frames):
        assert set(frame) == set(FRAME_KEYS)
        assert set(frame["anns"]) == set(ANNOTATION_KEYS)
        assert tuple(frame["cams"]) == CAMERA_NAMES
        assert all(set(cam) == CAM_KEYS for cam in frame["cams"].values())
        assert _is_hex(frame["token"]) and frame["roadblock_ids"] and frame["map_location"] == LOCATION
        assert frame["timestamp"] - frames[0]["timestamp"] == index * 500_000
        anns = frame["anns"]
        n = len(anns["gt_names"])
        assert anns["gt_boxes"].shape == (n, 7) and anns["gt_velocity_3d"].shape == (n, 3)
        assert all(_is_hex(t) and "red_light" not in t for t in anns["track_tokens"] + anns["instance_tokens"])
        assert np.asarray(frame["driving_command"]).sum() == 1
        np.testing.assert_allclose(np.linalg.norm(frame["ego2global_rotation"]), 1.0)
        assert (split.sensor_blobs_path / frame["lidar_path"]).is_file()
        assert all((split.sensor_blobs_path / cam["data_path"]).is_file() for cam in frame["cams"].values())
    assert len({f["token"] for f in frames}) == FRAMES


def test_boxes_are_in_the_ego_frame(frames):
    # a track seen in two frames: its ego-frame box moved back by the ego's own motion
    first, second = frames[0], frames[1]
    token = first["anns"]["track_tokens"][0]
    j = second["anns"]["track_tokens"].index(token)
    def to_global(frame, box):
        q = frame["ego2global_rotation"]
        yaw = np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
        c, s = np.cos(yaw), np.sin(yaw)
        t = frame["ego2global_translation"]
        return np.array([t[0] + c * box[0] - s * box[1], t[1] + s * box[0] + c * box[1]])
    g0 = to_global(first, first["anns"]["gt_boxes"][0])
    g1 = to_global(second, second["anns"]["gt_boxes"][j])
    v = first["anns"]["gt_velocity_3d"][0]
    speed = np.linalg.norm(v[:2])
    assert np.linalg.norm(g1 - g0) <= speed * 0.5 + 1.5 * 0.5 ** 2 + 0.2  # consistent with its own velocity


def test_reader_round_trip(split, frames):
    loader = SynthSceneLoader(split.out_root, "mini")
    assert len(loader) == 1 and loader.tokens == [frames[3]["token"]]
    scene = loader.get_scene_from_token(loader.tokens[0])
    assert scene.scene_metadata.initial_token == frames[3]["token"] and scene.scene_metadata.map_name == LOCATION
    assert len(scene.frames) == 14
    trajectory = scene.get_future_trajectory(8)
    assert trajectory.poses.shape == (8, 3) and trajectory.poses.dtype == np.float32
    poses = np.array([[f["ego2global_translation"][0], f["ego2global_translation"][1],
                       2 * np.arctan2(f["ego2global_rotation"][3], f["ego2global_rotation"][0])] for f in frames])
    expected = absolute_to_relative_poses(poses[3], poses[4:12])
    np.testing.assert_allclose(trajectory.poses, expected, atol=1e-3)
    assert trajectory.poses[-1, 0] > 0.0  # the expert drives forwards
    agent_input = scene.get_agent_input()
    assert len(agent_input.ego_statuses) == 4
    np.testing.assert_allclose(agent_input.ego_statuses[-1].ego_pose, 0.0, atol=1e-6)
    np.testing.assert_array_equal(agent_input.ego_statuses[-1].driving_command, frames[3]["driving_command"])
    cams = agent_input.cameras[-1]
    for name in ("cam_f0", "cam_l0", "cam_r0", "cam_b0"):
        image = getattr(cams, name).image
        assert image.dtype == np.uint8 and image.shape == IMAGE + (3,)
    lidar_pc = agent_input.lidars[-1].lidar_pc
    written = decode_pcd((split.sensor_blobs_path / frames[3]["lidar_path"]).read_bytes())
    np.testing.assert_array_equal(lidar_pc, written)
    assert lidar_pc.shape[0] == 6 and lidar_pc.shape[1] > 1000
    np.testing.assert_array_equal(scene.frames[3].annotations.boxes, frames[3]["anns"]["gt_boxes"])


def test_lidar_sees_annotated_boxes(split, frames):
    frame = frames[3]
    pc = decode_pcd((split.sensor_blobs_path / frame["lidar_path"]).read_bytes())
    boxes = frame["anns"]["gt_boxes"]
    xyz = pc[:3].T.astype(np.float64)
    raised = xyz[:, 2] > 0.3  # above kerbs: in this world only objects stand up
    hits = np.zeros(len(boxes), dtype=int)
    on_any = np.zeros(len(xyz), dtype=bool)
    for k, box in enumerate(boxes):
        c, s = np.cos(box[6]), np.sin(box[6])
        rel = xyz - box[:3]
        local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)
        inside = np.all(np.abs(local) <= box[3:6] / 2 + 0.1, axis=1) & raised
        hits[k] = inside.sum()
        on_any |= inside
    assert raised.sum() > 20 and on_any[raised].mean() > 0.95
    assert hits.max() >= 5


def test_map_api_matches_route_and_ego(split, frames):
    scene = SynthSceneLoader(split.out_root, "mini").get_scene_from_token(frames[3]["token"])
    from shapely.geometry import Point

    class P:
        x, y = frames[3]["ego2global_translation"][:2]
    layers = [SemanticMapLayer.LANE, SemanticMapLayer.INTERSECTION, SemanticMapLayer.WALKWAYS,
              SemanticMapLayer.LANE_CONNECTOR, SemanticMapLayer.ROADBLOCK, SemanticMapLayer.ROADBLOCK_CONNECTOR]
    objects = scene.map_api.get_proximal_map_objects(P, 32.0, layers)
    assert objects[SemanticMapLayer.LANE] and objects[SemanticMapLayer.WALKWAYS]
    ego = Point(P.x, P.y)
    drivable = objects[SemanticMapLayer.LANE] + objects[SemanticMapLayer.LANE_CONNECTOR] + \
        objects[SemanticMapLayer.INTERSECTION]
    assert any(o.polygon.buffer(0.05).contains(ego) for o in drivable)
    for lane in objects[SemanticMapLayer.LANE] + objects[SemanticMapLayer.LANE_CONNECTOR]:
        assert lane.baseline_path.linestring.length > 1.0
    route_ids = {o.id for o in objects[SemanticMapLayer.ROADBLOCK] + objects[SemanticMapLayer.ROADBLOCK_CONNECTOR]}
    assert frames[3]["roadblock_ids"][0] in route_ids


def test_gpkg_contract(split):
    import pyogrio
    import rasterio

    path = gpkg_path(split.maps_root, LOCATION)
    layers = {name for name, _ in pyogrio.list_layers(str(path))}
    required = {"lanes_polygons", "lane_groups_polygons", "lane_connectors", "gen_lane_connectors_scaled_width_polygons",
                "lane_group_connectors", "baseline_paths", "boundaries", "intersections", "crosswalks", "walkways",
                "carpark_areas", "stop_polygons", "road_segments", "generic_drivable_areas", "meta"}
    assert required <= layers
    meta = pyogrio.read_dataframe(str(path), layer="meta")
    crs = meta.loc[meta["key"] == "projectedCoordSystem", "value"].item()
    assert crs == f"EPSG:{MAP_LOCATION_EPSG[LOCATION]}"
    frames = {name: pyogrio.read_dataframe(str(path), layer=name, fid_as_index=True) for name in required - {"meta"}}
    for name, frame in frames.items():
        assert frame.crs.to_epsg() == MAP_LOCATION_EPSG[LOCATION], name
        assert frame.index.dtype.kind == "i" and len(frame) > 0, name
    lanes, connectors = frames["lanes_polygons"], frames["lane_connectors"]
    for column in ("lane_group_fid", "left_boundary_fid", "right_boundary_fid", "lane_index"):
        assert lanes[column].dtype.kind == "i"
    assert (lanes["lane_fid"].to_numpy() == lanes.index.to_numpy()).all()
    assert set(lanes["lane_index"]) == {0, 1}
    for column in ("exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid"):
        assert connectors[column].dtype.kind == "i"
    assert (connectors["traffic_light_stop_line_fids"] == "").all()
    baselines = frames["baseline_paths"]
    lane_lines = {int(k): g for k, g in zip(baselines["lane_fid"], baselines.geometry) if k == k}
    for _, row in connectors.iterrows():  # exit = predecessor: connector starts where the exit lane ends
        start, end = np.asarray(row.geometry.coords)[[0, -1]]
        assert np.linalg.norm(np.asarray(lane_lines[row.exit_lane_fid].coords)[-1] - start) < 0.02
        assert np.linalg.norm(np.asarray(lane_lines[row.entry_lane_fid].coords)[0] - end) < 0.02
    all_fids = np.concatenate([f.index.to_numpy() for f in frames.values()])
    assert len(all_fids) == len(set(all_fids.tolist()))
    with rasterio.open(str(path)) as dataset:
        assert len(dataset.subdatasets) >= 2
    assert all(gpkg_path(split.maps_root, loc).is_file() for loc in MAP_LOCATION_EPSG)
    assert (split.maps_root / "nuplan-maps-v1.0.json").is_file()


def test_same_seed_same_split_different_seed_differs(tmp_path):
    kwargs = dict(world=WORLD, lidar=LIDAR, write_cameras=False, write_maps=False)
    a = generate_split(tmp_path / "a", "mini", 1, 3, seed=9, **kwargs)
    b = generate_split(tmp_path / "b", "mini", 1, 3, seed=9, **kwargs)
    c = generate_split(tmp_path / "c", "mini", 1, 3, seed=10, **kwargs)
    load = lambda info: pickle.loads((info.logs_path / f"{info.log_names[0]}.pkl").read_bytes())  # noqa: E731
    fa, fb, fc = load(a), load(b), load(c)
    assert [f["token"] for f in fa] == [f["token"] for f in fb] != [f["token"] for f in fc]
    np.testing.assert_array_equal(fa[-1]["ego2global_translation"], fb[-1]["ego2global_translation"])
    pcd = fa[1]["lidar_path"]
    assert (a.sensor_blobs_path / pcd).read_bytes() == (b.sensor_blobs_path / pcd).read_bytes()


def test_generate_split_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="num_logs"):
        generate_split(tmp_path, num_logs=0)
    with pytest.raises(ValueError, match="map_location"):
        generate_split(tmp_path, num_logs=1, frames_per_log=2, map_location="mars", write_maps=False)


def test_synth_main_writes_a_split(tmp_path, capsys):
    assert synth_main(["--out", str(tmp_path), "--logs", "1", "--frames", "2", "--no-cameras", "--no-lidar",
                       "--no-maps"]) == 0
    assert (tmp_path / "navsim_logs" / "mini" / "synth-mini-0000.pkl").is_file()
    out = capsys.readouterr().out
    assert "NUPLAN_MAPS_ROOT" in out
    # A plain progress line per log written (a redirected log gets no carriage returns or escapes).
    assert "[synth] mini: log 1/1 written (synth-mini-0000, 2 frames)" in out
    assert "\r" not in out and "\x1b" not in out
    assert synth_main(["--out", str(tmp_path), "--split", "quiet", "--logs", "1", "--frames", "2", "--no-cameras",
                       "--no-lidar", "--no-maps", "--quiet"]) == 0
    assert "[synth]" not in capsys.readouterr().out


NAVSIM_SCRIPT = r'''
import os, sys
root = sys.argv[1]
os.environ["NUPLAN_MAPS_ROOT"] = os.path.join(root, "maps")
os.environ["NUPLAN_MAP_VERSION"] = "nuplan-maps-v1.0"
from pathlib import Path
import numpy as np
from navsim.common.dataloader import SceneLoader
from navsim.common.dataclasses import SceneFilter, SensorConfig
from nuplan.common.maps.maps_datatypes import SemanticMapLayer
from nuplan.common.actor_state.state_representation import Point2D
import inspect
# v2 renamed the sensor folder argument (and put synthetic-scene arguments before sensor_config).
keyword = "original_sensor_path" if "original_sensor_path" in inspect.signature(SceneLoader.__init__).parameters else "sensor_blobs_path"
loader = SceneLoader(data_path=Path(root) / "navsim_logs/mini", scene_filter=SceneFilter(),
                     sensor_config=SensorConfig.build_all_sensors(include=[3]),
                     **{keyword: Path(root) / "sensor_blobs/mini"})
assert len(loader) == 1, len(loader)
scene = loader.get_scene_from_token(loader.tokens[0])
traj = scene.get_future_trajectory(8).poses
np.save(os.path.join(root, "navsim_traj.npy"), traj)
ai = scene.get_agent_input()
assert ai.cameras[-1].cam_f0.image.shape[2] == 3 and ai.lidars[-1].lidar_pc.shape[0] == 6
frame = scene.frames[3]
point = Point2D(*frame.ego_status.ego_pose[:2])
objects = scene.map_api.get_proximal_map_objects(point, 32, [SemanticMapLayer.LANE, SemanticMapLayer.LANE_CONNECTOR])
assert objects[SemanticMapLayer.LANE]
roadblock = scene.map_api.get_map_object(frame.roadblock_ids[0], SemanticMapLayer.ROADBLOCK)
nxt = frame.roadblock_ids[1]
assert nxt in [e.id for e in roadblock.outgoing_edges], (nxt, [e.id for e in roadblock.outgoing_edges])
lane = objects[SemanticMapLayer.LANE][0]
assert lane.baseline_path.linestring.length > 1 and lane.outgoing_edges is not None
print("NAVSIM_OK")
'''


# A Python of a separate NAVSIM environment, to run this check from an environment without NAVSIM
# (docs/navsim_install.md); with NAVSIM importable here, the current Python is used.
NAVSIM_PYTHON_ENV = "NAVSIM_GMF_NAVSIM_PYTHON"
NAVSIM_PATH_ENV = "NAVSIM_GMF_NAVSIM_PATH"


def _navsim_python():
    python = os.environ.get(NAVSIM_PYTHON_ENV)
    return Path(python) if python and Path(python).is_file() else None


@pytest.mark.navsim
def test_navsim_scene_loader_and_nuplan_map_read_the_split(split, tmp_path):
    """Runs NAVSIM v1.1 + nuplan-devkit on the split: here, or in NAVSIM's own venv when that exists."""
    script = tmp_path / "check.py"
    script.write_text(NAVSIM_SCRIPT)
    try:
        import navsim  # noqa: F401
        python = Path(sys.executable)
    except ImportError:
        python = _navsim_python()
        if python is None:
            pytest.importorskip("navsim")
    env = dict(os.environ)
    navsim_path = os.environ.get(NAVSIM_PATH_ENV, "")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (navsim_path, env.get("PYTHONPATH", "")) if p)
    result = subprocess.run([str(python), str(script), str(split.out_root)], capture_output=True, text=True,
                            env=env, timeout=300)
    if "No module named 'navsim'" in result.stderr:
        pytest.skip("NAVSIM is not importable")
    assert "NAVSIM_OK" in result.stdout, result.stderr[-3000:]
    ours = SynthSceneLoader(split.out_root, "mini").get_scene_from_token(
        SynthSceneLoader(split.out_root, "mini").tokens[0]).get_future_trajectory(8).poses
    np.testing.assert_allclose(np.load(split.out_root / "navsim_traj.npy"), ours, atol=1e-4)


def test_bev_target_from_reader_map_marks_road_under_ego(split, frames):
    targets = pytest.importorskip("navsim_gmf.features.targets")
    scene = SynthSceneLoader(split.out_root, "mini").get_scene_from_token(frames[3]["token"])
    current = scene.frames[3]
    semantic = targets.bev_semantic_target(scene.map_api, current.ego_status.ego_pose, current.annotations.boxes,
                                           current.annotations.names)
    config = targets.TargetConfig().resolved()
    row0, col0 = 2, config.bev_width // 2  # just ahead of the rear axle: the ego's own lane
    assert semantic[row0, col0] in (1, 3)  # road or centre line, never background
    assert (semantic == 2).any()  # sidewalks along the road within 32 m
    assert (semantic == 3).any()


def test_gmf_builders_run_on_reader_scenes(split):
    builders = pytest.importorskip("navsim_gmf.features.builders")
    loader = SynthSceneLoader(split.out_root, "mini")
    scene = loader.get_scene_from_token(loader.tokens[0])
    features = builders.GMFFeatureBuilder().compute_features(scene.get_agent_input())
    targets = builders.GMFTargetBuilder().compute_targets(scene)
    assert features and targets
    for value in list(features.values()) + list(targets.values()):
        assert bool(value.isfinite().all()) if value.is_floating_point() else True
    np.testing.assert_allclose(targets["trajectory"].numpy(), scene.get_future_trajectory(8).poses, atol=1e-5)
