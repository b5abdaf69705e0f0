"""Gated cross-attention from BEV queries to pooled camera tokens (the ``ca`` fusion and GM-Fusion).

Every BEV cell is a query; the camera map is average-pooled to a fixed token grid (8 x 32 by
default, TransFuser's) that provides keys and values, so the cost is O(Hb * Wb * tokens): linear in
the number of BEV cells. The attended features are merged into the BEV map through a learned
per-channel, per-cell sigmoid gate. Interpretations are in docs/attention.md.

Also home of two float32 helpers shared by the attention family (``layer_norm_float32``,
``sine_position_2d``) and of ``multi_head_attention`` (SDPA in float32) with its explicit reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from navsim_gmf.common.validation import reject_non_finite

GATE_MODES = ("residual", "convex")
# Sine positional encoding: DETR's base wavelength, and the coordinate range [0, 2 pi] per axis.
SINE_TEMPERATURE = 10000.0
SINE_SCALE = 2.0 * math.pi
# Pixel centres sit half a cell from the border.
CELL_CENTRE = 0.5
# A 2-D sine encoding splits channels into (row, column) x (sin, cos).
SINE_CHANNEL_GROUPS = 4
# Std of the learned key positional embedding (small next to LayerNorm'd unit-variance tokens).
KEY_POSITION_INIT_STD = 0.02


def layer_norm_float32(norm: nn.LayerNorm, x: Tensor) -> Tensor:
    """Applies ``norm`` in float32 (float64 stays float64) regardless of autocast; returns ``x``'s dtype."""
    dtype = torch.promote_types(x.dtype, torch.float32)
    with torch.autocast(device_type=x.device.type, enabled=False):
        out = F.layer_norm(
            x.to(dtype),
            norm.normalized_shape,
            None if norm.weight is None else norm.weight.to(dtype),
            None if norm.bias is None else norm.bias.to(dtype),
            norm.eps,
        )
    return out.to(x.dtype)


def sine_position_2d(
    height: int, width: int, channels: int, device: torch.device, dtype: torch.dtype = torch.float32
) -> Tensor:
    """2-D sine/cosine encoding of cell centres, (height * width, channels), row-major.

    Channels [0, C/2) encode the row (BEV x), [C/2, C) the column (BEV y); each half alternates
    sin/cos over geometrically spaced wavelengths (DETR's scheme). Needs channels % 4 == 0.
    """
    if channels % SINE_CHANNEL_GROUPS != 0:
        raise ValueError(f"sine positional encoding needs channels divisible by 4, got {channels}")
    quarter = channels // SINE_CHANNEL_GROUPS
    frequencies = SINE_TEMPERATURE ** (-torch.arange(quarter, device=device, dtype=torch.float64) / quarter)
    rows = (torch.arange(height, device=device, dtype=torch.float64) + CELL_CENTRE) / height * SINE_SCALE
    cols = (torch.arange(width, device=device, dtype=torch.float64) + CELL_CENTRE) / width * SINE_SCALE
    row_angles = rows[:, None] * frequencies[None, :]  # (H, C/4)
    col_angles = cols[:, None] * frequencies[None, :]  # (W, C/4)
    row_code = torch.stack((row_angles.sin(), row_angles.cos()), dim=-1).flatten(1)  # (H, C/2)
    col_code = torch.stack((col_angles.sin(), col_angles.cos()), dim=-1).flatten(1)  # (W, C/2)
    code = torch.cat(
        (
            row_code[:, None, :].expand(height, width, channels // 2),
            col_code[None, :, :].expand(height, width, channels // 2),
        ),
        dim=-1,
    )
    return code.reshape(height * width, channels).to(dtype)


def _split_heads(x: Tensor, heads: int) -> Tensor:
    batch, length, channels = x.shape
    return x.view(batch, length, heads, channels // heads).transpose(1, 2)  # (B, heads, L, d)


def multi_head_attention(
    query: Tensor,
    key: Tensor,
    value: Tensor,
    heads: int,
    dropout: Optional[nn.Module] = None,
    return_weights: bool = False,
) -> Union[Tensor, Tuple[Tensor, Tensor]]:
    """Multi-head scaled dot-product attention computed in float32 (float64 stays float64).

    query (B, Lq, C), key / value (B, Lk, C) already projected; returns (B, Lq, C) in query's dtype,
    plus the post-softmax weights (B, heads, Lq, Lk) if ``return_weights`` (explicit path, which is
    also :func:`multi_head_attention_ref`'s computation). ``dropout`` (an ``nn.Dropout`` module, so
    every random draw belongs to a module) acts on the attention weights.
    """
    out_dtype = query.dtype
    dtype = torch.promote_types(query.dtype, torch.float32)
    dropout_active = dropout is not None and dropout.training and dropout.p > 0
    with torch.autocast(device_type=query.device.type, enabled=False):
        q = _split_heads(query.to(dtype), heads)
        k = _split_heads(key.to(dtype), heads)
        v = _split_heads(value.to(dtype), heads)
        if return_weights or dropout_active:
            attended, weights = _explicit_attention(q, k, v, dropout if dropout_active else None)
        else:
            attended = F.scaled_dot_product_attention(q, k, v)
    batch, _, length, head_dim = attended.shape
    merged = attended.transpose(1, 2).reshape(batch, length, heads * head_dim).to(out_dtype)
    if return_weights:
        return merged, weights
    return merged


def _explicit_attention(q: Tensor, k: Tensor, v: Tensor, dropout: Optional[nn.Module]) -> Tuple[Tensor, Tensor]:
    scores = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])
    weights = torch.softmax(scores, dim=-1)
    attended = (weights if dropout is None else dropout(weights)) @ v
    return attended, weights


def multi_head_attention_ref(query: Tensor, key: Tensor, value: Tensor, heads: int) -> Tensor:
    """Plain reference for :func:`multi_head_attention` without dropout (tests only)."""
    attended, _ = _explicit_attention(
        _split_heads(query, heads), _split_heads(key, heads), _split_heads(value, heads), None
    )
    batch, _, length, head_dim = attended.shape
    return attended.transpose(1, 2).reshape(batch, length, heads * head_dim)


@dataclass
class CrossAttentionConfig:
    """BEV-query cross-attention to pooled camera tokens with a gated merge."""

    # Attention heads; every stage width (64..512) must be divisible by it. 8 follows DETR-style
    # decoders (TransFuser's neck uses 8).
    num_heads: int = 8
    # Camera token grid (rows, columns) after average pooling: 8 x 32 = 256 tokens is TransFuser's
    # image grid, so the key set is the same size at every stage and the cost linear in BEV cells.
    token_height: int = 8
    token_width: int = 32
    # Dropout on attention weights and on the attended features (TransFuser's 0.1).
    dropout: float = 0.1
    # "residual": out = bev + g * attended (identity path kept intact; default);
    # "convex": out = g * attended + (1 - g) * bev (the gate can also suppress the BEV input).
    gate_mode: str = "residual"

    def __post_init__(self) -> None:
        reject_non_finite(self)
        if self.num_heads < 1:
            raise ValueError(f"num_heads must be >= 1, got {self.num_heads}")
        if self.token_height < 1 or self.token_width < 1:
            raise ValueError(
                f"token_height and token_width must be >= 1, got {self.token_height}, {self.token_width}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.gate_mode not in GATE_MODES:
            raise ValueError(f"gate_mode must be one of {GATE_MODES}, got {self.gate_mode!r}")


class GatedCrossAttention(nn.Module):
    """BEV cells attend to pooled camera tokens; the result is merged by a sigmoid gate.

    forward(bev (B, C, Hb, Wb), image (B, Ci, Hi, Wi), query_pos (B, C, Hb, Wb) | None)
    -> (B, C, Hb, Wb). Without ``query_pos`` the queries get a 2-D sine encoding of the BEV cell.
    """

    def __init__(self, config: CrossAttentionConfig, channels: int, image_channels: int) -> None:
        super().__init__()
        if channels % config.num_heads != 0:
            raise ValueError(f"channels {channels} must be divisible by num_heads {config.num_heads}")
        if channels % SINE_CHANNEL_GROUPS != 0:
            raise ValueError(f"channels must be divisible by 4 for the sine query encoding, got {channels}")
        if image_channels < 1:
            raise ValueError(f"image_channels must be >= 1, got {image_channels}")
        self.config = config
        self.channels = channels
        self.image_channels = image_channels
        tokens = config.token_height * config.token_width
        self.query_norm = nn.LayerNorm(channels)
        self.token_norm = nn.LayerNorm(image_channels)
        self.key_position = nn.Parameter(torch.randn(tokens, image_channels) * KEY_POSITION_INIT_STD)
        self.query_proj = nn.Linear(channels, channels)
        self.key_proj = nn.Linear(image_channels, channels)
        self.value_proj = nn.Linear(image_channels, channels)
        self.out_proj = nn.Linear(channels, channels)
        self.out_dropout = nn.Dropout(config.dropout)
        self.attention_dropout = nn.Dropout(config.dropout)
        self.gate = nn.Linear(2 * channels, channels)

    def forward(
        self,
        bev: Tensor,
        image: Tensor,
        query_pos: Optional[Tensor] = None,
        return_attention: bool = False,
    ) -> Union[Tensor, Tuple[Tensor, Tensor]]:
        """Returns (B, C, Hb, Wb), plus weights (B, heads, Hb*Wb, tokens) if ``return_attention``."""
        if bev.dim() != 4 or bev.shape[1] != self.channels:
            raise ValueError(f"bev must be (B, {self.channels}, Hb, Wb), got shape {tuple(bev.shape)}")
        if image.dim() != 4 or image.shape[1] != self.image_channels:
            raise ValueError(
                f"image must be (B, {self.image_channels}, Hi, Wi), got shape {tuple(image.shape)}"
            )
        if image.shape[0] != bev.shape[0]:
            raise ValueError(f"batch sizes differ: bev {bev.shape[0]}, image {image.shape[0]}")
        if query_pos is not None and query_pos.shape[1:] != bev.shape[1:]:
            raise ValueError(f"query_pos must be (B, C, Hb, Wb) like bev, got {tuple(query_pos.shape)}")
        batch, channels, height, width = bev.shape
        bev_tokens = bev.flatten(2).transpose(1, 2)  # (B, Hb*Wb, C)
        if query_pos is None:
            position = sine_position_2d(height, width, channels, bev.device, bev_tokens.dtype)[None]
        else:
            position = query_pos.flatten(2).transpose(1, 2)
        pooled = F.adaptive_avg_pool2d(image, (self.config.token_height, self.config.token_width))
        image_tokens = layer_norm_float32(self.token_norm, pooled.flatten(2).transpose(1, 2))  # (B, T, Ci)
        query = self.query_proj(layer_norm_float32(self.query_norm, bev_tokens) + position)
        key = self.key_proj(image_tokens + self.key_position.to(image_tokens.dtype))
        value = self.value_proj(image_tokens)
        result = multi_head_attention(
            query, key, value, self.config.num_heads, self.attention_dropout, return_weights=return_attention
        )
        attended_tokens, weights = result if return_attention else (result, None)
        attended = self.out_dropout(self.out_proj(attended_tokens))
        gate_logits = self.gate(torch.cat((bev_tokens, attended.to(bev_tokens.dtype)), dim=-1))
        dtype = torch.promote_types(bev.dtype, torch.float32)
        with torch.autocast(device_type=bev.device.type, enabled=False):
            gate = torch.sigmoid(gate_logits.to(dtype))
            base = bev_tokens.to(dtype)
            merged = gate * attended.to(dtype)
            if self.config.gate_mode == "residual":
                merged = base + merged
            else:
                merged = merged + (1.0 - gate) * base
        out = merged.to(bev.dtype).transpose(1, 2).reshape(batch, channels, height, width)
        if return_attention:
            return out, weights
        return out


__all__ = [
    "CrossAttentionConfig",
    "GATE_MODES",
    "GatedCrossAttention",
    "layer_norm_float32",
    "multi_head_attention",
    "multi_head_attention_ref",
    "sine_position_2d",
]
