"""Diagonal linear recurrence, the core of every selective scan (Mamba / AwareSSM / BEV-SSM).

    h_0 = u_0,    h_t = a_t * h_{t-1} + u_t,    t = 1 .. L-1,

elementwise over (B, D), on tensors of shape (B, L, D). In the SSM, a_t = exp(delta_t * A) is a
gate in (0, 1) and u_t = delta_t * B_t * x_t. Values of ``a`` outside (0, 1) are not rejected: the
recurrence (and every backend here) is defined for any real a, but |a| > 1 grows geometrically and
can overflow, which is the caller's business.

The op is batch-agnostic: every (b, d) column is an independent recurrence, so callers stack all
scan directions of a block (and the batch) along B and make one call per block; the kernels
parallelise over B * D and are most efficient for large B * D.

Backends (see docs/scan.md for the maths and measured speed):

* ``"numba"``: compiled CPU kernel, parallel over (b, block of d), sequential over t. Default on
  CPU when numba imports.
* ``"torch"``: chunked parallel scan in plain torch (Hillis-Steele doubling inside chunks of
  ``ScanConfig.chunk_size`` steps, the chunk summaries scanned recursively). Runs on any device;
  the fallback on CPU without numba and the default on CUDA.
* ``"triton"``: tiled associative scan for CUDA tensors; opt-in only, because it has been
  checked under Triton's CPU interpreter (``TRITON_INTERPRET=1``) but never on a GPU.
* ``"auto"``: numba for CPU tensors when available, torch otherwise (never triton).

The paper's closed form h_t = P_t * cumsum(u_s / P_s), P_t = prod a, is deliberately not used:
P_t underflows (and 1 / P_s overflows) in float32 after a few dozen steps of ordinary gates.

Every backend computes in float32 (float64 when an input is float64) and returns the promoted input
dtype; the op is autocast-safe because it casts explicitly and contains no autocast-listed ops.
Gradients use a custom autograd Function whose backward is the same recurrence run in reverse on
shifted gates.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Iterator, Optional, Tuple

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from navsim_gmf.common.validation import reject_non_finite
from navsim_gmf.ops.lazy_kernels import LazyKernels
from navsim_gmf.ops.numerics import compute_dtype

__all__ = [
    "ScanConfig",
    "SCAN_BACKENDS",
    "diagonal_scan",
    "diagonal_scan_ref",
    "get_scan_config",
    "set_scan_backend",
    "set_scan_config",
    "scan_backend",
    "numba_available",
    "resolve_backend",
]

SCAN_BACKENDS = ("auto", "torch", "numba", "triton")
# Environment override of the default backend, read once at import (tests use set_scan_backend).
SCAN_BACKEND_ENV = "NAVSIM_GMF_SCAN_BACKEND"

# Magnitudes below these are flushed to zero inside the kernels. Chosen far above the smallest
# normal numbers (float32 1.2e-38, float64 2.2e-308) so that a product of a flushed-threshold
# value and a gate >= ~1e-8 is still normal, i.e. the multiply never produces a denormal, and far
# below anything that matters next to O(1) activations (the absolute error per step is < tiny).
FLUSH_TINY_FLOAT32 = 1e-30
FLUSH_TINY_FLOAT64 = 1e-290

# Chunk-length bounds for the torch backend (validated in ScanConfig).
MIN_CHUNK_SIZE = 2
MAX_CHUNK_SIZE = 4096


@dataclass
class ScanConfig:
    """Process-wide settings of :func:`diagonal_scan` (not a model hyper-parameter: numerics are
    identical across backends up to float rounding)."""

    # Which kernel runs: "auto" (numba on CPU when importable, else torch), "torch", "numba" or
    # "triton" (CUDA, opt-in: checked only under Triton's CPU interpreter so far).
    backend: str = "auto"
    # Steps per chunk of the torch backend. Inside a chunk the doubling scan does log2(chunk)
    # full-tensor passes; the L / chunk chunk summaries are scanned recursively. 64 keeps the
    # in-chunk gate products of typical gates (>= 0.25) above 1e-38 and makes two recursion levels
    # cover L = 4096; see docs/scan.md for the measured trade-off.
    chunk_size: int = 64

    def __post_init__(self) -> None:
        reject_non_finite(self)
        if self.backend not in SCAN_BACKENDS:
            raise ValueError(f"ScanConfig.backend must be one of {SCAN_BACKENDS}, got {self.backend!r}")
        if not isinstance(self.chunk_size, int) or not (
            MIN_CHUNK_SIZE <= self.chunk_size <= MAX_CHUNK_SIZE
        ):
            raise ValueError(
                f"ScanConfig.chunk_size must be an int in [{MIN_CHUNK_SIZE}, {MAX_CHUNK_SIZE}], "
                f"got {self.chunk_size!r}"
            )


_CONFIG = ScanConfig(backend=os.environ.get(SCAN_BACKEND_ENV, "auto"))


def get_scan_config() -> ScanConfig:
    """The process-wide scan settings currently in force."""
    return _CONFIG


def set_scan_config(config: ScanConfig) -> None:
    """Replace the process-wide scan settings."""
    global _CONFIG
    if not isinstance(config, ScanConfig):
        raise TypeError(f"set_scan_config expects a ScanConfig, got {type(config).__name__}")
    _CONFIG = config


def set_scan_backend(backend: str) -> None:
    """Force the backend: "auto", "torch", "numba" or "triton" (raises ValueError otherwise)."""
    set_scan_config(ScanConfig(backend=backend, chunk_size=_CONFIG.chunk_size))


@contextlib.contextmanager
def scan_backend(backend: str, chunk_size: Optional[int] = None) -> Iterator[None]:
    """Context manager: run the body with the given backend (and chunk size), then restore."""
    previous = _CONFIG
    set_scan_config(
        ScanConfig(backend=backend, chunk_size=previous.chunk_size if chunk_size is None else chunk_size)
    )
    try:
        yield
    finally:
        set_scan_config(previous)


# ---------------------------------------------------------------------------------------------
# Input handling
# ---------------------------------------------------------------------------------------------


def _check_inputs(a: Tensor, u: Tensor) -> None:
    if not isinstance(a, Tensor) or not isinstance(u, Tensor):
        raise TypeError("diagonal_scan expects tensors a and u")
    if a.dim() != 3 or a.shape != u.shape:
        raise ValueError(
            "diagonal_scan expects a and u of the same shape (B, L, D); got "
            f"a {tuple(a.shape)} and u {tuple(u.shape)}"
        )
    if not (a.is_floating_point() and u.is_floating_point()):
        raise ValueError(f"diagonal_scan expects floating-point a and u; got {a.dtype} and {u.dtype}")
    if a.device != u.device:
        raise ValueError(f"diagonal_scan expects a and u on one device; got {a.device} and {u.device}")


def _dtypes(a: Tensor, u: Tensor) -> Tuple[torch.dtype, torch.dtype]:
    """(dtype returned, dtype computed in): float64 stays float64, everything else runs float32."""
    out_dtype = torch.promote_types(a.dtype, u.dtype)
    return out_dtype, compute_dtype(out_dtype)


def _flush_tiny(dtype: torch.dtype) -> float:
    return FLUSH_TINY_FLOAT64 if dtype == torch.float64 else FLUSH_TINY_FLOAT32


# ---------------------------------------------------------------------------------------------
# Reference
# ---------------------------------------------------------------------------------------------


def diagonal_scan_ref(a: Tensor, u: Tensor) -> Tensor:
    """Reference: a plain Python loop over t, vectorised over B and D; differentiable by autograd.

    a, u: (B, L, D) -> h: (B, L, D), computed in float32 (float64 for float64 inputs), returned in
    the promoted input dtype. No flushing of tiny values.
    """
    _check_inputs(a, u)
    out_dtype, compute = _dtypes(a, u)
    gates, inputs = a.to(compute), u.to(compute)
    if a.shape[1] == 0:
        return inputs.to(out_dtype)
    state = inputs[:, 0]
    states = [state]
    for t in range(1, a.shape[1]):
        state = gates[:, t] * state + inputs[:, t]
        states.append(state)
    return torch.stack(states, dim=1).to(out_dtype)


# ---------------------------------------------------------------------------------------------
# Torch backend: chunked doubling scan
# ---------------------------------------------------------------------------------------------


# Gate products in the torch backend are carried as (log|product|, sign of product): sums of logs
# lose no accuracy over long products and signs in {-1, 0, 1} multiply exactly. ``sign`` is None
# when every gate is known to be non-negative (checked on CPU, where the check is cheap).
_Gates = Tuple[Tensor, Optional[Tensor]]


def _gate_factor(log_gates: Tensor, signs: Optional[Tensor], tiny: float) -> Tensor:
    """The gate product itself, with magnitudes below ``tiny`` zeroed on CPU (denormals slow x86
    arithmetic 10-100x, measured 7x on this scan with gates of 1e-4; GPUs run them at full speed,
    so the extra pass is skipped there). ``threshold_`` keeps NaN."""
    factor = torch.exp(log_gates)
    if factor.device.type == "cpu":
        torch.nn.functional.threshold_(factor, tiny, 0.0)
    return factor if signs is None else factor.mul_(signs)


def _doubling_scan(
    log_gates: Tensor, signs: Optional[Tensor], u: Tensor, tiny: float
) -> Tuple[Tensor, Optional[Tensor], Tensor]:
    """Hillis-Steele scan along dim -2 of (..., n, D): (log|prefix product|, its sign, states).

    After the step with offset k, ``states[t]`` holds the recurrence started at t - 2k + 1 and the
    gate tensors the product over that window. Only products (sums of logs), never a division, so
    nothing overflows for |a| <= 1; a zero gate is log 0 = -inf, which stays -inf under addition.
    """
    n = log_gates.shape[-2]
    if n <= 1:
        # Never hand back the caller's storage: the result is saved for backward and returned.
        return log_gates.clone(), None if signs is None else signs.clone(), u.clone()
    states = u  # each doubling step below writes fresh tensors
    offset = 1
    while offset < n:
        later = slice(offset, None)
        earlier = slice(None, -offset)
        new_states = states.clone()
        new_states[..., later, :].addcmul_(
            _gate_factor(
                log_gates[..., later, :], None if signs is None else signs[..., later, :], tiny
            ),
            states[..., earlier, :],
        )
        new_log_gates = log_gates.clone()
        new_log_gates[..., later, :].add_(log_gates[..., earlier, :])
        if signs is not None:
            new_signs = signs.clone()
            new_signs[..., later, :].mul_(signs[..., earlier, :])
            signs = new_signs
        log_gates, states = new_log_gates, new_states
        offset *= 2
    return log_gates, signs, states


def _torch_scan_chunked(
    log_gates: Tensor, signs: Optional[Tensor], u: Tensor, chunk: int, tiny: float
) -> Tensor:
    batch, length, width = log_gates.shape
    if length <= chunk:
        return _doubling_scan(log_gates, signs, u, tiny)[2]
    n_chunks = -(-length // chunk)
    padding = n_chunks * chunk - length

    def to_chunks(x: Tensor) -> Tensor:
        # Whatever follows the end cannot influence earlier steps: pad with anything finite.
        if padding:
            x = torch.nn.functional.pad(x, (0, 0, 0, padding))
        return x.reshape(batch, n_chunks, chunk, width)

    chunk_log_gates, chunk_signs, local_states = _doubling_scan(
        to_chunks(log_gates), None if signs is None else to_chunks(signs), to_chunks(u), tiny
    )
    # The state entering chunk c is the scan, over chunks, of (chunk gate product, chunk end state).
    chunk_ends = _torch_scan_chunked(
        chunk_log_gates[:, :, -1],
        None if chunk_signs is None else chunk_signs[:, :, -1],
        local_states[:, :, -1],
        chunk,
        tiny,
    )
    carry_in = torch.zeros_like(chunk_ends)
    carry_in[:, 1:] = chunk_ends[:, :-1]
    states = local_states.addcmul_(
        _gate_factor(chunk_log_gates, chunk_signs, tiny), carry_in.unsqueeze(2)
    )
    return states.reshape(batch, n_chunks * chunk, width)[:, :length]


def _torch_scan(a: Tensor, u: Tensor, chunk: int, tiny: float) -> Tensor:
    """Chunked parallel scan of (B, L, D): doubling scan inside chunks, recursion over chunks.

    Gate products are accumulated as sums of log|a| (with exact sign products): a product of N
    float32 gates carries ~sqrt(N) roundings, which, times a state of size 1 / (1 - a), cost
    1.5e-5 relative error at L = 65536 with a = 1 - 1e-4; the sum of logs is exact to ~eps
    relative to the (small) exponent, giving 2e-7 there (docs/scan.md).
    """
    # The sign check is a host sync on GPUs: there the signs are always carried instead.
    track_signs = a.device.type != "cpu" or bool((a < 0).any())
    signs = torch.sign(a) if track_signs else None
    states = _torch_scan_chunked(torch.log(a.abs()), signs, u, chunk, tiny)
    if states.device.type == "cpu":
        # Same output contract as the numba kernel: no state magnitude below tiny.
        states = states.masked_fill(states.abs() < tiny, 0.0)
    return states


def _torch_scan_backward(a: Tensor, h: Tensor, grad_h: Tensor, chunk: int, tiny: float) -> Tuple[Tensor, Tensor]:
    """Backward via the forward kernel on reversed, shifted inputs (see module docstring)."""
    shifted_gates = torch.zeros_like(a)
    shifted_gates[:, :-1] = a[:, 1:]
    grad_u = _torch_scan(shifted_gates.flip(1), grad_h.flip(1), chunk, tiny).flip(1)
    grad_a = torch.zeros_like(a)
    torch.mul(grad_u[:, 1:], h[:, :-1], out=grad_a[:, 1:])
    return grad_a, grad_u


# ---------------------------------------------------------------------------------------------
# Numba backend
# ---------------------------------------------------------------------------------------------

_numba_kernels = LazyKernels("navsim_gmf.ops._scan_numba")


def numba_available() -> bool:
    """Whether the numba CPU backend can run in this process."""
    return _numba_kernels() is not None


def _as_numpy_scalar(value: float, like: Tensor):
    # A float32 threshold keeps the kernel's comparisons in float32 (no per-element widening).
    return like.numpy().dtype.type(value)


def _numba_threads(kernels, a: Tensor):
    """(threads for a kernel call on ``a``, the function that re-applies torch's thread count)."""
    torch_threads = torch.get_num_threads()
    return kernels.threads_for(a.numel(), torch_threads), lambda: torch.set_num_threads(torch_threads)


def _numba_scan(a: Tensor, u: Tensor, tiny: float) -> Tensor:
    kernels = _numba_kernels()
    a, u = a.contiguous(), u.contiguous()
    h = torch.empty_like(u)
    threads, restore = _numba_threads(kernels, a)
    block = kernels.channel_block(a.shape[0], a.shape[2], threads)
    kernels.run_with_threads(
        threads, kernels.scan_forward, a.numpy(), u.numpy(), h.numpy(), _as_numpy_scalar(tiny, h), block,
        restore_threads=restore,
    )
    return h


def _numba_scan_backward(a: Tensor, h: Tensor, grad_h: Tensor, tiny: float) -> Tuple[Tensor, Tensor]:
    kernels = _numba_kernels()
    # grad_h of a sum is an expanded (stride-0) tensor: make it a real array first.
    grad_h = grad_h.contiguous()
    # The kernel writes every element of both (grad_a_0 = 0 included), so empty is safe. They
    # must be fresh: autograd owns what backward returns (it may become .grad), so no reuse.
    grad_u = torch.empty_like(h)
    grad_a = torch.empty_like(h)
    threads, restore = _numba_threads(kernels, a)
    # Channels per parallel job: whole rows unless B is below the thread count.
    block = kernels.channel_block(a.shape[0], a.shape[2], threads)
    kernels.run_with_threads(
        threads, kernels.scan_backward,
        a.numpy(), h.numpy(), grad_h.numpy(), grad_u.numpy(), grad_a.numpy(), _as_numpy_scalar(tiny, h), block,
        restore_threads=restore,
    )
    return grad_a, grad_u


# ---------------------------------------------------------------------------------------------
# Triton backend (opt-in)
# ---------------------------------------------------------------------------------------------

# Triton's CPU interpreter: when set to "1", the triton backend also accepts CPU tensors (tests).
TRITON_INTERPRET_ENV = "TRITON_INTERPRET"
_triton_kernels = LazyKernels("navsim_gmf.ops._scan_triton")


# ---------------------------------------------------------------------------------------------
# Dispatch and autograd
# ---------------------------------------------------------------------------------------------


def resolve_backend(device: torch.device, backend: Optional[str] = None) -> str:
    """The concrete backend ("torch", "numba" or "triton") that runs for tensors on ``device``.

    Raises ValueError for an unknown name and RuntimeError when a forced backend cannot run there.
    """
    backend = _CONFIG.backend if backend is None else backend
    if backend not in SCAN_BACKENDS:
        raise ValueError(f"scan backend must be one of {SCAN_BACKENDS}, got {backend!r}")
    if backend == "auto":
        return "numba" if device.type == "cpu" and numba_available() else "torch"
    if backend == "numba":
        if device.type != "cpu":
            raise RuntimeError(f"scan backend 'numba' runs on CPU tensors only, got device {device}")
        if not numba_available():
            raise RuntimeError(f"scan backend 'numba' requested but numba failed to import: {_numba_kernels.error!r}")
    if backend == "triton":
        interpreted = os.environ.get(TRITON_INTERPRET_ENV) == "1"
        if device.type != "cuda" and not (interpreted and device.type == "cpu"):
            raise RuntimeError(
                f"scan backend 'triton' runs on CUDA tensors (CPU only with {TRITON_INTERPRET_ENV}=1), "
                f"got device {device}"
            )
        if _triton_kernels() is None:
            raise RuntimeError(f"scan backend 'triton' requested but triton failed to import: {_triton_kernels.error!r}")
    return backend


class _DiagonalScan(torch.autograd.Function):
    """h = scan(a, u); backward: g = reverse scan of grad_h with gates shifted by one step."""

    @staticmethod
    def forward(ctx, a: Tensor, u: Tensor, backend: str, chunk: int) -> Tensor:  # type: ignore[override]
        tiny = _flush_tiny(a.dtype)
        with torch.no_grad():
            if backend == "numba":
                a = a.contiguous()
                h = _numba_scan(a, u, tiny)
            elif backend == "triton":
                a = a.contiguous()
                h = _triton_kernels().scan_forward(a, u)
            else:
                h = _torch_scan(a, u, chunk, tiny)
        ctx.backend, ctx.chunk, ctx.tiny = backend, chunk, tiny
        ctx.save_for_backward(a, h)
        return h

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_h: Tensor):  # type: ignore[override]
        a, h = ctx.saved_tensors
        with torch.no_grad():
            if ctx.backend == "numba":
                grad_a, grad_u = _numba_scan_backward(a, h, grad_h, ctx.tiny)
            elif ctx.backend == "triton":
                grad_a, grad_u = _triton_kernels().scan_backward(a, h, grad_h)
            else:
                grad_a, grad_u = _torch_scan_backward(a, h, grad_h, ctx.chunk, ctx.tiny)
        return grad_a, grad_u, None, None


def diagonal_scan(a: Tensor, u: Tensor) -> Tensor:
    """h_0 = u_0, h_t = a_t * h_{t-1} + u_t along axis 1, for every (b, d) independently.

    Args:
        a: (B, L, D) gates, normally in (0, 1) (not enforced: any real value is computed exactly
            as the recurrence says; |a| > 1 grows geometrically). Any float dtype, any strides.
        u: (B, L, D) inputs, same shape, dtype family and device as ``a``.

    Returns:
        h: (B, L, D) in the promoted input dtype, computed in float32 (float64 for float64
        inputs) regardless of autocast. Differentiable in ``a`` and ``u``.

    Magnitudes below ``FLUSH_TINY_FLOAT32`` (``FLUSH_TINY_FLOAT64``) are flushed to zero inside
    the kernels to keep float denormals out; the result differs from the exact recurrence by at
    most that much per step. Batch-agnostic: stack independent scans (directions x batch) along B.
    """
    _check_inputs(a, u)
    out_dtype, compute = _dtypes(a, u)
    backend = resolve_backend(a.device)
    if a.shape[1] == 0 or a.numel() == 0:
        return (a.to(compute) * 0 + u.to(compute)).to(out_dtype)
    with torch.autocast(device_type=a.device.type, enabled=False):
        h = _DiagonalScan.apply(a.to(compute), u.to(compute), backend, _CONFIG.chunk_size)
    return h.to(out_dtype)
