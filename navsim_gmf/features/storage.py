"""How the feature builder stores its tensors (what NAVSIM caches), and their decoding at load.

NAVSIM's ``run_dataset_caching.py`` pickles each builder's output dict with gzip (level 1), and its
dataset hands the unpickled tensors straight to the DataLoader and the agent: there is no hook to
decode at load. TransFuser stores the camera as float32 in [0, 1], ~1 MB per sample after gzip,
which dominates every cache. Two mechanisms make ours smaller without touching NAVSIM:

* **dtypes**: the camera feature is by construction a uint8 image divided by 255
  (``camera.stitch_front_cameras``), so the uint8 image loses nothing; ``decode_features`` (run by
  the network on every batch) divides by 255 in float32 and gives the float32 feature bit for bit.
  LiDAR features may be stored as float16: the rounding a ``16-mixed`` run applies anyway at the
  stem convolution's input.
* **compact pickling**: a stored tensor can be a tensor subclass that is an ordinary tensor in
  memory (every op returns a plain tensor) but pickles to a compact encoding: the camera as a
  lossless WebP image, the LiDAR grid as its occupied cells only. Unpickling (in NAVSIM's DataLoader
  workers, where the cache is read) returns the plain tensor again, so batching, DDP and the agent
  see ordinary tensors, and decoding runs in parallel in the workers.

A cache written by another configuration decodes too: what is stored says how it was written.
Results behind the defaults: docs/performance.md (``benchmarks/bench_cache.py``).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Tuple

import numpy as np
import torch

from navsim_gmf.common.validation import config_error, require_one_of
from navsim_gmf.features.camera import UINT8_MAX
from navsim_gmf.features.keys import CAMERA_FEATURE_KEY, LIDAR_FEATURE_KEY

CAMERA_FLOAT32, CAMERA_UINT8, CAMERA_WEBP = "float32", "uint8", "webp"
CAMERA_STORAGE = (CAMERA_FLOAT32, CAMERA_UINT8, CAMERA_WEBP)
LIDAR_FLOAT32, LIDAR_FLOAT16 = "float32", "float16"
LIDAR_STORAGE = (LIDAR_FLOAT32, LIDAR_FLOAT16)
# float16's largest finite value: a LiDAR feature beyond it cannot be stored as float16.
FLOAT16_MAX = float(np.finfo(np.float16).max)
# Lossless WebP effort: method 0 with quality 25 encodes a 1024 x 256 image in ~15 ms at ~2 % more
# bytes than the slowest setting (~90-140 ms); docs/performance.md has the measurements.
WEBP_METHOD = 0
WEBP_EFFORT = 25
CHANNELS_LAST = (1, 2, 0)
CHANNELS_FIRST = (2, 0, 1)


@dataclass
class StorageConfig:
    """How the feature builder stores its tensors (and NAVSIM caches them)."""

    # "webp": the stitched uint8 image, pickled as a lossless WebP (smallest; ~15 ms to encode);
    # "uint8": the same image pickled raw (no encoding cost); "float32": TransFuser's [0, 1] float
    # layout. All three give the identical float32 feature at the network.
    camera: str = CAMERA_WEBP
    # "float16" (the rounding 16-mixed training applies at the stem anyway) or "float32" (exact).
    lidar: str = LIDAR_FLOAT16
    # Pickle the LiDAR grid as its occupied cells (lossless; empty cells are most of the grid).
    sparse_lidar: bool = True

    def __post_init__(self) -> None:
        require_one_of(self, "camera", CAMERA_STORAGE)
        require_one_of(self, "lidar", LIDAR_STORAGE)
        if not isinstance(self.sparse_lidar, bool):
            raise config_error(self, "sparse_lidar", "a bool")


def transfuser_layout() -> StorageConfig:
    """TransFuser's cache layout: float32 camera in [0, 1], dense float32 LiDAR, plain tensors."""
    return StorageConfig(camera=CAMERA_FLOAT32, lidar=LIDAR_FLOAT32, sparse_lidar=False)


class _CompactPickle(torch.Tensor):
    """A tensor that is plain in memory and compact in a pickle (subclasses say how).

    Ops return plain tensors (``__torch_function__`` disabled), so nothing downstream sees the type.
    """

    __torch_function__ = torch._C._disabled_torch_function_impl

    @staticmethod
    def encode(tensor: torch.Tensor) -> Tuple[Any, ...]:
        raise NotImplementedError

    @staticmethod
    def decode(*encoded: Any) -> torch.Tensor:
        raise NotImplementedError

    def __reduce_ex__(self, protocol: int) -> Tuple[Any, Tuple[Any, ...]]:
        return type(self).decode, type(self).encode(self.as_subclass(torch.Tensor))


def decode_webp(data: bytes) -> torch.Tensor:
    """Lossless WebP bytes -> (3, H, W) uint8 tensor (the unpickling side of WebPImage)."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as image:
        pixels = np.asarray(image.convert("RGB"))
    return torch.from_numpy(np.ascontiguousarray(pixels.transpose(CHANNELS_FIRST)))


class WebPImage(_CompactPickle):
    """(3, H, W) uint8 camera image pickled as lossless WebP."""

    @staticmethod
    def encode(tensor: torch.Tensor) -> Tuple[bytes]:
        from PIL import Image

        buffer = io.BytesIO()
        pixels = np.ascontiguousarray(tensor.numpy().transpose(CHANNELS_LAST))
        Image.fromarray(pixels).save(buffer, format="WEBP", lossless=True, method=WEBP_METHOD, quality=WEBP_EFFORT)
        return (buffer.getvalue(),)

    decode = staticmethod(decode_webp)


def decode_sparse_grid(shape: Tuple[int, ...], cells: np.ndarray, values: np.ndarray) -> torch.Tensor:
    """(C, H, W) grid from its occupied flat cell indices and their (C, N) values."""
    grid = np.zeros((shape[0], int(np.prod(shape[1:]))), dtype=values.dtype)
    grid[:, cells] = values
    return torch.from_numpy(grid.reshape(shape))


class SparseGrid(_CompactPickle):
    """(C, H, W) BEV grid pickled as the cells where any channel is non-zero."""

    @staticmethod
    def encode(tensor: torch.Tensor) -> Tuple[Tuple[int, ...], np.ndarray, np.ndarray]:
        flat = tensor.numpy().reshape(tensor.shape[0], -1)
        cells = np.flatnonzero(np.any(flat != 0, axis=0)).astype(np.int32)
        return tuple(tensor.shape), cells, np.ascontiguousarray(flat[:, cells])

    decode = staticmethod(decode_sparse_grid)


def camera_to_float(image: torch.Tensor) -> torch.Tensor:
    """A stored camera feature as float32 in [0, 1]: uint8 divided by 255, floats as they are."""
    if image.dtype == torch.uint8:
        return image.to(torch.float32) / UINT8_MAX
    if not image.is_floating_point():
        raise TypeError(f"{CAMERA_FEATURE_KEY} must be uint8 or floating point, got {image.dtype}")
    return image


def encode_camera(image: np.ndarray, config: StorageConfig) -> torch.Tensor:
    """(3, H, W) uint8 stitched image -> the stored camera feature."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[0] != 3:
        raise TypeError(f"encode_camera takes the (3, H, W) uint8 stitched image, got {image.dtype} {image.shape}")
    stored = torch.from_numpy(np.ascontiguousarray(image))
    if config.camera == CAMERA_FLOAT32:
        return camera_to_float(stored)
    return stored.as_subclass(WebPImage) if config.camera == CAMERA_WEBP else stored


def encode_lidar(feature: torch.Tensor, config: StorageConfig) -> torch.Tensor:
    """float32 LiDAR feature -> the stored one.

    :raises ValueError: when float16 storage is asked for values float16 cannot hold.
    """
    if config.lidar == LIDAR_FLOAT16:
        peak = float(feature.abs().max()) if feature.numel() else 0.0
        if peak > FLOAT16_MAX:
            raise ValueError(
                f"{LIDAR_FEATURE_KEY} reaches |{peak:g}|, beyond float16's {FLOAT16_MAX:g}: store it as "
                "float32 (features.storage.lidar=float32) or normalise it (features.normalize_lidar=true)"
            )
        feature = feature.to(torch.float16)
    return feature.as_subclass(SparseGrid) if config.sparse_lidar and feature.dim() == 3 else feature


def decode_features(features: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """The feature dict with the camera as float32 in [0, 1] and half-precision LiDAR as float32;
    every other entry unchanged. Works on single samples and batches."""
    decoded = dict(features)
    if CAMERA_FEATURE_KEY in decoded:
        decoded[CAMERA_FEATURE_KEY] = camera_to_float(decoded[CAMERA_FEATURE_KEY])
    lidar = decoded.get(LIDAR_FEATURE_KEY)
    if lidar is not None and lidar.dtype in (torch.float16, torch.bfloat16):
        decoded[LIDAR_FEATURE_KEY] = lidar.to(torch.float32)
    return decoded


# For readers that unpickle with navsim_gmf.common.safe_pickle: the only two functions our compact
# tensors call when unpickled (they build arrays from bytes and run nothing else).
PICKLE_DECODERS = {f"{__name__}.decode_webp": decode_webp, f"{__name__}.decode_sparse_grid": decode_sparse_grid}

__all__ = [
    "PICKLE_DECODERS",
    "CAMERA_STORAGE",
    "LIDAR_STORAGE",
    "SparseGrid",
    "StorageConfig",
    "WebPImage",
    "camera_to_float",
    "decode_features",
    "encode_camera",
    "encode_lidar",
    "transfuser_layout",
]
