"""Numba CPU kernels for :mod:`navsim_gmf.ops.scan` (imported lazily: importing numba costs ~0.5 s).

Layout: C-contiguous (B, L, D) arrays. Each parallel job owns one batch row and one block of
channels (by default the whole row of D channels, see :func:`channel_block`) and walks t
sequentially, keeping the running state in a small local array; the innermost loop runs over the
block's contiguous channels. The recurrence is sequential in t only, independent across b and d.

Why the kernels index 1-D slices of flattened arrays instead of ``x[b, t, d]``: with 3-D indexing
LLVM did not vectorise the channel loop (it cannot rule out that the output aliases the inputs
through the strided index arithmetic); per-step 1-D slices made the forward 8-12x faster
(measured 12.6 ms -> 1.1 ms for B=8, L=4096, D=64, one thread), on par with ``numpy.add``.

Why whole rows: a job that owns only part of each D-row walks memory with a stride (e.g. 256 of
every 512 bytes at D=128), which the hardware prefetchers serve badly; whole rows make every job's
accesses one sequential stream per array (forward kernel 1.6-2x faster at B=2, D=128; docs/scan.md).

Why the backward is staged: its recurrence runs from t = L-1 down, and walking memory downwards
was measured 1.5-3.3x slower than upwards on a 2-core AMD EPYC (same kernel, same bytes). The backward
therefore works on chunks of rows taken from the top: it copies a chunk's upstream gradient
*upwards* into the chunk of ``grad_u`` and its gates into one small buffer, runs the reverse
recurrence in place in ``grad_u``'s chunk (cache-resident now), then writes ``grad_a`` upwards.
Every memory stream is ascending within a chunk.

Values whose magnitude falls below ``tiny`` are flushed to zero so that products of gates in
(0, 1) never enter the float denormal range, where x86 arithmetic is 10-100x slower. The test is
written ``not (abs(x) < tiny)`` so that NaN propagates instead of being flushed.

Thread safety: no module-level mutable state; each job allocates its own state and staging
buffers, and the kernels release the GIL (``nogil``).
"""

from __future__ import annotations

from typing import Optional, Tuple

import numba
import numpy as np
from numba import prange

# Re-exported: callers (scan.py, tests) reach the thread policy through this kernel module.
from navsim_gmf.ops._numba_threads import MIN_ELEMENTS_PER_THREAD, run_with_threads, threads_for

__all__ = [
    "MIN_ELEMENTS_PER_THREAD", "channel_block", "run_with_threads", "scan_backward", "scan_backward_ref",
    "scan_forward", "threads_for",
]

# Smallest channel block when rows are split across threads: 16 float32 = one 64-byte line.
D_BLOCK_MIN = 16
# Bytes of one backward chunk per array: the chunk of grad_u and the gate buffer (2 x 128 KiB) stay in
# a 1 MiB L2 while the chunk's reverse recurrence runs. Backward / forward kernel at B=2, D=128, one
# thread, L >= 4096 (docs/scan.md "Second pass"): 64 KiB chunks 2.6-3.1, 128 KiB 2.2-2.8, 256 KiB
# 2.2-2.9, 512 KiB 3.0-3.3. Chunks never have fewer rows than:
STAGE_BYTES = 131072
STAGE_MIN_ROWS = 8

_JIT = dict(parallel=True, cache=True, nogil=True, fastmath=False, error_model="numpy", boundscheck=False)
def channel_block(batch: int, width: int, n_threads: Optional[int] = None) -> int:
    """Channels per parallel job for (batch, ., width) arrays: the whole row when there are at
    least as many batch rows as threads (one sequential stream per array per job); otherwise the
    row is split into just enough blocks (multiples of ``D_BLOCK_MIN`` channels) to give every
    thread a job. ``n_threads`` defaults to numba's current thread count (per calling thread).

    Computed here in Python and passed to the kernels: calling ``numba.get_num_threads`` inside
    a kernel would make it uncacheable (numba refuses to cache its ctypes pointer).
    """
    n_threads = numba.get_num_threads() if n_threads is None else n_threads
    if width <= D_BLOCK_MIN or batch >= n_threads:
        return max(width, 1)
    split = min(-(-n_threads // batch), -(-width // D_BLOCK_MIN))
    block = -(-width // split)
    block = -(-block // D_BLOCK_MIN) * D_BLOCK_MIN
    return min(block, width)


@numba.njit(**_JIT)
def scan_forward(a: np.ndarray, u: np.ndarray, h: np.ndarray, tiny: float, block: int) -> None:
    """h[b, 0] = u[b, 0]; h[b, t] = a[b, t] * h[b, t - 1] + u[b, t], written into ``h``.

    ``block``: channels per parallel job, normally :func:`channel_block` (any value >= 1 gives
    the same result).
    """
    batch, length, width = a.shape
    block = max(1, min(block, width))
    n_blocks = (width + block - 1) // block
    zero = h.dtype.type(0)
    a_flat, u_flat, h_flat = a.reshape(-1), u.reshape(-1), h.reshape(-1)
    for job in prange(batch * n_blocks):
        b = job // n_blocks
        d_start = (job % n_blocks) * block
        n = min(block, width - d_start)
        state = np.zeros(block, dtype=h.dtype)  # h_{-1} = 0, so h_0 = u_0 needs no special case
        for t in range(length):
            start = (b * length + t) * width + d_start
            gates = a_flat[start : start + n]
            inputs = u_flat[start : start + n]
            out = h_flat[start : start + n]
            for j in range(n):
                gate = gates[j]
                gate = gate if not (abs(gate) < tiny) else zero
                x = gate * state[j] + inputs[j]
                x = x if not (abs(x) < tiny) else zero
                state[j] = x
                out[j] = x


@numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy", boundscheck=False)
def _copy(out: np.ndarray, x: np.ndarray) -> None:
    for i in range(out.shape[0]):
        out[i] = x[i]


@numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy", boundscheck=False)
def _multiply(out: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
    for i in range(out.shape[0]):
        out[i] = x[i] * y[i]


@numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy", boundscheck=False)
def _stage(out: np.ndarray, x: np.ndarray, gate_out: np.ndarray, gates: np.ndarray, tiny: float) -> None:
    """out = x and gate_out = flushed gates in one loop (two read streams in flight at once, one
    pass instead of two)."""
    zero = gate_out.dtype.type(0)
    for i in range(out.shape[0]):
        out[i] = x[i]
        gate = gates[i]
        gate_out[i] = gate if not (abs(gate) < tiny) else zero


@numba.njit(**_JIT)
def scan_backward(
    a: np.ndarray,
    h: np.ndarray,
    grad_h: np.ndarray,
    grad_u: np.ndarray,
    grad_a: np.ndarray,
    tiny: float,
    block: int,
) -> None:
    """Reverse recurrence g_t = grad_h_t + a_{t+1} g_{t+1}; grad_u = g, grad_a_t = g_t h_{t-1}.

    One pass over the data, in chunks of rows taken from the top (t = L-1 down); per chunk:
    1. upwards, copy grad_h_t into grad_u_t and stage the shifted, flushed gate a_{t+1} (0 for
       t = L-1) into a small buffer;
    2. downwards, in place in grad_u's chunk (cache-resident after step 1):
       g_t = a_{t+1} g_{t+1} + grad_h_t, flushed, with g carried across chunks in ``state``;
    3. upwards, write grad_a_t = g_t h_{t-1} (grad_a_0 = 0: h_{-1} = 0).
    When a job owns whole rows, a chunk is one contiguous span of each array and steps 1 and 3
    are single loops over it. Same operations in the same order as the plain reverse loop
    (:func:`scan_backward_ref`): identical results apart from flushed tiny values.
    ``block`` as in :func:`scan_forward`.
    """
    batch, length, width = a.shape
    block = max(1, min(block, width))
    n_blocks = (width + block - 1) // block
    rows = max(STAGE_MIN_ROWS, STAGE_BYTES // (block * a.itemsize))
    zero = h.dtype.type(0)
    a_flat, h_flat = a.reshape(-1), h.reshape(-1)
    grad_h_flat, grad_u_flat, grad_a_flat = grad_h.reshape(-1), grad_u.reshape(-1), grad_a.reshape(-1)
    for job in prange(batch * n_blocks):
        b = job // n_blocks
        d_start = (job % n_blocks) * block
        n = min(block, width - d_start)
        base = b * length * width + d_start
        whole_rows = n == width  # then a chunk of rows is one contiguous span of memory
        state = np.zeros(block, dtype=h.dtype)  # g_{t+1}: zero above the last step
        gate_stage = np.empty(rows * block, dtype=h.dtype)
        end = length
        while end > 0:
            begin = max(0, end - rows)
            count = end - begin
            top = base + begin * width  # first element of the chunk
            gated = count if end < length else count - 1  # rows t of the chunk with an a_{t+1}
            first = 1 if begin == 0 else 0  # rows of the chunk from `first` on have an h_{t-1}
            # 1. Upwards: grad_u_t = grad_h_t, and stage the flushed a_{t+1}.
            if whole_rows:
                gated_span = gated * width
                _stage(
                    grad_u_flat[top : top + gated_span],
                    grad_h_flat[top : top + gated_span],
                    gate_stage[:gated_span],
                    a_flat[top + width : top + width + gated_span],
                    tiny,
                )
                span = count * width
                _copy(grad_u_flat[top + gated_span : top + span], grad_h_flat[top + gated_span : top + span])
            else:
                for r in range(gated):
                    start = top + r * width
                    _stage(
                        grad_u_flat[start : start + n],
                        grad_h_flat[start : start + n],
                        gate_stage[r * block : r * block + n],
                        a_flat[start + width : start + width + n],
                        tiny,
                    )
                for r in range(gated, count):
                    start = top + r * width
                    _copy(grad_u_flat[start : start + n], grad_h_flat[start : start + n])
            if gated < count:  # t = L-1: nothing follows, so g_{L-1} = grad_h_{L-1}
                last_gates = gate_stage[gated * block : gated * block + n]
                for j in range(n):
                    last_gates[j] = zero
            # 2. Downwards, in place in grad_u's chunk.
            for r in range(count - 1, -1, -1):
                gates = gate_stage[r * block : r * block + n]
                start = top + r * width
                g_row = grad_u_flat[start : start + n]
                for j in range(n):
                    g = gates[j] * state[j] + g_row[j]
                    g = g if not (abs(g) < tiny) else zero
                    state[j] = g
                    g_row[j] = g
            # 3. Upwards: grad_a_t = g_t h_{t-1}.
            if whole_rows:
                span = count * width
                skip = first * width
                previous_h = h_flat[top + skip - width : top + span - width]
                _multiply(grad_a_flat[top + skip : top + span], grad_u_flat[top + skip : top + span], previous_h)
            else:
                for r in range(first, count):
                    start = top + r * width
                    previous_h = h_flat[start - width : start - width + n]
                    _multiply(grad_a_flat[start : start + n], grad_u_flat[start : start + n], previous_h)
            if first:
                first_row = grad_a_flat[base : base + n]
                for j in range(n):
                    first_row[j] = zero
            end = begin


def scan_backward_ref(a: np.ndarray, h: np.ndarray, grad_h: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Plain reference of :func:`scan_backward`: a numpy loop over t (vectorised over B and D),
    no staging, no blocks, no flushing. Returns (grad_u, grad_a) for (B, L, D) inputs."""
    length = a.shape[1]
    grad_u = np.empty_like(grad_h)
    grad_a = np.zeros_like(grad_h)  # grad_a_0 = 0: a_0 is never read
    g = np.zeros_like(grad_h[:, 0]) if length else None
    for t in range(length - 1, -1, -1):
        g = grad_h[:, t] + (a[:, t + 1] * g if t + 1 < length else 0)
        grad_u[:, t] = g
        if t > 0:
            grad_a[:, t] = g * h[:, t - 1]
    return grad_u, grad_a
