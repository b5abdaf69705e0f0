"""Cached features per sample: bytes and load time, ours against TransFuser's, on real sensor data.

The sample is the nuScenes sweep and three front cameras in ../shared/data/nuscenes_sample (or
``--sample DIR``). Each builder's features are written exactly as NAVSIM's
``dump_feature_target_to_pickle`` writes them (pickle in gzip, level 1) and read back as NAVSIM's
dataset does (gzip + unpickle), plus our decoding to float32 (``features.storage.decode_features``),
which the network runs on every batch. Rows:

  transfuser           NAVSIM's TransfuserFeatureBuilder when NAVSIM is importable; otherwise our
                       histogram builder with float32 camera, bit-identical to it
                       (tests/test_builders.py), labelled ``transfuser_layout``
  14d <camera>/<lidar>[/sparse]  our 14-D pillars in the storage options of features.storage

Printed: bytes per sample, their ratio to TransFuser's, median load (+ decode) time per sample and
its ratio, the builder's own time per sample (compute_features) and the time to write the pickle
(where the WebP / sparse encoding runs): what caching spends per token besides reading the logs.

    PYTHONPATH=. python benchmarks/bench_cache.py [--repeats 15] [--sample DIR]
"""

from __future__ import annotations

import argparse
import gzip
import io
import pickle
import statistics
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable, Dict, List, Tuple

import numpy as np
import torch

from navsim_gmf.features.builders import FeatureConfig, GMFFeatureBuilder
from navsim_gmf.features.pillars import PillarConfig
from navsim_gmf.features.storage import StorageConfig, decode_features, transfuser_layout

DEFAULT_SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes_sample"
# NAVSIM's dump_feature_target_to_pickle.
NAVSIM_GZIP_LEVEL = 1
NUSCENES_POINT_COLUMNS = 5
DEFAULT_REPEATS = 15
MS_PER_S = 1000.0
CAMERA_TAGS = {"cam_l0": "CAM_FRONT_LEFT", "cam_f0": "CAM_FRONT", "cam_r0": "CAM_FRONT_RIGHT"}
NUM_HISTORY_FRAMES = 4


# TransFuser's layout with 14-D pillars, then one change at a time, then the default.
STORAGE_ROWS = (
    transfuser_layout(),
    StorageConfig(camera="uint8", lidar="float32", sparse_lidar=False),
    StorageConfig(camera="webp", lidar="float32", sparse_lidar=False),
    StorageConfig(camera="webp", lidar="float32", sparse_lidar=True),
    StorageConfig(camera="webp", lidar="float16", sparse_lidar=False),
    StorageConfig(camera="uint8", lidar="float16", sparse_lidar=True),
    StorageConfig(),
)


def load_sample(sample: Path) -> Tuple[Dict[str, np.ndarray], np.ndarray]:
    """The three front images (H, W, 3) uint8 and the sweep in the ego frame as NAVSIM's (6, N)
    lidar_pc (x, y, z, intensity, ring, lidar id 0)."""
    from PIL import Image

    images = {}
    for name, tag in CAMERA_TAGS.items():
        (path,) = sorted(sample.glob(f"*__{tag}__*.jpg"))
        images[name] = np.asarray(Image.open(path).convert("RGB"))
    sweep = next(sample.glob("*LIDAR_TOP*.pcd.bin"))
    points = np.fromfile(sweep, dtype=np.float32).reshape(-1, NUSCENES_POINT_COLUMNS)
    with open(next(sample.glob("*.pkl")), "rb") as handle:
        info = pickle.load(handle)
    lidar2ego = np.asarray(info["data_list"][0]["lidar_points"]["lidar2ego"], dtype=np.float64)
    xyz = points[:, :3].astype(np.float64) @ lidar2ego[:3, :3].T + lidar2ego[:3, 3]
    cloud = np.zeros((6, len(points)), dtype=np.float32)
    cloud[:3] = xyz.T
    cloud[3:5] = points[:, 3:5].T
    return images, cloud


def agent_input(images: Dict[str, np.ndarray], cloud: np.ndarray) -> Any:
    """A NAVSIM AgentInput when NAVSIM is importable (TransFuser's builder needs the real one), else
    a look-alike with the attributes our builder reads."""
    status = dict(
        ego_pose=np.zeros(3), ego_velocity=np.array([5.0, 0.0], dtype=np.float32),
        ego_acceleration=np.zeros(2, dtype=np.float32), driving_command=np.array([0, 1, 0, 0]),
    )
    try:
        from navsim.common.dataclasses import AgentInput, Camera, Cameras, EgoStatus, Lidar
    except ImportError:
        camera = SimpleNamespace(**{name: SimpleNamespace(image=image) for name, image in images.items()},
                                 cam_l1=None, cam_l2=None, cam_r1=None, cam_r2=None, cam_b0=None)
        frames = [SimpleNamespace(**status)] * NUM_HISTORY_FRAMES
        return SimpleNamespace(ego_statuses=frames, cameras=[camera] * NUM_HISTORY_FRAMES,
                               lidars=[SimpleNamespace(lidar_pc=cloud)] * NUM_HISTORY_FRAMES), False
    empty = Camera()
    cameras = Cameras(**{name: Camera(image=images[name]) if name in images else empty
                         for name in ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")})
    frames = [EgoStatus(**status)] * NUM_HISTORY_FRAMES
    return AgentInput(ego_statuses=frames, cameras=[cameras] * NUM_HISTORY_FRAMES,
                      lidars=[Lidar(cloud)] * NUM_HISTORY_FRAMES), True


def builders(navsim_available: bool) -> Dict[str, Callable[[Any], Dict[str, torch.Tensor]]]:
    rows: Dict[str, Callable[[Any], Dict[str, torch.Tensor]]] = {}
    if navsim_available:
        from navsim.agents.transfuser.transfuser_config import TransfuserConfig
        from navsim.agents.transfuser.transfuser_features import TransfuserFeatureBuilder

        rows["transfuser"] = TransfuserFeatureBuilder(TransfuserConfig()).compute_features
    else:
        layout = FeatureConfig(pillars=PillarConfig(kind="histogram"), storage=transfuser_layout())
        rows["transfuser_layout"] = GMFFeatureBuilder(layout).compute_features
    for storage in STORAGE_ROWS:
        label = f"14d {storage.camera}/{storage.lidar}{'/sparse' if storage.sparse_lidar else ''}"
        if storage == StorageConfig():
            label += " (default)"
        rows[label] = GMFFeatureBuilder(FeatureConfig(storage=storage)).compute_features
    return rows


def dump(features: Dict[str, torch.Tensor]) -> bytes:
    buffer = io.BytesIO()
    with gzip.GzipFile(fileobj=buffer, mode="wb", compresslevel=NAVSIM_GZIP_LEVEL) as handle:
        pickle.dump(features, handle)
    return buffer.getvalue()


def load(blob: bytes) -> Dict[str, torch.Tensor]:
    with gzip.GzipFile(fileobj=io.BytesIO(blob), mode="rb") as handle:
        return decode_features(pickle.load(handle))


def median_seconds(function: Callable[[], Any], repeats: int) -> float:
    function()  # warm-up (numba compile / cache load, allocator)
    times: List[float] = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sample", type=Path, default=DEFAULT_SAMPLE, help="folder of the nuScenes sample")
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, help="timed repeats (median)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if not args.sample.is_dir():
        raise SystemExit(f"no sample folder {args.sample}: pass --sample DIR")

    images, cloud = load_sample(args.sample)
    sample, navsim_available = agent_input(images, cloud)
    rows = builders(navsim_available)
    results = {}
    for name, build in rows.items():
        features = build(sample)
        blob = dump(features)
        results[name] = dict(
            bytes=len(blob),
            dump_s=median_seconds(lambda features=features: dump(features), max(3, args.repeats // 3)),
            load_s=median_seconds(lambda blob=blob: load(blob), args.repeats),
            build_s=median_seconds(lambda build=build: build(sample), max(3, args.repeats // 3)),
            dtypes=", ".join(f"{key} {str(value.dtype).replace('torch.', '')}" for key, value in features.items()),
        )
    baseline = results[next(iter(rows))]
    print(f"sample: {args.sample.name}, {cloud.shape[1]} points, cameras {images['cam_f0'].shape}; "
          f"NAVSIM {'importable' if navsim_available else 'absent (baseline = transfuser_layout)'}")
    print(f"{'row':<40} {'MB/sample':>9} {'ratio':>6} {'load ms':>8} {'ratio':>6} {'build ms':>9} {'dump ms':>8}"
          "  stored dtypes")
    for name, row in results.items():
        print(f"{name:<40} {row['bytes'] / 1e6:>9.3f} {row['bytes'] / baseline['bytes']:>6.2f} "
              f"{row['load_s'] * MS_PER_S:>8.2f} {row['load_s'] / baseline['load_s']:>6.2f} "
              f"{row['build_s'] * MS_PER_S:>9.1f} {row['dump_s'] * MS_PER_S:>8.1f}  {row['dtypes']}")


if __name__ == "__main__":
    main()
