"""Front camera stitching: TransFuser's crop / stitch / resize, exact on NAVSIM-sized images."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from PIL import Image

from navsim_gmf.features.camera import (
    CameraConfig,
    camera_images_from_cameras,
    crop_margins,
    stitch_front_cameras,
)


def random_images(height, width, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(3)]


def literal_transfuser_camera(left, front, right):
    """TransFuser's formulation written out with NAVSIM's literal 1920 x 1080 indices."""
    stitched = np.concatenate([left[28:-28, 416:-416], front[28:-28], right[28:-28, 416:-416]], axis=1)
    resized = cv2.resize(stitched, (1024, 256))
    return resized.transpose(2, 0, 1).astype(np.float32) / 255.0


def test_crop_margins_are_transfusers_on_navsim_size_and_same_fractions_elsewhere():
    config = CameraConfig()
    assert crop_margins(1080, 1920, config) == (28, 416)
    # 28 / 1080 * 900 = 23.33 -> 23 rows; 416 / 1920 * 1600 = 346.67 -> 347 columns.
    assert crop_margins(900, 1600, config) == (23, 347)


def test_navsim_size_equals_literal_transfuser_formulation():
    left, front, right = random_images(1080, 1920)
    feature = stitch_front_cameras(left, front, right)
    assert feature.shape == (3, 256, 1024) and feature.dtype == np.float32
    np.testing.assert_array_equal(feature, literal_transfuser_camera(left, front, right))


def test_crop_positions_are_exact_on_a_gradient_image():
    # 192 x 108 -> 3 rows (2.8) and 42 columns (41.6) cut; output size = stitched size, so the
    # resize is the identity and every output pixel names its source pixel.
    height, width = 108, 192
    rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    images = []
    for camera_id in range(3):
        image = np.stack([cols % 256, rows, np.full_like(rows, camera_id)], axis=-1).astype(np.uint8)
        images.append(image)
    side_width = width - 2 * 42
    config = CameraConfig(output_width=2 * side_width + width, output_height=height - 2 * 3)
    feature = np.rint(stitch_front_cameras(*images, config) * 255.0).astype(np.int64)
    assert feature.shape == (3, 102, 408)
    col_channel, row_channel, id_channel = feature
    np.testing.assert_array_equal(row_channel[:, 0], np.arange(3, 105))
    np.testing.assert_array_equal(id_channel[0, :side_width], 0)
    np.testing.assert_array_equal(id_channel[0, side_width : side_width + width], 1)
    np.testing.assert_array_equal(id_channel[0, side_width + width :], 2)
    np.testing.assert_array_equal(col_channel[0, :side_width], np.arange(42, 150))
    np.testing.assert_array_equal(col_channel[0, side_width : side_width + width], np.arange(192))
    np.testing.assert_array_equal(col_channel[0, side_width + width :], np.arange(42, 150))


def test_small_output_size_is_configurable_and_in_unit_range():
    left, front, right = random_images(90, 160, seed=3)
    feature = stitch_front_cameras(left, front, right, CameraConfig(output_width=64, output_height=16))
    assert feature.shape == (3, 16, 64)
    assert feature.min() >= 0.0 and feature.max() <= 1.0


def test_real_nuscenes_front_cameras(nuscenes_sample):
    def load(tag):
        (path,) = sorted(nuscenes_sample.glob(f"*__{tag}__*.jpg"))
        return np.asarray(Image.open(path).convert("RGB"))

    left, front, right = load("CAM_FRONT_LEFT"), load("CAM_FRONT"), load("CAM_FRONT_RIGHT")
    assert front.shape == (900, 1600, 3)
    feature = stitch_front_cameras(left, front, right)
    assert feature.shape == (3, 256, 1024) and feature.dtype == np.float32
    assert 0.0 <= feature.min() and feature.max() <= 1.0
    assert feature.std() > 0.05  # a real picture, not a constant
    stitched = np.concatenate([left[23:-23, 347:-347], front[23:-23], right[23:-23, 347:-347]], axis=1)
    expected = cv2.resize(stitched, (1024, 256)).transpose(2, 0, 1).astype(np.float32) / 255.0
    np.testing.assert_array_equal(feature, expected)
    # The middle half of the stitched strip is the front camera.
    front_only = cv2.resize(front[23:-23], (1600 * 1024 // stitched.shape[1], 256))
    assert abs(front_only.mean() / 255.0 - feature[:, :, 262:762].mean()) < 0.02


@pytest.mark.parametrize("missing", [0, 1, 2])
def test_missing_camera_names_it(missing):
    images = random_images(54, 96)
    images[missing] = None
    name = ("cam_l0", "cam_f0", "cam_r0")[missing]
    with pytest.raises(ValueError, match=name):
        stitch_front_cameras(*images)


def test_bad_images_raise():
    left, front, right = random_images(54, 96)
    with pytest.raises(ValueError, match="uint8"):
        stitch_front_cameras(left, front.astype(np.float32), right)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        stitch_front_cameras(left, front[..., 0], right)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        stitch_front_cameras(np.concatenate([left, left[..., :1]], axis=-1), front, right)
    with pytest.raises(ValueError, match="share one size"):
        stitch_front_cameras(left, front[:50], right)


@pytest.mark.parametrize(
    "kwargs, field",
    [({"output_width": 0}, "output_width"), ({"row_crop_fraction": 0.5}, "row_crop_fraction"),
     ({"side_column_crop_fraction": -0.1}, "side_column_crop_fraction")],
)
def test_camera_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        CameraConfig(**kwargs)


def test_camera_images_from_cameras_reads_image_attributes():
    marker = np.zeros((2, 2, 3), dtype=np.uint8)
    cameras = SimpleNamespace(
        cam_l0=SimpleNamespace(image=marker), cam_f0=SimpleNamespace(image=None), cam_r0=SimpleNamespace(image=marker)
    )
    left, front, right = camera_images_from_cameras(cameras)
    assert left is marker and front is None and right is marker
    with pytest.raises(ValueError, match="cam_b0"):
        camera_images_from_cameras(cameras, ("cam_b0",))


@pytest.mark.navsim
def test_matches_navsim_transfuser_camera_feature():
    pytest.importorskip("navsim")
    from navsim.agents.transfuser.transfuser_config import TransfuserConfig
    from navsim.agents.transfuser.transfuser_features import TransfuserFeatureBuilder
    from navsim.common.dataclasses import Camera

    left, front, right = random_images(1080, 1920, seed=7)
    cameras = SimpleNamespace(cam_l0=Camera(image=left), cam_f0=Camera(image=front), cam_r0=Camera(image=right))
    reference = TransfuserFeatureBuilder(TransfuserConfig())._get_camera_feature(
        SimpleNamespace(cameras=[cameras])
    )
    np.testing.assert_array_equal(stitch_front_cameras(left, front, right), reference.numpy())
