"""Speed of navsim_gmf.ops.diagonal_scan, as ratios to baselines measured in this process.

Prints, per size typical of the model (B = scan directions x batch):
  fwd / cumsum      forward time over torch.cumsum on the same tensor (target <= 1.0)
  (fwd+bwd) / fwd   forward + backward (dense upstream gradient) over forward (target <= 3)
  ref loop          the Python reference loop, forward only, on a shorter sequence, as a ratio
                    to the backend's forward on that same shorter tensor

Usage: PYTHONPATH=. python benchmarks/bench_scan.py [--repeats N] [--backends numba,torch]
                                                    [--threads N] [--clock wall|cpu]
On a shared machine, ``--threads 1 --clock cpu`` gives the most stable ratios.
Runs in well under a minute on 2 cores. Times are the minimum over repeats (the machine is shared;
the minimum is the least noisy estimate of the cost itself).
"""

from __future__ import annotations

import argparse
import time
from typing import Callable, List, Tuple

import torch

from navsim_gmf.ops.scan import diagonal_scan, diagonal_scan_ref, numba_available, scan_backend

# (B, L, D): B = directions x batch as the fusion blocks stack them.
SIZES: List[Tuple[int, int, int]] = [(8, 4096, 64), (8, 1024, 128), (4, 16384, 64)]
# The reference loop costs ~10 us per step: time it on this many steps only.
REF_LENGTH = 512
DEFAULT_REPEATS = 10
# Gates of a trained SSM sit mostly in (0.5, 1): exp(delta * A) with small delta.
GATE_LOW, GATE_HIGH = 0.5, 1.0


# Clock used by best_time: wall time by default; "cpu" (process CPU time, page faults included)
# with --threads 1 is immune to the waits of a shared, oversubscribed machine.
CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
_clock = CLOCKS["wall"]


def best_time(fn: Callable[[], object], repeats: int) -> float:
    """Minimum time of ``fn`` over ``repeats`` runs after one warm-up, in seconds."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        start = _clock()
        fn()
        best = min(best, _clock() - start)
    return best


def make_inputs(batch: int, length: int, width: int, generator: torch.Generator):
    gates = GATE_LOW + (GATE_HIGH - GATE_LOW) * torch.rand(batch, length, width, generator=generator)
    inputs = torch.randn(batch, length, width, generator=generator)
    grad_out = torch.randn(batch, length, width, generator=generator)
    return gates, inputs, grad_out


def bench_size(size: Tuple[int, int, int], backends: List[str], repeats: int) -> None:
    batch, length, width = size
    generator = torch.Generator().manual_seed(0)
    gates, inputs, grad_out = make_inputs(batch, length, width, generator)
    cumsum_s = best_time(lambda: torch.cumsum(inputs, dim=1), repeats)
    print(f"B={batch} L={length} D={width}: torch.cumsum {cumsum_s * 1e3:.2f} ms")
    short_gates, short_inputs = gates[:, :REF_LENGTH].contiguous(), inputs[:, :REF_LENGTH].contiguous()
    ref_s = best_time(lambda: diagonal_scan_ref(short_gates, short_inputs), max(1, repeats // 2))
    gates_leaf = gates.clone().requires_grad_(True)
    inputs_leaf = inputs.clone().requires_grad_(True)

    def forward_backward():
        out = diagonal_scan(gates_leaf, inputs_leaf)
        return torch.autograd.grad(out, (gates_leaf, inputs_leaf), grad_out)

    for backend in backends:
        with scan_backend(backend):
            fwd_s = best_time(lambda: diagonal_scan(gates, inputs), repeats)
            fwd_bwd_s = best_time(forward_backward, repeats)
            short_s = best_time(lambda: diagonal_scan(short_gates, short_inputs), repeats)
        print(
            f"  {backend:6s} fwd {fwd_s * 1e3:8.2f} ms = {fwd_s / cumsum_s:5.2f}x cumsum | "
            f"fwd+bwd {fwd_bwd_s * 1e3:8.2f} ms = {fwd_bwd_s / fwd_s:5.2f}x fwd | "
            f"ref loop at L={REF_LENGTH}: {ref_s * 1e3:.1f} ms = {ref_s / short_s:.0f}x {backend}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS)
    # The torch backend is the CPU fallback (numba missing) and the CUDA path; on CPU it is ~50x
    # slower than numba, so it is only timed when asked for, to keep the default run short.
    parser.add_argument("--backends", default="numba" if numba_available() else "torch")
    parser.add_argument("--threads", type=int, default=0, help="torch and numba threads (0: leave)")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall")
    args = parser.parse_args()
    global _clock
    _clock = CLOCKS[args.clock]
    backends = args.backends.split(",")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    # Compile / warm every backend once before timing anything.
    warm = torch.rand(2, 8, 4, requires_grad=True)
    for backend in backends:
        with scan_backend(backend):
            diagonal_scan(warm, warm).sum().backward()
    threads = f"torch threads {torch.get_num_threads()}"
    if numba_available():
        import numba

        if args.threads > 0:
            numba.set_num_threads(args.threads)
        threads += f", numba threads {numba.get_num_threads()}"
        if "numba" in backends:
            threads += f" ({numba.threading_layer()} layer)"
    print(f"diagonal_scan benchmark, float32, CPU; {threads}; min {args.clock} time of {args.repeats} runs")
    for size in SIZES:
        bench_size(size, backends, args.repeats)


if __name__ == "__main__":
    main()
