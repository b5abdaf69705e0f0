"""Cost of one fusion stage per variant at BEV grids of 64, 128 and 256 cells per side.

For every variant of `FusionConfig.variant`, plus a full self-attention over all BEV cells (TransFuser's
GPT without its pooling: every BEV cell and the 8 x 32 camera tokens are tokens), this builds one
first-stage fusion block with the same channels for both branches, feeds a camera map 4x wider than
the BEV grid (NAVSIM's 1024 x 256 aspect), and reports:

- forward time (training mode, autograd on: the activations a training step keeps), the median
  over repeats;
- peak memory of that forward: on CUDA torch.cuda.max_memory_allocated above the pre-forward
  allocation; on CPU the process's peak resident set (Linux VmHWM, reset through
  /proc/self/clear_refs before each forward) above the pre-forward resident set;
- the parameter count;
- the ratio of each cost to the same variant's cost at the smallest grid (a linear-complexity block
  grows ~4x per doubling of the side, global self-attention ~16x).

Measurements whose predicted time (previous grid x the growth of the previous step) exceeds
--max-seconds are skipped and marked, so the whole run stays within a few minutes on 2 CPU cores.

    PYTHONPATH=. python benchmarks/bench_fusion.py [--channels 64] [--grids 64 128 256] [--threads 1]
"""

from __future__ import annotations

import argparse
import gc
import os
import re
import statistics
import time
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Tuple

import torch

from navsim_gmf.model.fusion import FUSION_VARIANTS, FusionConfig, SelfAttentionStage, build_fusion_stage
from navsim_gmf.model.fusion.self_attention import SelfAttentionFusion, SelfAttentionFusionConfig

FULL_SELF_ATTENTION = "sa_full_cells"
IMAGE_ASPECT = 4  # camera map width / height, as NAVSIM's stitched 1024 x 256 image
# TransFuser's camera token grid, kept for the full self-attention baseline.
SA_IMAGE_TOKENS = (8, 32)
KIB = 1024
MIB = 1024 * 1024
CLEAR_REFS_RESET_PEAK = "5"  # Linux: writing 5 to clear_refs resets VmHWM
DEFAULT_REPEATS = {64: 3, 128: 2, 256: 1}
# Budget checks: GM-Fusion at 128 may cost at most this multiple of its 64 cost.
GMF_RATIO_TARGET = 4.5
GMF_VARIANT = "gmf"


@dataclass
class Measurement:
    seconds: Optional[float]  # None = skipped
    peak_bytes: Optional[int]


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as status:
        return int(re.search(rf"{field}:\s+(\d+)", status.read()).group(1))


def _reset_peak_rss() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as clear_refs:
            clear_refs.write(CLEAR_REFS_RESET_PEAK)
        return True
    except OSError:
        return False


def build_stage(variant: str, channels: int, grid: int) -> torch.nn.Module:
    if variant == FULL_SELF_ATTENTION:
        config = SelfAttentionFusionConfig(
            image_token_height=SA_IMAGE_TOKENS[0],
            image_token_width=SA_IMAGE_TOKENS[1],
            lidar_token_height=grid,
            lidar_token_width=grid,
        )
        return SelfAttentionStage(channels, channels, SelfAttentionFusion(config, channels, channels))
    return build_fusion_stage(FusionConfig(variant=variant), channels, channels, 0)


def measure(
    stage: torch.nn.Module, channels: int, grid: int, repeats: int, device: torch.device
) -> Measurement:
    generator = torch.Generator().manual_seed(0)
    image = torch.randn(1, channels, grid, IMAGE_ASPECT * grid, generator=generator).to(device)
    lidar = torch.randn(1, channels, grid, grid, generator=generator).to(device)
    stage = stage.to(device).train()

    def forward() -> None:
        outputs = stage(image, lidar, [image])
        if device.type == "cuda":
            torch.cuda.synchronize()
        del outputs

    # Warm-up at a small grid of the same stage (JIT compilation, kernel selection, caches).
    small = min(grid, 8)
    stage(image[..., :small, : IMAGE_ASPECT * small].contiguous(), lidar[..., :small, :small].contiguous(), [image[..., :small, : IMAGE_ASPECT * small].contiguous()])
    gc.collect()
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        forward()
        peak = torch.cuda.max_memory_allocated() - base
    else:
        base = _status_kib("VmRSS")
        peak = None
        if _reset_peak_rss():
            forward()
            peak = (_status_kib("VmHWM") - base) * KIB
    times: List[float] = []
    for _ in range(repeats):
        start = time.perf_counter()
        forward()
        times.append(time.perf_counter() - start)
    return Measurement(statistics.median(times), peak)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--channels", type=int, default=64)
    parser.add_argument("--grids", type=int, nargs="+", default=[64, 128, 256])
    parser.add_argument("--variants", nargs="+", default=list(FUSION_VARIANTS) + [FULL_SELF_ATTENTION])
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads (1 is fastest on a shared 2-core CPU)")
    parser.add_argument("--max-seconds", type=float, default=25.0, help="skip a forward predicted to take longer")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    grids = sorted(args.grids)
    print(f"device {device}, threads {torch.get_num_threads()}, channels {args.channels}, batch 1, training-mode forward")

    results: Dict[Tuple[str, int], Measurement] = {}
    params: Dict[str, int] = {}
    total_start = time.perf_counter()
    for variant in args.variants:
        previous: List[float] = []
        for grid in grids:
            predicted = None
            if len(previous) >= 2:
                predicted = previous[-1] * previous[-1] / previous[-2]
            elif previous:
                predicted = previous[-1] * 4.0
            if predicted is not None and predicted > args.max_seconds:
                results[variant, grid] = Measurement(None, None)
                continue
            torch.manual_seed(0)
            stage = build_stage(variant, args.channels, grid)
            params.setdefault(variant, sum(p.numel() for p in stage.parameters()))
            result = measure(stage, args.channels, grid, DEFAULT_REPEATS.get(grid, 1), device)
            results[variant, grid] = result
            previous.append(result.seconds)
            del stage
            gc.collect()
            print(f"  {variant:>14} {grid:>4}: {result.seconds * 1e3:9.1f} ms", flush=True)

    header = f"| variant | params | " + " | ".join(f"{g}x{g} ms (x{grids[0]})" for g in grids)
    header += " | " + " | ".join(f"{g}x{g} peak MiB (x{grids[0]})" for g in grids) + " |"
    print()
    print(header)
    print("|" + "---|" * (2 + 2 * len(grids)))
    for variant in args.variants:
        base = results[variant, grids[0]]
        cells = [variant, f"{params[variant] / 1e6:.3f} M"]
        for grid in grids:
            m = results[variant, grid]
            cells.append("skipped" if m.seconds is None else f"{m.seconds * 1e3:.1f} (x{m.seconds / base.seconds:.1f})")
        for grid in grids:
            m = results[variant, grid]
            if m.peak_bytes is None or base.peak_bytes in (None, 0):
                cells.append("n/a" if m.seconds is not None else "skipped")
            else:
                cells.append(f"{m.peak_bytes / MIB:.1f} (x{m.peak_bytes / base.peak_bytes:.1f})")
        print("| " + " | ".join(cells) + " |")

    if len(grids) >= 2 and (GMF_VARIANT, grids[1]) in results:
        small, large = results[GMF_VARIANT, grids[0]], results[GMF_VARIANT, grids[1]]
        if small.seconds and large.seconds:
            ratio = large.seconds / small.seconds
            verdict = "meets" if ratio <= GMF_RATIO_TARGET else "MISSES"
            print(f"\nGM-Fusion time {grids[1]}/{grids[0]}: x{ratio:.2f} ({verdict} the x{GMF_RATIO_TARGET} target)")
        if (FULL_SELF_ATTENTION, grids[1]) in results:
            a, b = results[FULL_SELF_ATTENTION, grids[0]], results[FULL_SELF_ATTENTION, grids[1]]
            if a.seconds and b.seconds:
                print(f"full self-attention time {grids[1]}/{grids[0]}: x{b.seconds / a.seconds:.2f}")
    print(f"total {time.perf_counter() - total_start:.0f} s")


if __name__ == "__main__":
    main()
