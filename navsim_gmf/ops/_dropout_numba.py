"""Numba CPU kernel for :mod:`navsim_gmf.ops.dropout` (imported lazily, as the scan kernels).

One kernel serves the forward and the backward: ``out[i] = x[i] * (scale if keep(i) else 0)``,
where ``keep(i)`` hashes the element's flat index with the call's seed (SplitMix64's output
function), so the backward recomputes the forward's mask instead of storing it, and the result does
not depend on how the index range is split over threads.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import prange

# Re-exported for ops/dropout.py, which reaches every numba helper through this module.
from navsim_gmf.ops._numba_threads import run_with_threads, threads_for

__all__ = ["masked_scale", "run_with_threads", "splitmix64", "threads_for"]

# SplitMix64 (Steele, Lea, Flood 2014; Java's SplittableRandom): the Weyl increment and the two
# multipliers and shifts of its 64-bit finaliser.
SPLITMIX_GAMMA = np.uint64(0x9E3779B97F4A7C15)
SPLITMIX_MUL_1 = np.uint64(0xBF58476D1CE4E5B9)
SPLITMIX_MUL_2 = np.uint64(0x94D049BB133111EB)
SPLITMIX_SHIFT_1 = np.uint64(30)
SPLITMIX_SHIFT_2 = np.uint64(27)
SPLITMIX_SHIFT_3 = np.uint64(31)
_JIT = dict(parallel=True, cache=True, nogil=True, fastmath=False, error_model="numpy", boundscheck=False)


@numba.njit(cache=True, nogil=True, inline="always")
def splitmix64(seed: np.uint64, index: np.uint64) -> np.uint64:
    """The ``index``-th output (from 0) of SplitMix64 started at state ``seed``."""
    z = seed + (index + np.uint64(1)) * SPLITMIX_GAMMA
    z = (z ^ (z >> SPLITMIX_SHIFT_1)) * SPLITMIX_MUL_1
    z = (z ^ (z >> SPLITMIX_SHIFT_2)) * SPLITMIX_MUL_2
    return z ^ (z >> SPLITMIX_SHIFT_3)


@numba.njit(**_JIT)
def masked_scale(
    x: np.ndarray,
    out: np.ndarray,
    seed: np.uint64,
    shift: np.uint64,
    threshold: np.uint64,
    scale,
    run: int,
    run_stride: int,
    offset: int,
    parts_per_run: int,
) -> None:
    """``out[i] = x[i] * (scale if splitmix64(seed, g(i)) >> shift < threshold else 0)`` over 1-D
    arrays, where ``g(i) = (i // run) * run_stride + offset + i % run`` is element i's index in the
    whole tensor whose mask this is: x holds consecutive runs of ``run`` elements of it (a chunk of
    rows of every batch-head of an attention matrix; for a whole tensor ``run = x.size``,
    ``run_stride = offset = 0``).

    A multiply rather than a select, as torch's dropout: a NaN stays NaN where it is dropped.
    Each run is split into ``parts_per_run`` parallel jobs (any value >= 1 gives the same result).
    """
    n_runs = x.shape[0] // run if run > 0 else 0
    parts_per_run = max(1, parts_per_run)
    per_part = (run + parts_per_run - 1) // parts_per_run
    zero = out.dtype.type(0)
    for job in prange(n_runs * parts_per_run):
        run_index = job // parts_per_run
        start = (job % parts_per_run) * per_part
        stop = min(run, start + per_part)
        base = run_index * run
        first = run_index * run_stride + offset
        for j in range(start, stop):
            keep = (splitmix64(seed, np.uint64(first + j)) >> shift) < threshold
            out[base + j] = x[base + j] * (scale if keep else zero)
