"""Cache storage of the features (features/storage.py): lossless uint8 camera, float16 LiDAR, decoding."""

from __future__ import annotations

import gzip
import pickle
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from navsim_gmf.features.builders import FeatureConfig, GMFFeatureBuilder
from navsim_gmf.features.camera import CameraConfig, stitch_front_cameras, stitch_front_cameras_uint8
from navsim_gmf.features.pillars import PillarConfig
from navsim_gmf.features.storage import (
    FLOAT16_MAX,
    SparseGrid,
    StorageConfig,
    WebPImage,
    camera_to_float,
    decode_features,
    encode_camera,
    encode_lidar,
    transfuser_layout,
)

SMALL_CAMERA = CameraConfig(output_width=64, output_height=16)
SMALL_PILLARS = PillarConfig(x_min=-8.0, x_max=8.0, y_min=-8.0, y_max=8.0)
NUM_POINTS = 400


def _images(seed=0, height=54, width=96):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in range(3)]


def _agent_input(height=54, width=96):
    """One frame of NAVSIM's AgentInput attributes: three cameras, a (6, N) cloud, an ego status."""
    rng = np.random.default_rng(3)
    left, front, right = _images(4, height, width)
    cloud = np.zeros((6, NUM_POINTS), dtype=np.float32)
    cloud[:2] = rng.uniform(-10, 10, (2, NUM_POINTS))
    cloud[2] = rng.uniform(-1, 3, NUM_POINTS)
    cloud[3] = rng.uniform(0, 255, NUM_POINTS)
    cloud[4] = rng.integers(0, 32, NUM_POINTS)
    status = SimpleNamespace(ego_pose=np.zeros(3), ego_velocity=np.float32([4.0, 0.0]),
                             ego_acceleration=np.float32([0.1, 0.0]), driving_command=np.eye(4, dtype=np.int64)[1])
    cameras = SimpleNamespace(cam_l0=SimpleNamespace(image=left), cam_f0=SimpleNamespace(image=front),
                              cam_r0=SimpleNamespace(image=right))
    return SimpleNamespace(ego_statuses=[status] * 4, cameras=[cameras] * 4, lidars=[SimpleNamespace(lidar_pc=cloud)] * 4)


def test_uint8_camera_decodes_to_the_float32_feature_bit_for_bit():
    images = _images()
    stored = encode_camera(stitch_front_cameras_uint8(*images, SMALL_CAMERA), StorageConfig(camera="uint8"))
    assert stored.dtype == torch.uint8 and stored.shape == (3, 16, 64)
    expected = stitch_front_cameras(*images, SMALL_CAMERA)
    np.testing.assert_array_equal(camera_to_float(stored).numpy(), expected)
    # All 256 levels, not only the ones a random picture happens to hit.
    levels = torch.arange(256, dtype=torch.uint8)
    np.testing.assert_array_equal(camera_to_float(levels).numpy(), np.arange(256, dtype=np.float32) / np.float32(255))
    float_stored = encode_camera(stitch_front_cameras_uint8(*images, SMALL_CAMERA), StorageConfig(camera="float32"))
    assert float_stored.dtype == torch.float32
    np.testing.assert_array_equal(float_stored.numpy(), expected)


def _round_trip(value):
    # NAVSIM's dump_feature_target_to_pickle / load_feature_target_from_pickle, in memory.
    return pickle.loads(gzip.decompress(gzip.compress(pickle.dumps(value), compresslevel=1)))


def test_webp_camera_is_a_plain_tensor_in_memory_and_lossless_through_a_pickle():
    image = stitch_front_cameras_uint8(*_images(1), SMALL_CAMERA)
    stored = encode_camera(image, StorageConfig(camera="webp"))
    assert isinstance(stored, WebPImage) and stored.dtype == torch.uint8
    # Every op gives a plain tensor: batching and the network never see the subclass.
    for derived in (stored + 0, stored.unsqueeze(0), torch.stack([stored, stored]), stored.float()):
        assert type(derived) is torch.Tensor
    loaded = _round_trip({"camera_feature": stored})["camera_feature"]
    assert type(loaded) is torch.Tensor and loaded.dtype == torch.uint8
    np.testing.assert_array_equal(loaded.numpy(), image)
    # The pickle holds the WebP, not the pixels (a random picture: WebP cannot shrink it much).
    assert b"WEBP" in pickle.dumps(stored)


def test_sparse_lidar_pickles_occupied_cells_and_restores_the_grid_exactly():
    grid = torch.zeros(14, 64, 64)
    rng = np.random.default_rng(2)
    rows, cols = rng.integers(0, 64, 50), rng.integers(0, 64, 50)
    grid[:, rows, cols] = torch.from_numpy(rng.normal(size=(14, 50)).astype(np.float32))
    grid[3, 0, 0] = 5.0  # a cell with one non-zero channel is kept whole
    for lidar in ("float32", "float16"):
        stored = encode_lidar(grid, StorageConfig(lidar=lidar, sparse_lidar=True))
        assert isinstance(stored, SparseGrid)
        loaded = _round_trip(stored)
        assert type(loaded) is torch.Tensor and loaded.dtype == getattr(torch, lidar)
        torch.testing.assert_close(loaded, grid.to(loaded.dtype), rtol=0, atol=0)
        assert len(pickle.dumps(stored)) < len(pickle.dumps(grid.to(loaded.dtype))) / 10
    dense = encode_lidar(grid, StorageConfig(lidar="float32", sparse_lidar=False))
    assert dense is grid


def test_float16_lidar_is_within_half_precision_and_range_checked():
    feature = torch.linspace(-3.0, 3.0, 1000).reshape(10, 10, 10)
    stored = encode_lidar(feature, StorageConfig(lidar="float16"))
    assert stored.dtype == torch.float16
    decoded = decode_features({"lidar_feature": stored})["lidar_feature"]
    assert decoded.dtype == torch.float32
    # float16 keeps 11 significant bits: relative error <= 2**-11.
    assert torch.all((decoded - feature).abs() <= feature.abs() * 2.0**-11 + 1e-7)
    assert encode_lidar(feature, StorageConfig(lidar="float32", sparse_lidar=False)) is feature
    with pytest.raises(ValueError, match="beyond float16"):
        encode_lidar(torch.tensor([FLOAT16_MAX * 2.0]), StorageConfig(lidar="float16"))


def test_storage_config_names_bad_values():
    with pytest.raises(ValueError, match="StorageConfig.camera"):
        StorageConfig(camera="jpeg")
    with pytest.raises(ValueError, match="StorageConfig.lidar"):
        StorageConfig(lidar="int8")
    with pytest.raises(ValueError, match="StorageConfig.sparse_lidar"):
        StorageConfig(sparse_lidar="yes")
    with pytest.raises(TypeError, match="camera_feature must be uint8 or floating point"):
        camera_to_float(torch.zeros(3, 4, 4, dtype=torch.int64))


def test_builder_writes_the_configured_dtypes_and_all_decode_alike():
    agent_input = _agent_input()
    outputs = {}
    combinations = (("float32", "float32", False), ("uint8", "float32", False), ("webp", "float32", True),
                    ("webp", "float16", True))
    for camera, lidar, sparse in combinations:
        storage = StorageConfig(camera=camera, lidar=lidar, sparse_lidar=sparse)
        config = FeatureConfig(camera=SMALL_CAMERA, pillars=SMALL_PILLARS, storage=storage)
        features = _round_trip(GMFFeatureBuilder(config).compute_features(agent_input))
        assert features["camera_feature"].dtype == (torch.float32 if camera == "float32" else torch.uint8)
        assert features["lidar_feature"].dtype == getattr(torch, lidar)
        assert features["status_feature"].dtype == torch.float32
        outputs[(camera, lidar)] = decode_features(features)
    reference = outputs[("float32", "float32")]
    for key in reference:
        for lossless in (("uint8", "float32"), ("webp", "float32")):
            torch.testing.assert_close(outputs[lossless][key], reference[key], rtol=0, atol=0)
    torch.testing.assert_close(outputs[("webp", "float16")]["lidar_feature"], reference["lidar_feature"],
                               rtol=2.0**-11, atol=1e-7)


def test_float16_lidar_changes_nothing_under_16_mixed(small_agent_config):
    # Under fp16 autocast the LiDAR stem convolution casts its input to float16 anyway, so a run
    # on float16-stored LiDAR sees exactly what a run on the float32 feature sees.
    from navsim_gmf.agent import GMFDriveAgent

    torch.manual_seed(0)
    agent = GMFDriveAgent(small_agent_config()).eval()
    pillars = agent.config.features.pillars
    lidar = torch.randn(1, pillars.num_channels, *pillars.grid_shape)
    backbone = agent.model.backbone
    camera = torch.rand(1, *agent.config.features.camera.output_shape)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.float16):
        exact = backbone(camera, lidar)
        stored = backbone(camera, decode_features({"lidar_feature": lidar.half()})["lidar_feature"])
    for name in ("bev_feature", "bev_feature_upscale"):
        torch.testing.assert_close(getattr(stored, name), getattr(exact, name), rtol=0, atol=0)


def test_default_cache_is_smaller_and_plans_like_the_float32_one(tmp_path, small_agent_config):
    # Through NAVSIM's cache format (gzip level 1 pickle): the default storage writes fewer bytes,
    # and the network plans the same from it as from TransFuser's float32 layout.
    from navsim_gmf.agent import GMFDriveAgent

    agent_input = _agent_input(height=108, width=192)
    torch.manual_seed(0)
    agent = GMFDriveAgent(small_agent_config()).eval()
    config = agent.config.features
    float_config = FeatureConfig(camera=config.camera, pillars=config.pillars,
                                 storage=transfuser_layout())
    sizes, plans = {}, {}
    for name, builder in (("default", GMFFeatureBuilder(config)), ("float32", GMFFeatureBuilder(float_config))):
        path = tmp_path / f"{name}.gz"
        features = builder.compute_features(agent_input)
        with gzip.open(path, "wb", compresslevel=1) as handle:
            pickle.dump(features, handle)
        sizes[name] = path.stat().st_size
        with gzip.open(path, "rb") as handle:
            cached = pickle.load(handle)
        with torch.no_grad():
            torch.manual_seed(1)
            plans[name] = agent({key: value.unsqueeze(0) for key, value in cached.items()})["trajectory"]
    # Random pictures are close to incompressible, so only "smaller" is asserted here; the ratio on
    # real cameras and sweeps is benchmarks/bench_cache.py's (docs/cache.md).
    assert sizes["default"] < sizes["float32"], sizes
    # float16 LiDAR: the plans agree to float16's rounding of the input, not bit for bit.
    torch.testing.assert_close(plans["default"], plans["float32"], rtol=1e-3, atol=1e-3)


def test_histogram_kind_stores_like_transfuser_when_asked():
    config = FeatureConfig(camera=SMALL_CAMERA, pillars=PillarConfig(kind="histogram"), storage=transfuser_layout())
    features = GMFFeatureBuilder(config).compute_features(_agent_input())
    assert {value.dtype for value in features.values()} == {torch.float32}
    assert {type(value) for value in features.values()} == {torch.Tensor}


def test_compact_features_load_through_the_restricted_unpickler_with_their_decoders():
    import io

    from navsim_gmf.common.safe_pickle import UnsafePickleError, safe_load
    from navsim_gmf.features.storage import PICKLE_DECODERS

    config = FeatureConfig(camera=SMALL_CAMERA, pillars=SMALL_PILLARS)
    features = GMFFeatureBuilder(config).compute_features(_agent_input())
    blob = pickle.dumps(features)
    loaded = safe_load(io.BytesIO(blob), records=PICKLE_DECODERS)
    for key, value in features.items():
        assert type(loaded[key]) is torch.Tensor and torch.equal(loaded[key], value), key
    with pytest.raises(UnsafePickleError, match="decode_webp"):
        safe_load(io.BytesIO(blob))
