"""Front camera feature: NAVSIM TransFuser's crop-stitch-resize of cam_l0 | cam_f0 | cam_r0.

For NAVSIM's 1920 x 1080 cameras this is exactly TransFuser's ``_get_camera_feature``: the side
views lose 416 columns on each side, all three lose 28 rows at top and bottom, they are
concatenated left-front-right (4096 x 1024, 4:1) and resized with OpenCV's bilinear filter to
1024 x 256 while still uint8, then scaled to [0, 1] (no mean/std normalisation: the image backbone
sees what TransFuser's sees). Other input sizes (the 1600 x 900 nuScenes sample) use the same
crop *fractions* of their own height and width (rounded to whole pixels).

Output: ``(3, output_height, output_width)`` float32 in [0, 1], channels in the input's order
(RGB for NAVSIM, which decodes its JPEGs with PIL).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import cv2
import numpy as np

from navsim_gmf.common.validation import reject_non_finite

# TransFuser's crop on NAVSIM's 1920 x 1080 cameras, kept as fractions for other sizes.
REFERENCE_IMAGE_HEIGHT = 1080
REFERENCE_IMAGE_WIDTH = 1920
REFERENCE_ROW_CROP = 28
REFERENCE_SIDE_COLUMN_CROP = 416
ROW_CROP_FRACTION = REFERENCE_ROW_CROP / REFERENCE_IMAGE_HEIGHT
SIDE_COLUMN_CROP_FRACTION = REFERENCE_SIDE_COLUMN_CROP / REFERENCE_IMAGE_WIDTH
IMAGE_CHANNELS = 3
IMAGE_RANK = 3
UINT8_MAX = 255.0
# Smallest image side the crop fractions leave pixels of (the crops remove < half of each side).
MIN_IMAGE_SIDE = 4
# Stitching order, left to right in the output.
STITCH_ORDER = ("cam_l0", "cam_f0", "cam_r0")


@dataclass
class CameraConfig:
    """Stitched front-view image fed to the image backbone."""

    # Output width and height (pixels); 1024 x 256 = TransFuser's camera_width / camera_height
    # (NAVSIM transfuser_config.py), the paper's image input.
    output_width: int = 1024
    output_height: int = 256
    # Rows removed at the top and at the bottom, as a fraction of the input height: 28 / 1080 is
    # TransFuser's crop that makes the three views stitch to exactly 4:1.
    row_crop_fraction: float = ROW_CROP_FRACTION
    # Columns removed on each side of the *side* cameras (cam_l0, cam_r0), as a fraction of the input
    # width: 416 / 1920 is TransFuser's crop (the part overlapping cam_f0's field of view).
    side_column_crop_fraction: float = SIDE_COLUMN_CROP_FRACTION

    def __post_init__(self) -> None:
        reject_non_finite(self)
        for name in ("output_width", "output_height"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"CameraConfig.{name} must be an int >= 1, got {value}")
        if not 0.0 <= self.row_crop_fraction < 0.5:
            raise ValueError(
                f"CameraConfig.row_crop_fraction must be in [0, 0.5), got {self.row_crop_fraction}"
            )
        if not 0.0 <= self.side_column_crop_fraction < 0.5:
            raise ValueError(
                "CameraConfig.side_column_crop_fraction must be in [0, 0.5), got "
                f"{self.side_column_crop_fraction}"
            )

    @property
    def output_shape(self) -> Tuple[int, int, int]:
        """(3, H, W) of the stitched feature."""
        return (IMAGE_CHANNELS, int(self.output_height), int(self.output_width))


def crop_margins(height: int, width: int, config: CameraConfig) -> Tuple[int, int]:
    """(rows cut at top and bottom, columns cut on each side of a side camera) for one image size.

    Exactly (28, 416) for 1920 x 1080 with the default config; rounded to the nearest pixel
    otherwise (1600 x 900 -> (23, 347)).
    """
    return int(round(config.row_crop_fraction * height)), int(
        round(config.side_column_crop_fraction * width)
    )


def _check_image(image: Optional[np.ndarray], camera_name: str) -> np.ndarray:
    if image is None:
        raise ValueError(
            f"camera image {camera_name!r} is missing (None): request it in the agent's SensorConfig"
        )
    image = np.asarray(image)
    if image.ndim != IMAGE_RANK or image.shape[2] != IMAGE_CHANNELS:
        raise ValueError(
            f"camera image {camera_name!r} must be (H, W, 3), got shape {image.shape}"
        )
    if image.dtype != np.uint8:
        # TransFuser resizes the uint8 image (rounding there is part of the feature).
        raise ValueError(f"camera image {camera_name!r} must be uint8, got {image.dtype}")
    if min(image.shape[:2]) < MIN_IMAGE_SIDE:
        raise ValueError(f"camera image {camera_name!r} is {image.shape[0]} x {image.shape[1]} pixels: too small to crop "
                         f"and stitch (at least {MIN_IMAGE_SIDE} per side)")
    return image


def stitch_front_cameras(
    left: Optional[np.ndarray],
    front: Optional[np.ndarray],
    right: Optional[np.ndarray],
    config: Optional[CameraConfig] = None,
) -> np.ndarray:
    """Crop, stitch left-front-right and resize, as NAVSIM TransFuser's camera feature.

    The parameters and errors are :func:`stitch_front_cameras_uint8`'s; this is its image / 255.

    :return: (3, output_height, output_width) float32 in [0, 1].
    """
    image = stitch_front_cameras_uint8(left, front, right, config)
    return (image.astype(np.float32) / np.float32(UINT8_MAX)).astype(np.float32)


def stitch_front_cameras_uint8(
    left: Optional[np.ndarray],
    front: Optional[np.ndarray],
    right: Optional[np.ndarray],
    config: Optional[CameraConfig] = None,
) -> np.ndarray:
    """Crop, stitch left-front-right and resize, as TransFuser does before scaling to [0, 1].

    :param left: cam_l0 image, (H, W, 3) uint8.
    :param front: cam_f0 image, (H, W, 3) uint8, same size as the side views.
    :param right: cam_r0 image, (H, W, 3) uint8.
    :param config: output size and crop fractions; default CameraConfig() (1024 x 256).
    :return: (3, output_height, output_width) uint8.
    :raises ValueError: naming the camera for a missing image (None) or a wrong rank, channel
        count or dtype, or when the three images differ in size.
    """
    config = config or CameraConfig()
    images = [_check_image(image, name) for image, name in zip((left, front, right), STITCH_ORDER)]
    sizes = {image.shape[:2] for image in images}
    if len(sizes) != 1:
        raise ValueError(
            "cam_l0, cam_f0, cam_r0 must share one size, got "
            + ", ".join(f"{name} {image.shape[:2]}" for name, image in zip(STITCH_ORDER, images))
        )
    height, width = images[0].shape[:2]
    row_crop, side_crop = crop_margins(height, width, config)
    rows = slice(row_crop, height - row_crop)
    side_columns = slice(side_crop, width - side_crop)
    left_crop, front_crop, right_crop = images
    stitched = np.concatenate(
        [left_crop[rows, side_columns], front_crop[rows, :], right_crop[rows, side_columns]], axis=1
    )
    resized = cv2.resize(
        np.ascontiguousarray(stitched),
        (int(config.output_width), int(config.output_height)),
        interpolation=cv2.INTER_LINEAR,
    )
    return np.ascontiguousarray(np.transpose(resized, (2, 0, 1)))


def camera_images_from_cameras(cameras: object, names: Sequence[str] = STITCH_ORDER) -> list:
    """The ``image`` of each named camera of a NAVSIM ``Cameras`` (or look-alike) object.

    :raises ValueError: when the object has no attribute for a camera name.
    """
    images = []
    for name in names:
        camera = getattr(cameras, name, None)
        if camera is None:
            raise ValueError(f"cameras object has no camera {name!r}")
        images.append(getattr(camera, "image", None))
    return images


__all__ = [
    "CameraConfig",
    "crop_margins",
    "stitch_front_cameras",
    "stitch_front_cameras_uint8",
    "camera_images_from_cameras",
    "STITCH_ORDER",
]
