"""Time the pillar features against NAVSIM's histogram on the same clouds, in one process.

Baselines, both measured here:
  * ``navsim_histogramdd``: NAVSIM v1.1 TransFuser's LiDAR feature as NAVSIM computes it (z filter,
    split, ``np.histogramdd`` on linspace bins, clip, divide), written out in this file;
  * ``histogram``: this package's histogram variant (bit-identical output, fast path).
Printed: median milliseconds, microseconds per point (linearity in N) and the ratios
``14d / navsim_histogramdd`` and ``14d / histogram`` (<= 1.0 means 14-D is no slower).

Usage: PYTHONPATH=. python benchmarks/bench_pillars.py [--sizes 50000 200000 500000] [--repeats 7]
Numba compiles (or loads its cache) in an untimed warm-up call. Calls are interleaved (one of each
implementation per round) so that load from other processes on a shared machine hits all alike.
"""

from __future__ import annotations

import argparse
import time
from typing import Callable, Dict, List

import numpy as np

from navsim_gmf.features.pillars import (
    NUMBA_AVAILABLE,
    PillarConfig,
    compute_pillar_features,
    grid_edges,
)

DEFAULT_SIZES = (50_000, 200_000, 500_000)
DEFAULT_REPEATS = 7
# Clouds spread a little past the +-32 m grid so that the out-of-grid drop is exercised.
CLOUD_HALF_EXTENT_M = 40.0
CLOUD_Z_RANGE_M = (-2.0, 6.0)
INTENSITY_MAX = 255.0
RING_COUNT = 32
SEED = 0


def random_cloud(num_points: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 6) float32 x, y, z, intensity, ring, lidar_id, like a transposed NAVSIM lidar_pc."""
    cloud = np.zeros((num_points, 6), dtype=np.float32)
    cloud[:, :2] = rng.uniform(-CLOUD_HALF_EXTENT_M, CLOUD_HALF_EXTENT_M, (num_points, 2))
    cloud[:, 2] = rng.uniform(*CLOUD_Z_RANGE_M, num_points)
    cloud[:, 3] = rng.uniform(0.0, INTENSITY_MAX, num_points)
    cloud[:, 4] = rng.integers(0, RING_COUNT, num_points)
    return cloud


def navsim_histogramdd(points: np.ndarray, config: PillarConfig) -> np.ndarray:
    """NAVSIM v1.1 ``_get_lidar_feature``'s computation, as NAVSIM does it (the honest baseline)."""
    x_edges, y_edges = grid_edges(config)
    xyz = points[:, :3]
    xyz = xyz[xyz[:, 2] < config.max_height]
    above = xyz[xyz[:, 2] > config.split_height]
    hist = np.histogramdd(above[:, :2], bins=(x_edges, y_edges))[0]
    hist[hist > config.hist_max_per_pixel] = config.hist_max_per_pixel
    return (hist / config.hist_max_per_pixel)[None].astype(np.float32)


def interleaved_median_ms(
    functions: Dict[str, Callable[[], object]], repeats: int
) -> Dict[str, float]:
    """Median wall time of each function; one call of each per round, so that load from other
    processes on a shared machine hits every contender alike."""
    for function in functions.values():
        function()  # warm-up: numba compile / cache load, first-touch page faults
    times: Dict[str, List[float]] = {name: [] for name in functions}
    for _ in range(repeats):
        for name, function in functions.items():
            start = time.perf_counter()
            function()
            times[name].append(time.perf_counter() - start)
    return {name: 1e3 * float(np.median(values)) for name, values in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=list(DEFAULT_SIZES))
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS)
    args = parser.parse_args()

    backends = ["numba", "numpy"] if NUMBA_AVAILABLE else ["numpy"]
    rng = np.random.default_rng(SEED)
    rows: List[Dict[str, float]] = []
    for size in args.sizes:
        cloud = random_cloud(size, rng)
        functions: Dict[str, Callable[[], object]] = {
            "navsim_histogramdd": lambda cloud=cloud: navsim_histogramdd(cloud, PillarConfig())
        }
        for backend in backends:
            for kind in ("histogram", "8d", "14d"):
                config = PillarConfig(kind=kind, backend=backend)
                functions[f"{kind}[{backend}]"] = (
                    lambda cloud=cloud, config=config: compute_pillar_features(cloud, config)
                )
        timings: Dict[str, float] = interleaved_median_ms(functions, args.repeats)
        timings["N"] = size
        rows.append(timings)

    names = [name for name in rows[0] if name != "N"]
    print(
        f"median ms over {args.repeats} runs "
        f"(random clouds, +-{CLOUD_HALF_EXTENT_M:g} m, 256x256 grid)"
    )
    print(f"{'N':>8} " + " ".join(f"{name:>20}" for name in names))
    for row in rows:
        print(f"{int(row['N']):>8} " + " ".join(f"{row[name]:>20.2f}" for name in names))
    print("\nmicroseconds per point (constant = linear in N)")
    for row in rows:
        per_point = " ".join(f"{1e3 * row[name] / row['N']:>20.4f}" for name in names)
        print(f"{int(row['N']):>8} " + per_point)
    print("\nratios (<= 1.0: 14-D no slower than the baseline)")
    for row in rows:
        for backend in backends:
            fourteen = row[f"14d[{backend}]"]
            print(
                f"{int(row['N']):>8}  14d[{backend}] / navsim_histogramdd = "
                f"{fourteen / row['navsim_histogramdd']:.3f}   "
                f"14d[{backend}] / histogram[{backend}] = "
                f"{fourteen / row[f'histogram[{backend}]']:.3f}"
            )


if __name__ == "__main__":
    main()
