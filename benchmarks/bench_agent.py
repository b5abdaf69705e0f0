"""Batch-1 CPU eval forward time of the whole agent: GM-Fusion (``gmf``) against the ``sa`` baseline.

Both agents are built in this process and timed interleaved (gmf, sa, gmf, sa, ...), so load drift
on a shared machine hits both alike; the ratio gmf / sa is the number to read (target: <= 1, i.e.
GM-Fusion no slower than TransFuser-style self-attention fusion). Only the fusion variant differs:
same pillars (14-D), same backbone, neck, heads and planner, so the ratio isolates fusion cost.

    PYTHONPATH=. python benchmarks/bench_agent.py                  # full default config + small preset
    PYTHONPATH=. python benchmarks/bench_agent.py --configs small --repeats 9
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any, Dict, List

import torch

from navsim_gmf.agent import GMFDriveAgent
from navsim_gmf.tools.presets import preset

GMF_VARIANT, BASELINE_VARIANT = "gmf", "sa"
NUM_STATUS = 8
BATCH = 1
DEFAULT_REPEATS = 5
DEFAULT_WARMUP = 1
SEED = 0
MS_PER_S = 1000.0


def agent_config(name: str, variant: str) -> Dict[str, Any]:
    """``full``: every default (ResNet-34, 256 x 1024 camera, 256 x 256 LiDAR), no weight download;
    ``small``: the small_cpu preset."""
    if name == "full":
        config: Dict[str, Any] = {"backbone": {"pretrained": False}}
    elif name == "small":
        config = preset("small_cpu")
    else:
        raise ValueError(f"unknown config {name!r}; use full or small")
    config.setdefault("backbone", {}).setdefault("fusion", {})["variant"] = variant
    config["use_builtin_anchors"] = True
    return config


def batch_one_features(agent: GMFDriveAgent) -> Dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(SEED)
    features = agent.config.features
    pillars = features.pillars
    return {
        "camera_feature": torch.rand(BATCH, *features.camera.output_shape, generator=generator),
        "lidar_feature": torch.rand(BATCH, pillars.num_channels, *pillars.grid_shape, generator=generator),
        "status_feature": torch.rand(BATCH, NUM_STATUS, generator=generator),
    }


def time_forward(agent: GMFDriveAgent, features: Dict[str, torch.Tensor]) -> float:
    start = time.perf_counter()
    with torch.no_grad():
        agent(features)
    return time.perf_counter() - start


def bench_config(name: str, repeats: int, warmup: int) -> Dict[str, Any]:
    agents, inputs = {}, {}
    for variant in (GMF_VARIANT, BASELINE_VARIANT):
        torch.manual_seed(SEED)
        agent = GMFDriveAgent(agent_config(name, variant)).eval()
        agents[variant], inputs[variant] = agent, batch_one_features(agent)
    times: Dict[str, List[float]] = {variant: [] for variant in agents}
    for _ in range(warmup):
        for variant in agents:
            time_forward(agents[variant], inputs[variant])
    for _ in range(repeats):
        for variant in agents:
            times[variant].append(time_forward(agents[variant], inputs[variant]))
    medians = {variant: statistics.median(values) for variant, values in times.items()}
    minima = {variant: min(values) for variant, values in times.items()}
    params = {variant: sum(p.numel() for p in agent.parameters()) for variant, agent in agents.items()}
    return {"config": name, "medians": medians, "minima": minima, "params": params,
            "ratio": medians[GMF_VARIANT] / medians[BASELINE_VARIANT],
            "min_ratio": minima[GMF_VARIANT] / minima[BASELINE_VARIANT]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default="full,small", help="comma-separated: full, small")
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, help="timed forwards per variant (median)")
    parser.add_argument("--warmup", type=int, default=DEFAULT_WARMUP)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {BATCH}, eval, no_grad; "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; median of {args.repeats}")
    # The minimum is reported next to the median: on a shared machine bursts of load last seconds,
    # longer than one forward, and the fastest run is the least disturbed one.
    print(f"{'config':<8}{'gmf ms':>10}{'sa ms':>10}{'gmf/sa':>9}{'gmf min':>10}{'sa min':>10}{'min ratio':>11}"
          f"{'gmf params':>13}{'sa params':>12}")
    for name in args.configs.split(","):
        result = bench_config(name.strip(), args.repeats, args.warmup)
        medians, params = result["medians"], result["params"]
        print(f"{result['config']:<8}{medians[GMF_VARIANT] * MS_PER_S:>10.1f}{medians[BASELINE_VARIANT] * MS_PER_S:>10.1f}"
              f"{result['ratio']:>9.3f}{result['minima'][GMF_VARIANT] * MS_PER_S:>10.1f}"
              f"{result['minima'][BASELINE_VARIANT] * MS_PER_S:>10.1f}{result['min_ratio']:>11.3f}"
              f"{params[GMF_VARIANT]:>13,}{params[BASELINE_VARIANT]:>12,}")


if __name__ == "__main__":
    main()
