"""Optional Triton kernels for :mod:`navsim_gmf.ops.scan` on CUDA (backend "triton", off by default).

Status: verified only under Triton's CPU interpreter (``TRITON_INTERPRET=1``, see
tests/test_scan.py); never compiled for or timed on a GPU. ``resolve_backend("auto")`` never picks
it: select it explicitly with ``set_scan_backend("triton")`` after checking it on the target GPU.

Each program owns one batch row and ``BLOCK_D`` channels and walks L in tiles of ``BLOCK_L``
steps. Inside a tile the recurrence is an associative scan over pairs (gate product, state) with
(a1, u1) o (a2, u2) = (a1 a2, a2 u1 + u2); across tiles the state is carried sequentially,
h = H + A * carry, which is the chunked scan of the torch backend with one level and the carry
loop inside the kernel. Gate products span at most one tile (<= BLOCK_L gates), so their float32
rounding (~sqrt(BLOCK_L) ulp) stays small; no division anywhere. No denormal flushing: GPUs handle
denormals at full speed.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

# Steps per tile: the tile's gate products are rounded ~sqrt(BLOCK_L) times; 64 matches the
# torch backend's default chunk. Channels per program: 16 float32 = one 64 B segment per row.
BLOCK_L = 64
BLOCK_D = 16


@triton.jit
def _combine(gate_left, state_left, gate_right, state_right):
    return gate_left * gate_right, gate_right * state_left + state_right


@triton.jit
def _last_row(tile, rows, row):
    # Triton has no tensor indexing: select the row and reduce the others away.
    return tl.sum(tl.where(rows[:, None] == row, tile, 0.0), axis=0)


@triton.jit
def _scan_forward_kernel(a_ptr, u_ptr, h_ptr, length, width, BLOCK_L: tl.constexpr, BLOCK_D: tl.constexpr):
    row_base = tl.program_id(0).to(tl.int64) * length * width
    channels = tl.program_id(1) * BLOCK_D + tl.arange(0, BLOCK_D)
    channel_mask = channels < width
    steps = tl.arange(0, BLOCK_L)
    carry = tl.zeros([BLOCK_D], dtype=h_ptr.dtype.element_ty)
    for start in range(0, length, BLOCK_L):
        t = start + steps
        mask = (t[:, None] < length) & channel_mask[None, :]
        offsets = row_base + t[:, None].to(tl.int64) * width + channels[None, :]
        gates = tl.load(a_ptr + offsets, mask=mask, other=0.0)
        inputs = tl.load(u_ptr + offsets, mask=mask, other=0.0)
        products, states = tl.associative_scan((gates, inputs), 0, _combine)
        h = states + products * carry[None, :]
        tl.store(h_ptr + offsets, h, mask=mask)
        carry = _last_row(h, steps, BLOCK_L - 1)


@triton.jit
def _scan_backward_kernel(
    a_ptr, h_ptr, grad_h_ptr, grad_u_ptr, grad_a_ptr, length, width,
    BLOCK_L: tl.constexpr, BLOCK_D: tl.constexpr,
):
    # g_t = grad_h_t + a_{t+1} g_{t+1}: a reverse scan on gates shifted by one step
    # (the reverse associative scan yields H_t = u_t + a_t H_{t+1}).
    row_base = tl.program_id(0).to(tl.int64) * length * width
    channels = tl.program_id(1) * BLOCK_D + tl.arange(0, BLOCK_D)
    channel_mask = channels < width
    steps = tl.arange(0, BLOCK_L)
    carry = tl.zeros([BLOCK_D], dtype=h_ptr.dtype.element_ty)
    n_tiles = tl.cdiv(length, BLOCK_L)
    for tile in range(0, n_tiles):
        t = (n_tiles - 1 - tile) * BLOCK_L + steps
        in_range = t[:, None] < length
        mask = in_range & channel_mask[None, :]
        offsets = row_base + t[:, None].to(tl.int64) * width + channels[None, :]
        next_mask = ((t[:, None] + 1) < length) & channel_mask[None, :]
        next_gates = tl.load(a_ptr + offsets + width, mask=next_mask, other=0.0)
        upstream = tl.load(grad_h_ptr + offsets, mask=mask, other=0.0)
        products, states = tl.associative_scan((next_gates, upstream), 0, _combine, reverse=True)
        g = states + products * carry[None, :]
        tl.store(grad_u_ptr + offsets, g, mask=mask)
        previous_mask = mask & (t[:, None] >= 1)
        previous_h = tl.load(h_ptr + offsets - width, mask=previous_mask, other=0.0)
        tl.store(grad_a_ptr + offsets, g * previous_h, mask=mask)
        carry = _last_row(g, steps, 0)


def _grid(batch: int, width: int):
    return (batch, triton.cdiv(width, BLOCK_D))


def scan_forward(a: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """h for contiguous (B, L, D) a and u of one float dtype."""
    a, u = a.contiguous(), u.contiguous()
    h = torch.empty_like(u)
    batch, length, width = a.shape
    _scan_forward_kernel[_grid(batch, width)](a, u, h, length, width, BLOCK_L=BLOCK_L, BLOCK_D=BLOCK_D)
    return h


def scan_backward(a: torch.Tensor, h: torch.Tensor, grad_h: torch.Tensor):
    """(grad_a, grad_u) of the scan given the saved gates ``a``, states ``h`` and dL/dh."""
    a, h, grad_h = a.contiguous(), h.contiguous(), grad_h.contiguous()
    grad_u = torch.empty_like(h)
    grad_a = torch.empty_like(h)
    batch, length, width = a.shape
    _scan_backward_kernel[_grid(batch, width)](
        a, h, grad_h, grad_u, grad_a, length, width, BLOCK_L=BLOCK_L, BLOCK_D=BLOCK_D
    )
    return grad_a, grad_u
