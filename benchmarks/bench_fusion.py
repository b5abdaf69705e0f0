"""Cost of one fusion stage per variant at BEV grids of 64, 128 and 256 cells per side.

For every variant of `FusionConfig.variant`, plus a full self-attention over all BEV cells (TransFuser's
GPT without its pooling: every BEV cell and the 8 x 32 camera tokens are tokens), this builds one
first-stage fusion block with the same channels for both branches, feeds a camera map 4x wider than
the BEV grid (NAVSIM's 1024 x 256 aspect), and reports:

- forward time (inference: torch.no_grad, modules in training mode), the median over repeats;
- activations: bytes of the distinct tensors autograd saves for backward during one training
  forward (torch.autograd.graph.saved_tensors_hooks), deterministic and device independent; skipped
  when predicted above --max-activation-gib (the BEV-SSM variants at 256 x 256 need several GiB,
  and one such run was OOM-killed on the shared 24 GiB machine);
- peak memory of the inference forward: on CUDA torch.cuda.max_memory_allocated above the pre-forward
  allocation; on CPU the process's peak resident set (Linux VmHWM, reset through
  /proc/self/clear_refs before each forward) above the pre-forward resident set (coarse: small
  forwards are served from memory the allocator already holds);
- the parameter count;
- in parentheses, the growth of each cost over the previous grid (a linear-complexity block grows
  ~4x per doubling of the side, global self-attention ~16x).

The full self-attention baseline runs on its own, smaller grids (--sa-full-grids, default 16 32 64):
at 128 x 128 it has 16.6 k tokens and one CPU forward takes minutes. Measurements whose predicted
time (the previous grid's time x the expected growth) exceeds --max-seconds are skipped and marked.

    PYTHONPATH=. python benchmarks/bench_fusion.py [--channels 64] [--grids 64 128 256] [--threads 1]
"""

from __future__ import annotations

import argparse
import gc
import math
import re
import statistics
import time
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import torch

from navsim_gmf.model.fusion.registry import FUSION_VARIANTS, FusionConfig, build_fusion_stage
from navsim_gmf.model.fusion.variants.sa import SelfAttentionStage
from navsim_gmf.model.fusion.self_attention import SelfAttentionFusion, SelfAttentionFusionConfig

FULL_SELF_ATTENTION = "sa_full_cells"
IMAGE_ASPECT = 4  # camera map width / height, as NAVSIM's stitched 1024 x 256 image
# TransFuser's camera token grid, kept for the full self-attention baseline.
SA_IMAGE_TOKENS = (8, 32)
WARMUP_GRID = 8
KIB = 1024
MIB = 1024 * 1024
GIB = 1024 * MIB
CLEAR_REFS_RESET_PEAK = "5"  # Linux: writing 5 to clear_refs resets VmHWM
DEFAULT_REPEATS = {16: 3, 32: 3, 64: 2}  # grids not listed: one repeat
# Expected cost growth per doubling of the grid side, used to predict (and skip) slow forwards.
LINEAR_GROWTH = 4.0
QUADRATIC_GROWTH = 16.0
# Budget checks: GM-Fusion at 128 may cost at most this multiple of its 64 cost.
GMF_RATIO_TARGET = 4.5
GMF_VARIANT = "gmf"


@dataclass
class Measurement:
    seconds: Optional[float]  # None = skipped
    peak_bytes: Optional[int]
    activation_bytes: Optional[int]


SKIPPED = Measurement(None, None, None)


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
    stage: torch.nn.Module,
    channels: int,
    grid: int,
    repeats: int,
    device: torch.device,
    with_activations: bool,
) -> Measurement:
    """Time and peak of the inference forward; saved activations of a training forward."""
    generator = torch.Generator().manual_seed(0)
    image = torch.randn(1, channels, grid, IMAGE_ASPECT * grid, generator=generator).to(device)
    lidar = torch.randn(1, channels, grid, grid, generator=generator).to(device)
    stage = stage.to(device).train()

    def forward() -> None:
        outputs = stage(image, lidar, [image])
        if device.type == "cuda":
            torch.cuda.synchronize()
        del outputs

    with torch.no_grad():
        # Warm-up at a small grid of the same stage (JIT compilation, kernel selection, caches).
        small = min(grid, WARMUP_GRID)
        small_image = image[..., :small, : IMAGE_ASPECT * small].contiguous()
        if not isinstance(getattr(stage, "module", None), SelfAttentionFusion):  # tokens sized by grid
            stage(small_image, lidar[..., :small, :small].contiguous(), [small_image])
        gc.collect()
        if device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
            forward()
            peak: Optional[int] = torch.cuda.max_memory_allocated() - base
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

    activations: Optional[int] = None
    if with_activations:
        saved: Dict[Tuple[int, int], int] = {}

        def pack(tensor: torch.Tensor) -> torch.Tensor:
            storage = tensor.untyped_storage()
            saved[(storage.data_ptr(), storage.nbytes())] = storage.nbytes()
            return tensor

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
            forward()
        # Parameters are saved too (e.g. by linear layers) but are not activations.
        parameters = {(p.untyped_storage().data_ptr(), p.untyped_storage().nbytes()) for p in stage.parameters()}
        activations = sum(size for key, size in saved.items() if key not in parameters)
    return Measurement(statistics.median(times), peak, activations)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--channels", type=int, default=64)
    parser.add_argument("--grids", type=int, nargs="+", default=[64, 128, 256])
    parser.add_argument("--variants", nargs="+", default=list(FUSION_VARIANTS) + [FULL_SELF_ATTENTION])
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads (1 is fastest on a shared 2-core CPU)")
    parser.add_argument("--sa-full-grids", type=int, nargs="+", default=[16, 32, 64])
    parser.add_argument("--max-seconds", type=float, default=45.0, help="skip a forward predicted to take longer")
    parser.add_argument(
        "--max-activation-gib", type=float, default=1.5,
        help="skip the training forward (activation count) when its activations are predicted larger",
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    grids = sorted(args.grids)
    print(f"device {device}, threads {torch.get_num_threads()}, channels {args.channels}, batch 1")

    results: Dict[Tuple[str, int], Measurement] = {}
    params: Dict[str, int] = {}
    total_start = time.perf_counter()
    for variant in args.variants:
        full = variant == FULL_SELF_ATTENTION
        variant_grids = sorted(args.sa_full_grids) if full else grids
        growth = QUADRATIC_GROWTH if full else LINEAR_GROWTH
        previous: Optional[Tuple[int, Measurement]] = None
        for grid in variant_grids:
            with_activations = True
            if previous is not None:
                factor = growth ** math.log2(grid / previous[0])
                if previous[1].seconds * factor > args.max_seconds:
                    results[variant, grid] = SKIPPED
                    continue
                last_activations = previous[1].activation_bytes
                with_activations = (
                    last_activations is not None and last_activations * LINEAR_GROWTH ** math.log2(grid / previous[0])
                    <= args.max_activation_gib * GIB
                )
            torch.manual_seed(0)
            stage = build_stage(variant, args.channels, grid)
            params.setdefault(variant, sum(p.numel() for p in stage.parameters()))
            result = measure(stage, args.channels, grid, DEFAULT_REPEATS.get(grid, 1), device, with_activations)
            results[variant, grid] = result
            previous = (grid, result)
            del stage
            gc.collect()
            print(f"  {variant:>14} {grid:>4}: {result.seconds * 1e3:9.1f} ms", flush=True)

    all_grids = sorted({grid for _, grid in results})
    print()
    print(
        "| variant | params | "
        + " | ".join(f"{g}² ms" for g in all_grids)
        + " | "
        + " | ".join(f"{g}² act. MiB" for g in all_grids)
        + " | "
        + " | ".join(f"{g}² peak MiB" for g in all_grids)
        + " |"
    )
    print("|" + "---|" * (2 + 3 * len(all_grids)))
    for variant in args.variants:
        cells = [variant, f"{params[variant] / 1e6:.3f} M"]
        for attribute, minimum in (("seconds", 0.0), ("activation_bytes", MIB), ("peak_bytes", MIB)):
            reference: Optional[float] = None
            for grid in all_grids:
                m = results.get((variant, grid))
                value = None if m is None else getattr(m, attribute)
                if m is None:
                    cells.append("")
                elif m.seconds is None:
                    cells.append("skipped")
                elif value is None:
                    cells.append("skipped" if attribute == "activation_bytes" else "n/a")
                else:
                    shown = value * 1e3 if attribute == "seconds" else value / MIB
                    # Growth over the previous grid: x4 per doubling of the side is linear in cells.
                    ratio = f" (x{value / reference:.1f})" if reference and reference > minimum else ""
                    cells.append(f"{shown:.1f}{ratio}")
                reference = value
        print("| " + " | ".join(cells) + " |")

    def growth_of(variant: str, small: int, large: int) -> Optional[float]:
        a, b = results.get((variant, small)), results.get((variant, large))
        if a is None or b is None or a.seconds is None or b.seconds is None:
            return None
        return b.seconds / a.seconds

    print()
    for small, large in zip(grids, grids[1:]):
        ratio = growth_of(GMF_VARIANT, small, large)
        if ratio is not None:
            verdict = "meets" if ratio <= GMF_RATIO_TARGET else "MISSES"
            print(f"GM-Fusion time {large}²/{small}²: x{ratio:.2f} ({verdict} the x{GMF_RATIO_TARGET} target)")
    sa_grids = sorted(args.sa_full_grids)
    for small, large in zip(sa_grids, sa_grids[1:]):
        ratio = growth_of(FULL_SELF_ATTENTION, small, large)
        if ratio is not None:
            print(f"full self-attention time {large}²/{small}²: x{ratio:.2f}")
    print(f"total {time.perf_counter() - total_start:.0f} s")


if __name__ == "__main__":
    main()
