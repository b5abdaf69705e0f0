"""Fusion variant ``sa``: TransFuser's GPT self-attention fusion (self_attention.py), the baseline."""

from __future__ import annotations

from typing import Sequence, Tuple

import torch
from torch import nn

from navsim_gmf.model.fusion.base import FusionStage, StageSpec
from navsim_gmf.model.fusion.registry import register_fusion_variant
from navsim_gmf.model.fusion.self_attention import SelfAttentionFusion


class SelfAttentionStage(FusionStage):
    """Adapts TransFuser's GPT fusion module (self_attention.py) to the stage contract."""

    def __init__(self, image_channels: int, lidar_channels: int, module: nn.Module) -> None:
        super().__init__(image_channels, lidar_channels)
        self.module = module

    def fuse(
        self, image: torch.Tensor, lidar: torch.Tensor, image_pyramid: Sequence[torch.Tensor]
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        return self.module(image, lidar, image_pyramid)


@register_fusion_variant("sa")
def build(spec: StageSpec) -> FusionStage:  # noqa: D103
    module = SelfAttentionFusion(spec.config.self_attention, spec.image_channels, spec.lidar_channels)
    # TransFuser's camera tokens need no projection when the token width is the camera width (the
    # default); otherwise the camera-side output conv only feeds the camera output, which the last
    # stage does not use, and it would get no gradient.
    if not spec.image_output_used and any(True for _ in module.image_out.parameters()):
        raise ValueError(
            "self_attention.embed_dim differs from the camera width, so the last stage's camera "
            "output conv would get no gradient: leave embed_dim unset or use the image feature "
            "(backbone use_image_feature=True)"
        )
    return SelfAttentionStage(spec.image_channels, spec.lidar_channels, module)
