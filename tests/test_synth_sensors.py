"""LiDAR ray casting, the .pcd format and the camera rig / renderer of navsim_gmf.tools.synth."""

import numpy as np
import pytest

from navsim_gmf.tools.synth.cameras import (
    CAMERA_NAMES, NEAR_PLANE_M, ROAD_RGB, CameraConfig, GroundScene, build_camera_rig, clip_polygon_near,
    decode_jpeg, encode_jpeg, project_points, render_camera,
)
from navsim_gmf.tools.synth.lidar import (
    NO_HIT, PCD_FIELDS, LidarConfig, decode_pcd, encode_pcd, intersect_boxes, intersect_boxes_ref,
    intersect_plane, ray_directions, scan,
)

SMALL_LIDAR = dict(num_beams=16, azimuth_resolution_deg=2.0, range_noise_std_m=0.0, dropout_probability=0.0)


def _inside(points_xyz, box, margin=0.05):
    c, s = np.cos(box[6]), np.sin(box[6])
    rel = points_xyz - box[:3]
    local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)
    return np.all(np.abs(local) <= box[3:6] / 2 + margin, axis=1)


def test_ray_box_hand_made():
    origin = np.zeros(3)
    dirs = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    boxes = np.array([[10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0], [6.0, 0.0, 0.0, 2.0, 2.0, 2.0, np.pi / 4]])
    t, index = intersect_boxes(origin, dirs, boxes, 80.0)
    assert index.tolist() == [1, NO_HIT, NO_HIT]
    np.testing.assert_allclose(t[0], 6.0 - np.sqrt(2.0), atol=1e-12)  # rotated square: corner first
    t_far, _ = intersect_boxes(origin, dirs[:1], boxes[:1], 80.0)
    np.testing.assert_allclose(t_far, [9.0], atol=1e-12)
    ground = intersect_plane(np.array([0.0, 0.0, 2.0]), np.array([[1.0, 0.0, -1.0]]) / np.sqrt(2), 0.0, 80.0)
    np.testing.assert_allclose(ground, [2.0 * np.sqrt(2.0)], atol=1e-12)


def test_intersect_boxes_matches_reference_float64():
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(300, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    centres = rng.uniform(-15, 15, size=(12, 3))
    centres = centres[np.linalg.norm(centres, axis=1) > 6.0]  # origin outside every box
    boxes = np.column_stack([centres, rng.uniform(0.5, 4.0, size=(len(centres), 3)),
                             rng.uniform(-np.pi, np.pi, len(centres))])
    overhead = np.array([[0.3, 0.2, 4.0, 3.0, 3.0, 1.0, 0.3]])  # footprint over the sensor: no azimuth cull
    boxes = np.concatenate([boxes, overhead])
    origin = np.array([0.2, -0.1, 0.3])
    t, index = intersect_boxes(origin, dirs, boxes, 30.0)
    assert (index == len(boxes) - 1).sum() > 3
    t_ref, index_ref = intersect_boxes_ref(origin, dirs, boxes, 30.0)
    assert (index != NO_HIT).sum() > 10
    np.testing.assert_array_equal(index, index_ref)
    np.testing.assert_allclose(t[np.isfinite(t)], t_ref[np.isfinite(t_ref)], rtol=0, atol=1e-10)


def test_scan_hits_existing_boxes_only():
    config = LidarConfig(**SMALL_LIDAR)
    present = np.array([[8.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.2], [0.0, -6.0, 0.9, 0.6, 0.6, 1.8, 0.0]])
    absent = np.array([-8.0, 3.0, 0.8, 4.5, 1.9, 1.6, 0.0])
    pc = scan(config, present, np.array([0.35, 0.2]), None, np.random.default_rng(0))
    assert pc.dtype == np.float32 and pc.shape[0] == 6
    xyz = pc[:3].T.astype(np.float64)
    raised = xyz[:, 2] > 0.05
    in_car, in_ped = _inside(xyz, present[0]) & raised, _inside(xyz, present[1]) & raised
    assert in_car.sum() > 10 and in_ped.sum() > 2
    assert not (_inside(xyz, absent) & (xyz[:, 2] > 0.05)).any()  # only ground returns under an absent box
    assert (_inside(xyz, absent) & (xyz[:, 2] <= 0.05)).any()  # ... which the rays do reach
    ground = ~(_inside(xyz, present[0]) | _inside(xyz, present[1]))
    assert not (raised & ~(in_car | in_ped)).any()  # every raised return lies on a box
    np.testing.assert_allclose(pc[2, ground], 0.0, atol=1e-5)
    assert set(np.unique(pc[4]).astype(int)) <= set(range(config.num_beams))
    np.testing.assert_allclose(pc[3, in_car], 0.35 * config.intensity_scale, atol=0.1 * config.intensity_scale)
    assert np.all(pc[5] == config.lidar_id)


def test_ray_directions_count_and_rings():
    config = LidarConfig(num_beams=4, azimuth_resolution_deg=10.0)
    dirs, rings = ray_directions(config)
    assert dirs.shape == (4 * 36, 3) and np.bincount(rings).tolist() == [36] * 4
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    np.testing.assert_allclose(np.degrees(np.arcsin(dirs[rings == 0, 2])), -25.0)


def test_pcd_round_trip_and_header():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(6, 57)).astype(np.float32)
    content = encode_pcd(points)
    header = content[:content.index(b"DATA binary\n") + len(b"DATA binary\n")].decode()
    assert f"FIELDS {' '.join(PCD_FIELDS)}" in header and "POINTS 57" in header and "VIEWPOINT 0 0 0 1 0 0 0" in header
    assert len(content) - len(header) == 57 * 6 * 4
    np.testing.assert_array_equal(decode_pcd(content), points)
    assert decode_pcd(encode_pcd(np.zeros((6, 0), np.float32))).shape == (6, 0)
    with pytest.raises(ValueError, match="truncated"):
        decode_pcd(content[:-4])
    with pytest.raises(ValueError, match=r"\(6, N\)"):
        encode_pcd(np.zeros((4, 3)))


def test_camera_rig_extrinsics():
    rig = build_camera_rig(CameraConfig(image_size=(108, 192)))
    assert tuple(rig) == CAMERA_NAMES
    for camera in rig.values():
        r = camera.sensor2lidar_rotation
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(r), 1.0)
    # the back camera looks backwards: a point behind the ego is in front of it
    _, in_front = project_points(rig["CAM_B0"], np.array([[-10.0, 0.0, 1.0]]))
    assert in_front.all()


def test_box_centre_projects_to_front_camera_centre_column():
    config = CameraConfig(image_size=(1080, 1920))
    camera = build_camera_rig(config)["CAM_F0"]
    uv, in_front = project_points(camera, np.array([[10.0, 0.0, 1.0]]))
    assert in_front[0]
    focal = camera.intrinsics[0, 0]
    depth = 10.0 - config.front_offset_m
    np.testing.assert_allclose(uv[0], [960.0, 540.0 + focal * (config.mount_height_m - 1.0) / depth], atol=1e-9)
    _, behind = project_points(camera, np.array([[-5.0, 0.0, 1.0]]))
    assert not behind[0]


def test_near_plane_clipping():
    polygon = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 2.0], [0.0, 1.0, 2.0]])
    clipped = clip_polygon_near(polygon)
    assert clipped.shape[0] == 4 and clipped[:, 2].min() >= NEAR_PLANE_M - 1e-12
    assert clip_polygon_near(polygon - np.array([0.0, 0.0, 3.0])).shape[0] == 0  # wholly behind


def test_render_shows_box_and_road_where_projected():
    config = CameraConfig(image_size=(90, 160))
    camera = build_camera_rig(config)["CAM_F0"]
    road = [np.array([[0.0, -3.5], [60.0, -3.5], [60.0, 3.5], [0.0, 3.5]])]
    box = np.array([[12.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0]])
    colour = (200, 20, 20)
    empty = render_camera(camera, GroundScene([], road, [], [], np.zeros((0, 7)), []))
    image = render_camera(camera, GroundScene([], road, [], [], box, [colour]))
    u, v = np.round(project_points(camera, box[:, :3])[0][0]).astype(int)
    assert np.abs(image[v, u].astype(int) - colour).max() <= 60  # shaded face of the box
    below = int(np.round(project_points(camera, np.array([[8.0, 0.0, 0.0]]))[0][0, 1]))
    np.testing.assert_array_equal(empty[below, 80], ROAD_RGB)
    decoded = decode_jpeg(encode_jpeg(image))
    assert decoded.shape == image.shape and np.abs(decoded.astype(int) - image).mean() < 8


def test_surface_raster_agrees_with_exact_geometry():
    import shapely

    from navsim_gmf.tools.synth.roadmap import MapConfig, build_road_map
    from navsim_gmf.tools.synth.writer import PAINT_HALF_WIDTH_M, SURFACE_RASTER_RES_M, _MapIndex

    index = _MapIndex(build_road_map(MapConfig(grid_size=(2, 2))))
    rng = np.random.default_rng(2)
    xy = rng.uniform(-60.0, 180.0, size=(4000, 2))
    walk, paint = index.surface.classify(xy)
    walkways = shapely.union_all(index.walkways)
    markings = shapely.union_all([m for m, _ in index.markings])
    points = shapely.points(xy)
    # compare away from edges, where a 0.1 m raster cannot decide
    clear_walk = np.abs(shapely.distance(walkways.boundary, points)) > 2 * SURFACE_RASTER_RES_M
    np.testing.assert_array_equal(walk[clear_walk], shapely.contains_xy(walkways, xy[clear_walk, 0], xy[clear_walk, 1]))
    distance = shapely.distance(markings, points)
    off = distance > PAINT_HALF_WIDTH_M + 2 * SURFACE_RASTER_RES_M
    assert paint[off].sum() == 0 and paint.sum() > 0
    lines = np.concatenate([np.asarray(m.coords) for m, _ in index.markings[:20]])  # points on the paint itself
    assert index.surface.classify(lines)[1].all()
