"""Numba CPU kernels for :mod:`navsim_gmf.ops.scan` (imported lazily: importing numba costs ~0.5 s).

Layout: C-contiguous (B, L, D) arrays. Each parallel job owns one batch row and one block of
``D_BLOCK`` channels and walks t sequentially, keeping the running state in a small local array;
the innermost loop runs over the block's contiguous channels. The recurrence is sequential in t
only, independent across b and d.

Why the kernels index 1-D slices of flattened arrays instead of ``x[b, t, d]``: with 3-D indexing
LLVM did not vectorise the channel loop (it cannot rule out that the output aliases the inputs
through the strided index arithmetic); per-step 1-D slices made the forward 8-12x faster
(measured 12.6 ms -> 1.1 ms for B=8, L=4096, D=64, one thread), on par with ``numpy.add``.

Values whose magnitude falls below ``tiny`` are flushed to zero so that products of gates in
(0, 1) never enter the float denormal range, where x86 arithmetic is 10-100x slower. The test is
written ``not (abs(x) < tiny)`` so that NaN propagates instead of being flushed.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import prange

# Channels per parallel job: 64 float32 = 256 B = four cache lines per time step, long enough for
# the vector loop, short enough that B=1 inference still splits D=128+ over two or more threads.
D_BLOCK = 64

_JIT = dict(parallel=True, cache=True, nogil=True, fastmath=False, error_model="numpy", boundscheck=False)


@numba.njit(**_JIT)
def scan_forward(a: np.ndarray, u: np.ndarray, h: np.ndarray, tiny: float) -> None:
    """h[b, 0] = u[b, 0]; h[b, t] = a[b, t] * h[b, t - 1] + u[b, t], written into ``h``."""
    batch, length, width = a.shape
    n_blocks = (width + D_BLOCK - 1) // D_BLOCK
    zero = h.dtype.type(0)
    a_flat, u_flat, h_flat = a.reshape(-1), u.reshape(-1), h.reshape(-1)
    for job in prange(batch * n_blocks):
        b = job // n_blocks
        d_start = (job % n_blocks) * D_BLOCK
        n = min(D_BLOCK, width - d_start)
        state = np.zeros(D_BLOCK, dtype=h.dtype)  # h_{-1} = 0, so h_0 = u_0 needs no special case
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


@numba.njit(**_JIT)
def scan_backward(
    a: np.ndarray,
    h: np.ndarray,
    grad_h: np.ndarray,
    grad_u: np.ndarray,
    grad_a: np.ndarray,
    tiny: float,
) -> None:
    """Reverse recurrence g_t = grad_h_t + a_{t+1} g_{t+1}; grad_u = g, grad_a_t = g_t h_{t-1}.

    The same walk as :func:`scan_forward`, run from t = L-1 down with the gates shifted by one
    step, fused with the grad_a product so that the backward reads each input once
    (grad_a_0 = 0 because h_{-1} = 0).
    """
    batch, length, width = a.shape
    n_blocks = (width + D_BLOCK - 1) // D_BLOCK
    zero = h.dtype.type(0)
    a_flat, h_flat = a.reshape(-1), h.reshape(-1)
    grad_h_flat, grad_u_flat, grad_a_flat = grad_h.reshape(-1), grad_u.reshape(-1), grad_a.reshape(-1)
    for job in prange(batch * n_blocks):
        b = job // n_blocks
        d_start = (job % n_blocks) * D_BLOCK
        n = min(D_BLOCK, width - d_start)
        if length == 0:
            continue
        state = np.zeros(D_BLOCK, dtype=h.dtype)
        # g_{L-1} = grad_h_{L-1}: no later step (and no a_L to multiply a zero state by).
        start = (b * length + length - 1) * width + d_start
        upstream = grad_h_flat[start : start + n]
        out_u = grad_u_flat[start : start + n]
        for j in range(n):
            g = upstream[j]
            g = g if not (abs(g) < tiny) else zero
            state[j] = g
            out_u[j] = g
        # Step t finishes grad_a_t = g_t h_{t-1} and computes g_{t-1} in one pass over the block.
        for t in range(length - 1, 0, -1):
            start = (b * length + t) * width + d_start
            gates = a_flat[start : start + n]
            previous_h = h_flat[start - width : start - width + n]
            out_a = grad_a_flat[start : start + n]
            upstream = grad_h_flat[start - width : start - width + n]
            out_u = grad_u_flat[start - width : start - width + n]
            for j in range(n):
                g_t = state[j]
                out_a[j] = g_t * previous_h[j]
                gate = gates[j]
                gate = gate if not (abs(gate) < tiny) else zero
                g = gate * g_t + upstream[j]
                g = g if not (abs(g) < tiny) else zero
                state[j] = g
                out_u[j] = g
        out_a = grad_a_flat[b * length * width + d_start : b * length * width + d_start + n]
        for j in range(n):
            out_a[j] = zero
