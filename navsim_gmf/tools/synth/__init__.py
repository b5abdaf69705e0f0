"""Procedural driving world written in NAVSIM's on-disk format, with nuPlan GPKG maps and a reader.

`generate_split(out_root, ...)` writes `navsim_logs/<split>`, `sensor_blobs/<split>` and `maps/`
(use it as NUPLAN_MAPS_ROOT); `synth_main(argv)` is the `navsim-gmf synth` console entry;
`navsim_gmf.tools.synth.reader.SynthSceneLoader` reads a split back without NAVSIM.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np

from navsim_gmf.common.atomic import atomic_write_text, prepare_output_folder
from navsim_gmf.tools.synth.cameras import CameraConfig
from navsim_gmf.tools.synth.lidar import LidarConfig
from navsim_gmf.tools.synth.manifest import MANIFEST_NAME, IncompleteSplitError, check_split, split_manifest
from navsim_gmf.tools.synth.nuplan_map import GpkgConfig, write_nuplan_maps
from navsim_gmf.tools.synth.roadmap import build_road_map
from navsim_gmf.tools.synth.world import WorldConfig, simulate_log
from navsim_gmf.tools.synth.writer import WriterConfig, write_log

MAPS_FOLDER = "maps"
LOGS_FOLDER, BLOBS_FOLDER = "navsim_logs", "sensor_blobs"
LOG_NAME_FORMAT = "synth-{split}-{index:04d}"
@dataclass
class SplitInfo:
    """Where a generated split lives."""

    out_root: Path
    logs_path: Path  # navsim_logs/<split>  (NAVSIM's data_path)
    sensor_blobs_path: Path  # sensor_blobs/<split>
    maps_root: Path  # NUPLAN_MAPS_ROOT
    log_names: List[str] = field(default_factory=list)


def generate_split(out_root, split: str = "mini", num_logs: int = 2, frames_per_log: int = 40, seed: int = 0,
                   image_size: Tuple[int, int] = (1080, 1920), map_location: str = "us-nv-las-vegas-strip",
                   world: Optional[WorldConfig] = None, lidar: Optional[LidarConfig] = None,
                   write_cameras: bool = True, write_lidar: bool = True, write_maps: bool = True,
                   gpkg: Optional[GpkgConfig] = None, overwrite: bool = False) -> SplitInfo:
    """Simulates `num_logs` logs of `frames_per_log` 2 Hz frames and writes them with the maps.

    NAVSIM's SceneLoader cuts logs into scenes of num_history + num_future frames (4 + 10 by default),
    so `frames_per_log` >= 14 gives at least one scene per log. Same seed -> identical output.
    The split's manifest is written last: until then the reader refuses the split.

    :param overwrite: replace an existing split of this name (its logs and sensor files); without it
        an existing, non-empty split raises OutputExistsError.
    """
    if num_logs < 1 or frames_per_log < 1:
        raise ValueError(f"num_logs and frames_per_log must be >= 1, got {num_logs}, {frames_per_log}")
    if not split or "/" in split:
        raise ValueError(f"split must be a plain folder name, got {split!r}")
    world = world or WorldConfig()
    writer = WriterConfig(camera=CameraConfig(image_size=tuple(image_size)), lidar=lidar or LidarConfig(),
                          map_location=map_location, write_cameras=write_cameras, write_lidar=write_lidar)
    out_root = Path(out_root)
    logs_path, blobs_path = out_root / LOGS_FOLDER / split, out_root / BLOBS_FOLDER / split
    for folder in (logs_path, blobs_path):
        prepare_output_folder(folder, overwrite, f"navsim-gmf synth (split {split!r})")
    road_map = build_road_map(world.map)
    maps_root = out_root / MAPS_FOLDER
    if write_maps:
        write_nuplan_maps(road_map, maps_root, gpkg)
    seeds = np.random.SeedSequence(seed).spawn(num_logs)
    names = []
    for index, log_seed in enumerate(seeds):
        sim_seed, write_seed = log_seed.spawn(2)
        sim = simulate_log(world, int(sim_seed.generate_state(1)[0]), frames_per_log, road_map)
        name = LOG_NAME_FORMAT.format(split=split, index=index)
        write_log(sim, out_root, split, name, index, writer, np.random.default_rng(write_seed))
        names.append(name)
    atomic_write_text(logs_path / MANIFEST_NAME, json.dumps(split_manifest(logs_path, blobs_path, names), indent=1))
    return SplitInfo(out_root, logs_path, blobs_path, maps_root, names)


def synth_main(argv: Optional[Sequence[str]] = None) -> int:
    """`navsim-gmf synth --out DIR [--split mini] [--logs N] [--frames N] [--seed S] [--height H --width W]`."""
    parser = argparse.ArgumentParser(prog="navsim-gmf synth", description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path, help="output root (navsim_logs/, sensor_blobs/, maps/)")
    parser.add_argument("--split", default="mini")
    parser.add_argument("--logs", type=int, default=2)
    parser.add_argument("--frames", type=int, default=40, help="2 Hz frames per log (>= 14 for one scene)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--height", type=int, default=1080)
    parser.add_argument("--width", type=int, default=1920)
    parser.add_argument("--location", default="us-nv-las-vegas-strip")
    parser.add_argument("--no-cameras", action="store_true")
    parser.add_argument("--no-lidar", action="store_true")
    parser.add_argument("--no-maps", action="store_true", help="skip the GPKG maps (e.g. already written)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing split of this name (default: refuse to mix two runs)")
    args = parser.parse_args(argv)
    info = generate_split(args.out, args.split, args.logs, args.frames, args.seed, (args.height, args.width),
                          args.location, write_cameras=not args.no_cameras, write_lidar=not args.no_lidar,
                          write_maps=not args.no_maps, overwrite=args.overwrite)
    print(f"wrote {len(info.log_names)} logs to {info.logs_path}")
    print(f"export NUPLAN_MAPS_ROOT={info.maps_root} NUPLAN_MAP_VERSION=nuplan-maps-v1.0")
    print(f"export OPENSCENE_DATA_ROOT={info.out_root}")
    return 0


__all__ = ["SplitInfo", "generate_split", "check_split", "IncompleteSplitError", "synth_main", "WorldConfig", "LidarConfig", "CameraConfig",
           "GpkgConfig"]
