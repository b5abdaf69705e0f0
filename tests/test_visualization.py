"""Pictures of navsim_gmf.visualization (and navsim-gmf visualize): sizes, edge cases, and the ego -> stitched-camera projection."""

from __future__ import annotations

import numpy as np
import pytest

matplotlib = pytest.importorskip("matplotlib")
from matplotlib import image as mpimg  # noqa: E402

from navsim_gmf import visualization as viz  # noqa: E402
from navsim_gmf.tools import visualize  # noqa: E402
from navsim_gmf.features.camera import CameraConfig, stitch_front_cameras  # noqa: E402

# Hand-made rig: 100 x 200 raw images, focal 100 px, principal point at the centre, cameras 1.5 m up.
RAW_H, RAW_W, FOCAL, HEIGHT_M = 100, 200, 100.0, 1.5
# 10 % of the rows and 25 % of the side columns cut: 10 rows top and bottom, 50 columns each side.
CROP_CONFIG = dict(row_crop_fraction=0.1, side_column_crop_fraction=0.25)
STITCHED_W, STITCHED_H = 100 + 200 + 100, 80


def _camera(yaw: float, position) -> viz.PinholeCamera:
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    intrinsics = np.array([[FOCAL, 0.0, RAW_W / 2], [0.0, FOCAL, RAW_H / 2], [0.0, 0.0, 1.0]])
    return viz.PinholeCamera(np.stack([right, down, forward], axis=1), np.asarray(position, float), intrinsics,
                             (RAW_H, RAW_W))


@pytest.fixture
def rig():
    return {"cam_f0": _camera(0.0, (1.0, 0.0, HEIGHT_M)), "cam_l0": _camera(np.pi / 2, (1.0, 0.0, HEIGHT_M)),
            "cam_r0": _camera(-np.pi / 2, (1.0, 0.0, HEIGHT_M))}


def test_projection_known_points(rig):
    config = CameraConfig(output_width=200, output_height=40, **CROP_CONFIG)
    points = np.array([
        [11.0, 0.0, HEIGHT_M],   # on the front optical axis -> raw (100, 50)
        [1.0, 10.0, HEIGHT_M],   # on the left optical axis -> raw (100, 50) of cam_l0
        [1.0, -10.0, HEIGHT_M],  # on the right optical axis
        [-10.0, 0.0, 0.0],       # behind every camera
        [11.0, 0.0, 0.0],        # on the ground 10 m ahead: 1.5 m below the axis -> raw row 65
    ])
    pixels, visible = viz.project_to_stitched(points, rig, config)
    np.testing.assert_array_equal(visible, [True, True, True, False, True])
    # stitched column = raw + 100 (front), raw - 50 (left), raw - 50 + 300 (right); row = raw - 10;
    # then the 0.5x resize: out = (in + 0.5) * 0.5 - 0.5.
    expected = np.array([[200, 40], [50, 40], [350, 40], [np.nan, np.nan], [200, 55]], float)
    expected = (expected + 0.5) * 0.5 - 0.5
    np.testing.assert_allclose(pixels, expected, atol=1e-12)


def test_projection_of_ground_points_defaults_z_to_zero(rig):
    config = CameraConfig(output_width=STITCHED_W, output_height=STITCHED_H, **CROP_CONFIG)
    with_z, _ = viz.project_to_stitched(np.array([[11.0, 2.0, 0.0]]), rig, config)
    without_z, _ = viz.project_to_stitched(np.array([[11.0, 2.0]]), rig, config)
    np.testing.assert_array_equal(with_z, without_z)


def test_projection_lands_on_the_pixel_the_stitch_moves(rig):
    # A bright raw pixel where a point projects, stitched without resizing, must sit where the projection says.
    config = CameraConfig(output_width=STITCHED_W, output_height=STITCHED_H, **CROP_CONFIG)
    for name, point in (("cam_f0", [11.0, 3.0, 0.5]), ("cam_l0", [4.0, 8.0, 1.0]), ("cam_r0", [-1.0, -9.0, 2.0])):
        raw_pixel, depth = viz.project_to_camera(np.array([point]), rig[name])
        assert depth[0] > 0
        column, row = np.round(raw_pixel[0]).astype(int)
        images = {key: np.zeros((RAW_H, RAW_W, 3), np.uint8) for key in rig}
        images[name][row, column] = 255
        stitched = stitch_front_cameras(images["cam_l0"], images["cam_f0"], images["cam_r0"], config)
        bright_row, bright_column = np.argwhere(stitched[0] > 0.5)[0]
        projected, visible = viz.project_to_stitched(np.array([point]), rig, config)
        assert visible[0], name
        assert np.round(projected[0]).astype(int).tolist() == [bright_column, bright_row], name


def test_projection_matches_reference_float64(rig):
    rng = np.random.default_rng(0)
    points = np.concatenate([rng.uniform(-30, 30, (300, 2)), rng.uniform(0, 3, (300, 1))], axis=1)
    config = CameraConfig(output_width=256, output_height=64, **CROP_CONFIG)
    fast, fast_visible = viz.project_to_stitched(points, rig, config)
    ref, ref_visible = viz.project_to_stitched_ref(points, rig, config)
    np.testing.assert_array_equal(fast_visible, ref_visible)
    assert fast_visible.any() and not fast_visible.all()
    np.testing.assert_allclose(fast[fast_visible], ref[ref_visible], rtol=0, atol=1e-9)
    assert np.isnan(fast[~fast_visible]).all()


def test_projection_rejects_bad_input(rig):
    with pytest.raises(ValueError, match="missing"):
        viz.project_to_stitched(np.zeros((1, 3)), {"cam_f0": rig["cam_f0"]})
    with pytest.raises(ValueError, match=r"\(N, 2\) or \(N, 3\)"):
        viz.project_to_stitched(np.zeros((2, 4)), rig)
    other = dict(rig, cam_l0=viz.PinholeCamera(rig["cam_l0"].sensor2lidar_rotation, rig["cam_l0"].sensor2lidar_translation,
                                             rig["cam_l0"].intrinsics, (50, 100)))
    with pytest.raises(ValueError, match="share one image size"):
        viz.project_to_stitched(np.zeros((1, 3)), other)


def test_densify_trajectory_exact():
    dense = viz.densify_trajectory(np.array([[2.0, 0.0, 0.0], [2.0, 4.0, 0.0]]), samples_per_segment=2)
    np.testing.assert_allclose(dense, [[0, 0], [1, 0], [2, 0], [2, 2], [2, 4]])


def _png_size(path):
    image = mpimg.imread(path)
    return image.shape[1], image.shape[0]


def test_sample_figure_size_and_content(tmp_path, rig):
    rng = np.random.default_rng(1)
    config = CameraConfig(output_width=256, output_height=64, **CROP_CONFIG)
    lidar = np.zeros((14, 64, 64), np.float32)
    lidar[:, 20:30, 30:40] = rng.normal(size=(14, 10, 10))
    modes = np.cumsum(rng.uniform(0, 3, (5, 8, 3)), axis=1)
    path = viz.save_sample_figure(
        tmp_path / "a" / "sample.png", rng.uniform(0, 1, (3, 64, 256)), lidar, rng.integers(0, 7, (128, 256)),
        modes[0], modes[1], modes, rng.normal(size=5), modes[..., :2], rig, config, title="t")
    assert _png_size(path) == (round(viz.FIGURE_WIDTH_INCHES * viz.DPI), round(viz.FIGURE_HEIGHT_INCHES * viz.DPI))


def test_sample_figure_edge_cases(tmp_path, rig):
    # Camera only; a uint8 HWC image; a trajectory going backwards out of every view; one mode, no scores.
    only_camera = viz.save_sample_figure(tmp_path / "only.png", np.zeros((3, 8, 32)))
    assert only_camera.is_file()
    backwards = -np.cumsum(np.ones((8, 3)), axis=0)
    path = viz.save_sample_figure(tmp_path / "edge.png", np.full((64, 256, 3), 200, np.uint8),
                                  np.zeros((14, 64, 64)), np.zeros((128, 256), int), backwards, backwards,
                                  backwards[None], None, None, rig, CameraConfig(output_width=256, output_height=64, **CROP_CONFIG))
    assert _png_size(path) == _png_size(only_camera)


def test_bev_semantic_rgb_checks_classes():
    rgb = viz.bev_semantic_rgb(np.array([[0, 1], [5, 6]]))
    assert rgb.shape == (2, 2, 3)
    np.testing.assert_allclose(rgb[0, 0], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="BEV classes"):
        viz.bev_semantic_rgb(np.array([[7]]))


def test_pillar_channels_png_and_errors(tmp_path):
    names = ["a", "b", "c", "d", "e", "f", "g"]
    path = viz.save_pillar_channels(np.zeros((7, 16, 16)), names, tmp_path / "empty.png")  # no occupied cell
    columns, rows = viz.MAX_PANEL_COLUMNS, 2
    assert _png_size(path) == (round(viz.PANEL_SIZE_INCHES * columns * viz.DPI), round(viz.PANEL_SIZE_INCHES * rows * viz.DPI))
    with pytest.raises(ValueError, match="channel names"):
        viz.save_pillar_channels(np.zeros((3, 16, 16)), names, tmp_path / "bad.png")


def test_loss_curves(tmp_path):
    path = viz.save_loss_curves(tmp_path / "loss.png", {"a": {"loss": [3.0, 2.0, 1.0], "bev": [1.0, 0.5, 0.2]},
                                                         "b": {"loss": [4.0, -1.0]}})
    assert _png_size(path)[0] > 0
    with pytest.raises(ValueError, match="at least one"):
        viz.save_loss_curves(tmp_path / "none.png", {})
    np.testing.assert_allclose(viz._running_mean(np.array([1.0, 3.0, 5.0, 7.0]), window=2), [1.0, 2.0, 4.0, 6.0])


@pytest.fixture(scope="module")
def tiny_split(tmp_path_factory):
    pytest.importorskip("pyogrio")
    from navsim_gmf.tools.synth import generate_split

    root = tmp_path_factory.mktemp("viz_split")
    generate_split(root, "tiny", num_logs=1, frames_per_log=14, seed=3, image_size=(72, 128))
    return root


def test_visualize_main_with_and_without_checkpoint(tiny_split, tmp_path):
    import torch

    from navsim_gmf.agent import GMFDriveAgent
    from navsim_gmf.tools.presets import preset
    from navsim_gmf.tools.synth.reader import SynthSceneLoader

    token = SynthSceneLoader(tiny_split, "tiny").tokens[0]
    out = tmp_path / "plain.png"
    assert visualize.visualize_main(["--data", str(tiny_split), "--split", "tiny", "--token", token, "--out", str(out)]) == 0
    assert out.is_file() and (tmp_path / "plain_pillars.png").is_file()

    overrides = preset("small_cpu")
    overrides["use_builtin_anchors"] = True
    checkpoint = tmp_path / "agent.pt"
    torch.save(GMFDriveAgent(overrides).state_dict(), checkpoint)
    out = tmp_path / "pred.png"
    assert visualize.visualize_main(["--data", str(tiny_split), "--split", "tiny", "--token", token,
                               "--checkpoint", str(checkpoint), "--out", str(out)]) == 0
    assert _png_size(out) == _png_size(tmp_path / "plain.png")
    with pytest.raises(SystemExit):
        visualize.visualize_main(["--data", str(tiny_split), "--split", "tiny", "--token", "nope"])
