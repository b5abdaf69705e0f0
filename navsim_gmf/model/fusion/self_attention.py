"""The ``sa`` baseline fusion stage: TransFuser's GPT self-attention over pooled camera + LiDAR tokens.

Behaviour follows NAVSIM v1.1's TransFuser (facts in docs/attention.md), written
afresh: average-pool the camera map to 8 x 32 and the LiDAR map to 8 x 8 tokens, 1x1 conv the LiDAR
tokens to the camera width (TransFuser's ``lidar_channel_to_img``, present at every stage even where
the widths are equal), add a learned positional embedding, run a pre-LN GPT (2 layers, 4 heads,
MLP x4, ReLU, dropout 0.1, final LayerNorm), split, 1x1 conv the LiDAR tokens back
(``img_channel_to_lidar``), bilinear upsample and add residually into both branches. The camera
tokens enter and leave the GPT unprojected, as TransFuser's; an ``embed_dim`` other than the camera
width (our option) adds 1x1 convs on the camera side.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from navsim_gmf.ops.numerics import Float32LayerNorm, multi_head_attention
from navsim_gmf.geometry import NAVSIM_GEOMETRY, RESNET_OUTPUT_STRIDE, fill_unset
from navsim_gmf.common.validation import reject_non_finite, require_at_least, set_fields

MLP_ACTIVATIONS = ("relu", "gelu")
# TransFuser's stitched camera input (H, W), whose stride-32 grid is its 8 x 32 camera tokens.
TRANSFUSER_CAMERA_SIZE = (256, 1024)


@dataclass
class SelfAttentionFusionConfig:
    """TransFuser's GPT fusion block (defaults are TransFuser's)."""

    # Camera and LiDAR token grids after average pooling (rows, columns): the stride-32 grid of each
    # input, derived by GMFDriveConfig (TransFuser's 256/32 x 1024/32 and 256/32 x 256/32 when unset).
    image_token_height: Optional[int] = None
    image_token_width: Optional[int] = None
    lidar_token_height: Optional[int] = None
    lidar_token_width: Optional[int] = None
    # Transformer depth, heads and MLP expansion.
    num_layers: int = 2
    num_heads: int = 4
    mlp_ratio: int = 4
    # TransFuser replaced GPT's GELU by ReLU in the MLP.
    mlp_activation: str = "relu"
    # Dropout after adding the positional embedding, on attention weights, and on residual branches.
    embedding_dropout: float = 0.1
    attention_dropout: float = 0.1
    residual_dropout: float = 0.1
    # Token width (None: the camera width, as TransFuser, whose camera tokens need no projection).
    embed_dim: Optional[int] = None
    # Std of the normal initialisation of every Linear (GPT's 0.02; biases zero, LayerNorm 1 / 0).
    init_std: float = 0.02

    def __post_init__(self) -> None:
        reject_non_finite(self)
        require_at_least(self, 1, "num_layers", "num_heads", "mlp_ratio", *set_fields(
            self, "image_token_height", "image_token_width", "lidar_token_height", "lidar_token_width"))
        if self.mlp_activation not in MLP_ACTIVATIONS:
            raise ValueError(f"mlp_activation must be one of {MLP_ACTIVATIONS}, got {self.mlp_activation!r}")
        for name in ("embedding_dropout", "attention_dropout", "residual_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if self.embed_dim is not None and (self.embed_dim < 1 or self.embed_dim % self.num_heads):
            raise ValueError(
                f"embed_dim must be a positive multiple of num_heads {self.num_heads}, got {self.embed_dim}"
            )
        if self.init_std <= 0:
            raise ValueError(f"init_std must be > 0, got {self.init_std}")

    def resolved(self) -> "SelfAttentionFusionConfig":  # noqa: D102
        lidar_rows, lidar_columns = NAVSIM_GEOMETRY.token_grid
        return fill_unset(self, {
            "image_token_height": TRANSFUSER_CAMERA_SIZE[0] // RESNET_OUTPUT_STRIDE,
            "image_token_width": TRANSFUSER_CAMERA_SIZE[1] // RESNET_OUTPUT_STRIDE,
            "lidar_token_height": lidar_rows, "lidar_token_width": lidar_columns})


class _SelfAttentionLayer(nn.Module):
    """Multi-head self-attention with fused QKV projection; attention in float32."""

    def __init__(self, width: int, heads: int, attention_dropout: float, residual_dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.attention_dropout = nn.Dropout(attention_dropout)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.residual_dropout = nn.Dropout(residual_dropout)

    def forward(self, x: Tensor, return_weights: bool = False) -> Union[Tensor, Tuple[Tensor, Tensor]]:
        query, key, value = self.qkv(x).chunk(3, dim=-1)
        result = multi_head_attention(
            query, key, value, self.heads, self.attention_dropout, return_weights=return_weights
        )
        attended, weights = result if return_weights else (result, None)
        out = self.residual_dropout(self.proj(attended))
        return (out, weights) if return_weights else out


class _GPTBlock(nn.Module):
    """Pre-LN transformer block: x + attn(LN(x)), then x + MLP(LN(x))."""

    def __init__(self, width: int, config: SelfAttentionFusionConfig) -> None:
        super().__init__()
        self.norm_attention = Float32LayerNorm(width)
        self.norm_mlp = Float32LayerNorm(width)
        self.attention = _SelfAttentionLayer(
            width, config.num_heads, config.attention_dropout, config.residual_dropout
        )
        activation = nn.ReLU(inplace=True) if config.mlp_activation == "relu" else nn.GELU()
        self.mlp = nn.Sequential(
            nn.Linear(width, config.mlp_ratio * width),
            activation,
            nn.Linear(config.mlp_ratio * width, width),
            nn.Dropout(config.residual_dropout),
        )

    def forward(self, x: Tensor, return_weights: bool = False) -> Union[Tensor, Tuple[Tensor, Tensor]]:
        result = self.attention(self.norm_attention(x), return_weights=return_weights)
        attended, weights = result if return_weights else (result, None)
        x = x + attended
        x = x + self.mlp(self.norm_mlp(x))
        return (x, weights) if return_weights else x


def _camera_projection(in_channels: int, out_channels: int) -> nn.Module:
    # TransFuser's camera tokens enter and leave the GPT as they are: an identity at its widths.
    if in_channels == out_channels:
        return nn.Identity()
    return nn.Conv2d(in_channels, out_channels, kernel_size=1)


class SelfAttentionFusion(nn.Module):
    """TransFuser's GPT fusion stage.

    forward(image (B, Ci, Hi, Wi), lidar (B, Cl, Hl, Wl), image_pyramid) -> (image, lidar), same
    shapes. ``image_pyramid`` (the camera stages so far) is accepted for the common stage contract
    and not used: TransFuser fuses only the current scale.
    """

    def __init__(self, config: SelfAttentionFusionConfig, image_channels: int, lidar_channels: int) -> None:
        super().__init__()
        config = config.resolved()
        if image_channels < 1 or lidar_channels < 1:
            raise ValueError(
                f"image_channels and lidar_channels must be >= 1, got {image_channels}, {lidar_channels}"
            )
        width = image_channels if config.embed_dim is None else config.embed_dim
        if width % config.num_heads != 0:
            raise ValueError(f"token width {width} must be divisible by num_heads {config.num_heads}")
        self.config = config
        self.image_channels = image_channels
        self.lidar_channels = lidar_channels
        self.width = width
        self.image_tokens = config.image_token_height * config.image_token_width
        self.lidar_tokens = config.lidar_token_height * config.lidar_token_width
        self.image_in = _camera_projection(image_channels, width)
        self.image_out = _camera_projection(width, image_channels)
        # TransFuser's lidar_channel_to_img / img_channel_to_lidar: 1x1 convs at every stage.
        self.lidar_in = nn.Conv2d(lidar_channels, width, kernel_size=1)
        self.lidar_out = nn.Conv2d(width, lidar_channels, kernel_size=1)
        self.position = nn.Parameter(torch.zeros(1, self.image_tokens + self.lidar_tokens, width))
        self.embedding_dropout = nn.Dropout(config.embedding_dropout)
        self.blocks = nn.ModuleList(_GPTBlock(width, config) for _ in range(config.num_layers))
        self.final_norm = Float32LayerNorm(width)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.normal_(module.weight, std=self.config.init_std)
                nn.init.zeros_(module.bias)
            elif isinstance(module, nn.LayerNorm):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def _check_inputs(self, image: Tensor, lidar: Tensor) -> None:
        if image.dim() != 4 or image.shape[1] != self.image_channels:
            raise ValueError(
                f"image must be (B, {self.image_channels}, Hi, Wi), got shape {tuple(image.shape)}"
            )
        if lidar.dim() != 4 or lidar.shape[1] != self.lidar_channels:
            raise ValueError(
                f"lidar must be (B, {self.lidar_channels}, Hl, Wl), got shape {tuple(lidar.shape)}"
            )
        if image.shape[0] != lidar.shape[0]:
            raise ValueError(f"batch sizes differ: image {image.shape[0]}, lidar {lidar.shape[0]}")

    def forward(
        self,
        image: Tensor,
        lidar: Tensor,
        image_pyramid: Sequence[Tensor] = (),
        return_attention: bool = False,
    ) -> Union[Tuple[Tensor, Tensor], Tuple[Tensor, Tensor, List[Tensor]]]:
        """Returns (image, lidar); with ``return_attention`` also each layer's weights
        (B, heads, T, T), T = image tokens + LiDAR tokens (camera tokens first)."""
        self._check_inputs(image, lidar)
        cfg = self.config
        batch = image.shape[0]
        image_grid = F.adaptive_avg_pool2d(image, (cfg.image_token_height, cfg.image_token_width))
        lidar_grid = F.adaptive_avg_pool2d(lidar, (cfg.lidar_token_height, cfg.lidar_token_width))
        image_seq = self.image_in(image_grid).flatten(2).transpose(1, 2)  # (B, Ti, E)
        lidar_seq = self.lidar_in(lidar_grid).flatten(2).transpose(1, 2)  # (B, Tl, E)
        tokens = torch.cat((image_seq, lidar_seq.to(image_seq.dtype)), dim=1)
        x = self.embedding_dropout(tokens + self.position.to(tokens.dtype))
        all_weights: List[Tensor] = []
        for block in self.blocks:
            if return_attention:
                x, weights = block(x, return_weights=True)
                all_weights.append(weights)
            else:
                x = block(x)
        x = self.final_norm(x)
        image_fused = x[:, : self.image_tokens].transpose(1, 2).reshape(
            batch, self.width, cfg.image_token_height, cfg.image_token_width
        )
        lidar_fused = x[:, self.image_tokens :].transpose(1, 2).reshape(
            batch, self.width, cfg.lidar_token_height, cfg.lidar_token_width
        )
        image_up = F.interpolate(
            self.image_out(image_fused), size=image.shape[-2:], mode="bilinear", align_corners=False
        )
        lidar_up = F.interpolate(
            self.lidar_out(lidar_fused), size=lidar.shape[-2:], mode="bilinear", align_corners=False
        )
        image_out = image + image_up.to(image.dtype)
        lidar_out = lidar + lidar_up.to(lidar.dtype)
        if return_attention:
            return image_out, lidar_out, all_weights
        return image_out, lidar_out


__all__ = ["MLP_ACTIVATIONS", "SelfAttentionFusion", "SelfAttentionFusionConfig"]
