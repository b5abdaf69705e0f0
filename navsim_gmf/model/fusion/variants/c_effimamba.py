"""Fusion variant ``c_effimamba``: TransFuser's fusion block with its GPT replaced by one EfficientVMamba
block over a canvas that places the LiDAR map and the camera map (pooled to the BEV grid) side by side."""

from __future__ import annotations

from typing import Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from navsim_gmf.model.fusion.base import FusionStage, StageSpec
from navsim_gmf.model.fusion.effimamba import EfficientMambaBlock
from navsim_gmf.model.fusion.registry import register_fusion_variant

# Width axis of a (B, C, H, W) map: the canvas is laid out along it.
WIDTH_DIM = 3


class CrossMambaFusionStage(FusionStage):
    """`c_effimamba`: EfficientVMamba over [LiDAR map | camera pooled to the BEV grid].

    The camera map is average-pooled to the LiDAR grid (Hl, Wl) and projected to the LiDAR width by a
    1x1 conv (un-gated), placed to the right of the LiDAR map to form a (B, Cl, Hl, 2 Wl) canvas, run
    through one EfficientVMamba block, split, projected back by 1x1 convs and added to both branches
    (the camera half bilinearly upsampled to (Hi, Wi)), as TransFuser does with its GPT's tokens.
    With `image_output_used` False the camera branch is returned unchanged (no camera projection).
    """

    def __init__(
        self, image_channels: int, lidar_channels: int, mamba_block: nn.Module, image_output_used: bool = True
    ) -> None:
        super().__init__(image_channels, lidar_channels)
        self.image_to_bev = nn.Conv2d(image_channels, lidar_channels, kernel_size=1)
        self.mamba_block = mamba_block
        self.lidar_out = nn.Conv2d(lidar_channels, lidar_channels, kernel_size=1)
        self.image_out = (
            nn.Conv2d(lidar_channels, image_channels, kernel_size=1) if image_output_used else None
        )

    def fuse(
        self, image: torch.Tensor, lidar: torch.Tensor, image_pyramid: Sequence[torch.Tensor]
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        bev_height, bev_width = lidar.shape[2:]
        camera = self.image_to_bev(F.adaptive_avg_pool2d(image, (bev_height, bev_width)))
        canvas = self.mamba_block(torch.cat((lidar, camera.to(lidar.dtype)), dim=WIDTH_DIM))
        lidar_part, camera_part = canvas.split(bev_width, dim=WIDTH_DIM)
        lidar_out = lidar + self.lidar_out(lidar_part)
        if self.image_out is None:
            return image, lidar_out
        camera_update = F.interpolate(
            self.image_out(camera_part), size=image.shape[2:], mode="bilinear", align_corners=False
        )
        return image + camera_update.to(image.dtype), lidar_out


@register_fusion_variant("c_effimamba")
def build(spec: StageSpec) -> FusionStage:  # noqa: D103
    return CrossMambaFusionStage(spec.image_channels, spec.lidar_channels,
                                 EfficientMambaBlock(spec.config.effimamba, spec.lidar_channels),
                                 image_output_used=spec.image_output_used)
