"""Multi-scale deformable attention sampling (Deformable DETR's core op).

Tensor API (identical to Deformable DETR's ``MSDeformAttnFunction`` so its CUDA kernel can be a
drop-in fast path):

- ``value``: (B, S, heads, D), the flattened multi-scale values, S = sum_l H_l * W_l, each level in
  row-major (y, x) order, levels concatenated in the order of ``spatial_shapes``.
- ``spatial_shapes``: (L, 2) integer tensor of (H_l, W_l).
- ``sampling_locations``: (B, Q, heads, L, P, 2) normalised (x, y); (0, 0) is the top-left corner of
  the top-left pixel and (1, 1) the bottom-right corner of the bottom-right pixel.
- ``attention_weights``: (B, Q, heads, L, P), already normalised (softmax over L * P) by the caller.
- returns (B, Q, heads * D), heads concatenated head-major.

Pixel-centre convention (``align_corners=False``): pixel i of a level with width W covers
[i / W, (i + 1) / W), its centre is at x = (i + 0.5) / W, i.e. the continuous pixel coordinate is
``x * W - 0.5``. Bilinear interpolation between the four neighbouring pixel centres; a neighbour
outside the map contributes zero (zero padding), so a point half a pixel outside the border gets half
the border value and a point a full pixel or more outside gets exactly zero. This is the same
convention as Deformable DETR's CUDA kernel (``h_im = loc_h * H - 0.5``).
"""

from __future__ import annotations

import math
from typing import List, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

from navsim_gmf.geometry import CELL_CENTRE
from navsim_gmf.ops.numerics import compute_dtype

try:  # Deformable DETR's compiled CUDA extension; optional.
    import MultiScaleDeformableAttention as _MSDA  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover - depends on the environment
    _MSDA = None

# The CUDA kernel processes the batch in chunks of this many samples (it must divide the batch).
FAST_PATH_IM2COL_STEP = 64
# grid_sample's normalised coordinates span [-1, 1] while ours span [0, 1].
GRID_SCALE = 2.0
GRID_SHIFT = 1.0
# The four bilinear neighbours as (dx, dy) offsets from the floor corner.
BILINEAR_CORNERS: Tuple[Tuple[int, int], ...] = ((0, 0), (1, 0), (0, 1), (1, 1))


def fast_path_available() -> bool:
    """True when Deformable DETR's compiled ``MultiScaleDeformableAttention`` module is importable."""
    return _MSDA is not None


def _shapes_as_list(spatial_shapes: Tensor) -> List[Tuple[int, int]]:
    return [(int(h), int(w)) for h, w in spatial_shapes.tolist()]


def _validate(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor
) -> List[Tuple[int, int]]:
    if value.dim() != 4:
        raise ValueError(f"value must be (B, S, heads, D), got shape {tuple(value.shape)}")
    if spatial_shapes.dim() != 2 or spatial_shapes.shape[1] != 2:
        raise ValueError(f"spatial_shapes must be (L, 2), got shape {tuple(spatial_shapes.shape)}")
    if spatial_shapes.dtype.is_floating_point or spatial_shapes.dtype == torch.bool:
        raise ValueError(f"spatial_shapes must be an integer tensor, got {spatial_shapes.dtype}")
    if sampling_locations.dim() != 6 or sampling_locations.shape[-1] != 2:
        raise ValueError(
            "sampling_locations must be (B, Q, heads, L, P, 2), got shape "
            f"{tuple(sampling_locations.shape)}"
        )
    if attention_weights.shape != sampling_locations.shape[:-1]:
        raise ValueError(
            f"attention_weights shape {tuple(attention_weights.shape)} must equal sampling_locations "
            f"shape without its last axis {tuple(sampling_locations.shape[:-1])}"
        )
    batch, total, heads, _ = value.shape
    if sampling_locations.shape[0] != batch or sampling_locations.shape[2] != heads:
        raise ValueError(
            f"sampling_locations batch/heads {sampling_locations.shape[0]}/{sampling_locations.shape[2]}"
            f" do not match value batch/heads {batch}/{heads}"
        )
    shapes = _shapes_as_list(spatial_shapes)
    if len(shapes) != sampling_locations.shape[3]:
        raise ValueError(
            f"spatial_shapes has {len(shapes)} levels but sampling_locations has "
            f"{sampling_locations.shape[3]}"
        )
    if any(h <= 0 or w <= 0 for h, w in shapes):
        raise ValueError(f"spatial_shapes must be positive, got {shapes}")
    if sum(h * w for h, w in shapes) != total:
        raise ValueError(
            f"value has S={total} positions but spatial_shapes {shapes} sum to "
            f"{sum(h * w for h, w in shapes)}"
        )
    return shapes


def _ms_deform_attn_grid_sample(
    value: Tensor,
    shapes: List[Tuple[int, int]],
    sampling_locations: Tensor,
    attention_weights: Tensor,
) -> Tensor:
    batch, _, heads, head_dim = value.shape
    _, queries, _, _, points, _ = sampling_locations.shape
    grids = sampling_locations * GRID_SCALE - GRID_SHIFT
    output = value.new_zeros(batch * heads, head_dim, queries)
    # split / unbind rather than a slice per level: their backward assembles one gradient tensor,
    # where each slice's backward allocates a zero tensor of the whole input and adds it up.
    level_values = value.split([height * width for height, width in shapes], dim=1)
    level_grids, level_weights_all = grids.unbind(dim=3), attention_weights.unbind(dim=3)
    # One level at a time: peak memory is one level's (B*heads, D, Q, P) samples, not all levels'.
    for level, (height, width) in enumerate(shapes):
        level_value = level_values[level].permute(0, 2, 3, 1).reshape(batch * heads, head_dim, height, width)
        level_grid = level_grids[level].permute(0, 2, 1, 3, 4).reshape(batch * heads, queries, points, 2)
        samples = F.grid_sample(
            level_value, level_grid, mode="bilinear", padding_mode="zeros", align_corners=False
        )  # (B*heads, D, Q, P)
        level_weights = level_weights_all[level].permute(0, 2, 1, 3).reshape(batch * heads, 1, queries, points)
        output = output + (samples * level_weights).sum(dim=-1)
    return output.view(batch, heads, head_dim, queries).permute(0, 3, 1, 2).reshape(
        batch, queries, heads * head_dim
    )


class _CudaMSDeformAttn(torch.autograd.Function):
    """Autograd wrapper around Deformable DETR's compiled forward/backward kernels."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx,
        value: Tensor,
        spatial_shapes: Tensor,
        level_start_index: Tensor,
        sampling_locations: Tensor,
        attention_weights: Tensor,
        im2col_step: int,
    ) -> Tensor:
        ctx.im2col_step = im2col_step
        output = _MSDA.ms_deform_attn_forward(
            value, spatial_shapes, level_start_index, sampling_locations, attention_weights, im2col_step
        )
        ctx.save_for_backward(value, spatial_shapes, level_start_index, sampling_locations, attention_weights)
        return output

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_output: Tensor):  # type: ignore[override]
        value, spatial_shapes, level_start_index, sampling_locations, attention_weights = ctx.saved_tensors
        grad_value, grad_locations, grad_weights = _MSDA.ms_deform_attn_backward(
            value,
            spatial_shapes,
            level_start_index,
            sampling_locations,
            attention_weights,
            grad_output.contiguous(),
            ctx.im2col_step,
        )
        return grad_value, None, None, grad_locations, grad_weights, None


def _ms_deform_attn_cuda(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor
) -> Tensor:
    shapes = spatial_shapes.to(device=value.device, dtype=torch.long).contiguous()
    level_sizes = shapes[:, 0] * shapes[:, 1]
    level_start_index = torch.cat((level_sizes.new_zeros(1), level_sizes.cumsum(0)[:-1]))
    im2col_step = math.gcd(value.shape[0], FAST_PATH_IM2COL_STEP)
    return _CudaMSDeformAttn.apply(
        value.contiguous(),
        shapes,
        level_start_index,
        sampling_locations.contiguous(),
        attention_weights.contiguous(),
        im2col_step,
    )


def ms_deform_attn(
    value: Tensor,
    spatial_shapes: Tensor,
    sampling_locations: Tensor,
    attention_weights: Tensor,
    use_fast_path: bool = True,
) -> Tensor:
    """Multi-scale deformable attention sampling; see the module docstring for shapes and convention.

    Computes in float32 (float64 stays float64) whatever the autocast state, and returns the dtype of
    ``value``. On CUDA, when Deformable DETR's compiled extension is importable and ``use_fast_path``,
    its kernel is used; otherwise ``F.grid_sample`` level by level.

    Returns (B, Q, heads * D).
    """
    shapes = _validate(value, spatial_shapes, sampling_locations, attention_weights)
    out_dtype = value.dtype
    # Half-precision locations resolve only ~1/8 pixel on a 256-wide map: sample in float32 at least.
    dtype = compute_dtype(value, sampling_locations)
    with torch.autocast(device_type=value.device.type, enabled=False):
        value_c = value.to(dtype)
        locations_c = sampling_locations.to(dtype)
        weights_c = attention_weights.to(dtype)
        if use_fast_path and fast_path_available() and value.is_cuda:
            output = _ms_deform_attn_cuda(value_c, spatial_shapes, locations_c, weights_c)
        else:
            output = _ms_deform_attn_grid_sample(value_c, shapes, locations_c, weights_c)
    return output.to(out_dtype)


def ms_deform_attn_ref(
    value: Tensor,
    spatial_shapes: Tensor,
    sampling_locations: Tensor,
    attention_weights: Tensor,
) -> Tensor:
    """Plain reference: explicit gather of the four bilinear neighbours per point (tests only).

    Same convention as :func:`ms_deform_attn` (pixel centre at (i + 0.5) / size, zero outside).
    Computes in the promoted input dtype. Returns (B, Q, heads * D).
    """
    shapes = _validate(value, spatial_shapes, sampling_locations, attention_weights)
    batch, _, heads, head_dim = value.shape
    queries = sampling_locations.shape[1]
    output = value.new_zeros(batch, queries, heads, head_dim)
    batch_index = torch.arange(batch, device=value.device).view(batch, 1, 1, 1)
    head_index = torch.arange(heads, device=value.device).view(1, 1, heads, 1)
    start = 0
    for level, (height, width) in enumerate(shapes):
        level_value = value[:, start : start + height * width].reshape(batch, height, width, heads, head_dim)
        start += height * width
        # Continuous pixel coordinate of a normalised location (module docstring).
        pixel_x = sampling_locations[:, :, :, level, :, 0] * width - CELL_CENTRE  # (B, Q, M, P)
        pixel_y = sampling_locations[:, :, :, level, :, 1] * height - CELL_CENTRE
        floor_x = torch.floor(pixel_x)
        floor_y = torch.floor(pixel_y)
        frac_x = pixel_x - floor_x
        frac_y = pixel_y - floor_y
        weights = attention_weights[:, :, :, level]
        for dx, dy in BILINEAR_CORNERS:
            corner_x = floor_x.long() + dx
            corner_y = floor_y.long() + dy
            bilinear = (frac_x if dx else 1.0 - frac_x) * (frac_y if dy else 1.0 - frac_y)
            inside = (corner_x >= 0) & (corner_x < width) & (corner_y >= 0) & (corner_y < height)
            gathered = level_value[
                batch_index, corner_y.clamp(0, height - 1), corner_x.clamp(0, width - 1), head_index
            ]  # (B, Q, M, P, D)
            corner_weight = weights * bilinear * inside.to(value.dtype)
            output = output + (corner_weight.unsqueeze(-1) * gathered).sum(dim=3)
    return output.reshape(batch, queries, heads * head_dim)


def flatten_levels(levels: List[Tensor]) -> Tuple[Tensor, Tensor]:
    """Pack per-level maps (B, heads, D, H_l, W_l) into ``value`` (B, S, heads, D) and shapes (L, 2)."""
    if not levels:
        raise ValueError("flatten_levels needs at least one level")
    shapes = torch.tensor([[lv.shape[-2], lv.shape[-1]] for lv in levels], dtype=torch.long)
    flat = [lv.flatten(3).permute(0, 3, 1, 2) for lv in levels]
    return torch.cat(flat, dim=1), shapes


__all__ = [
    "fast_path_available",
    "flatten_levels",
    "ms_deform_attn",
    "ms_deform_attn_ref",
]
