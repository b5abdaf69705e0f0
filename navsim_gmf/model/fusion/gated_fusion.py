"""The gated-fusion skeleton: GM-Fusion and the variants that drop some of its parts (Figure 2, right).

`GatedFusionStage` always has the gated cross-attention; the variants of `variants/` inject the
other components, and with every one present it is the full GM-Fusion stage (variant `gmf`):

    image (B, Ci, Hi, Wi)           lidar (B, Cl, Hl, Wl)        image_pyramid [levels 1..k]
         \\                          /
    (1)  ChannelAttentionAlign (or identity)  -> image_a, lidar_a
    (2)  fused  = GatedCrossAttention(bev=lidar_a, image=image_a)      (BEV queries, camera K/V, gate)
         camera = fused - lidar_a             (camera-in-BEV: the camera part the gate admitted)
    (3)  three parallel SSM blocks (BEV-SSM or EfficientVMamba, or none):
         query = SSM_lidar(lidar_a) + SSM_camera(camera)    ("summed aligned features")
               + SSM_fused(fused)                           ("BEV features")
         without SSM blocks: query = fused
    (4)  bev   = HCA(query, image levels = pyramid[:-1] + [image_a])   (or bev = query without HCA)
    (5)  lidar_out = lidar + out_proj(bev)                              (1x1 conv, residual)
    (6)  image_out = image_a + feedback(mean over cells of out_proj(bev))  (per-channel, optional)

`ca`, `ca_effimamba`, `hca_effimamba` and `hca_bevssm` are this skeleton with fixed parts missing or
swapped (neighbouring rows of the paper's fusion-style table differ in one component). See
docs/fusion.md for why each choice was made.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import torch
from torch import nn

from navsim_gmf.common.validation import reject_non_finite
from navsim_gmf.model.fusion.base import FusionStage, StageSpec
from navsim_gmf.model.fusion.bev_ssm import BEVSSMBlock
from navsim_gmf.model.fusion.channel_attention import ChannelAttentionAlign
from navsim_gmf.model.fusion.cross_attention import GatedCrossAttention
from navsim_gmf.model.fusion.effimamba import EfficientMambaBlock
from navsim_gmf.model.fusion.hca import HierarchicalDeformableCrossAttention
from navsim_gmf.ops.numerics import PointwiseConv2d


@dataclass
class GatedFusionConfig:
    """Settings of the gated-fusion skeleton that belong to no single component (every variant built
    on `GatedFusionStage` reads them; FusionConfig.gm_fusion)."""

    # Feed the LiDAR-branch update back into the camera branch as a per-channel offset computed from
    # its mean over the BEV cells. True gives the camera branch LiDAR context in every variant of the
    # skeleton (TransFuser also updates both branches); False leaves image_out = image_a.
    image_feedback: bool = True

    def __post_init__(self) -> None:
        reject_non_finite(self)
        if not isinstance(self.image_feedback, bool):
            raise ValueError(f"image_feedback must be a bool, got {self.image_feedback!r}")


class ParallelBEVBlocks(nn.Module):
    """Three SSM blocks over three BEV feature types, integrated by summation.

    forward(lidar, camera, fused), each (B, C, H, W) -> (B, C, H, W).
    """

    def __init__(self, lidar_block: nn.Module, camera_block: nn.Module, fused_block: nn.Module) -> None:
        super().__init__()
        self.lidar_block = lidar_block
        self.camera_block = camera_block
        self.fused_block = fused_block

    def forward(self, lidar: torch.Tensor, camera: torch.Tensor, fused: torch.Tensor) -> torch.Tensor:
        aligned_sum = self.lidar_block(lidar) + self.camera_block(camera)
        return aligned_sum + self.fused_block(fused)


class GatedFusionStage(FusionStage):
    """The gated-fusion skeleton (module docstring); `None` components are replaced as documented.
    GM-Fusion when every component is present.

    :param align: cross-modal channel alignment, or None for the identity.
    :param cross_attention: gated BEV-to-camera cross-attention (always present: the skeleton's
        gated fusion).
    :param bev_blocks: the three parallel SSM blocks, or None (query = fused map).
    :param hca: hierarchical deformable cross-attention over the image pyramid, or None (skipped).
    :param image_output_used: False when nothing reads the camera output (no feedback layer then).
    """

    def __init__(
        self,
        config: GatedFusionConfig,
        image_channels: int,
        lidar_channels: int,
        cross_attention: nn.Module,
        align: Optional[nn.Module] = None,
        bev_blocks: Optional[ParallelBEVBlocks] = None,
        hca: Optional[nn.Module] = None,
        image_output_used: bool = True,
    ) -> None:
        super().__init__(image_channels, lidar_channels)
        self.config = config
        self.align = align
        self.cross_attention = cross_attention
        self.bev_blocks = bev_blocks
        self.hca = hca
        self.out_proj = PointwiseConv2d(lidar_channels, lidar_channels)
        # Only created when something reads the camera output: it would get no gradient otherwise.
        use_feedback = config.image_feedback and image_output_used
        self.image_feedback = nn.Linear(lidar_channels, image_channels) if use_feedback else None

    def fuse(
        self, image: torch.Tensor, lidar: torch.Tensor, image_pyramid: Sequence[torch.Tensor]
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        if self.align is not None:
            image_a, lidar_a = self.align(image, lidar)
        else:
            image_a, lidar_a = image, lidar
        fused = self.cross_attention(lidar_a, image_a)
        if self.bev_blocks is not None:
            camera = fused - lidar_a
            query = self.bev_blocks(lidar_a, camera, fused)
        else:
            query = fused
        if self.hca is not None:
            levels = list(image_pyramid[:-1]) + [image_a]
            bev = self.hca(query, levels)
        else:
            bev = query
        update = self.out_proj(bev)
        lidar_out = lidar + update
        if self.image_feedback is not None:
            context = self.image_feedback(update.mean(dim=(2, 3)))
            image_out = image_a + context[:, :, None, None]
        else:
            image_out = image_a
        return image_out, lidar_out


# The parallel SSM block kinds the skeleton's variants use.
SSM_BLOCK_EFFIMAMBA, SSM_BLOCK_BEV_SSM = "effimamba", "bev_ssm"


def build_gated_fusion(spec: StageSpec, *, channel_attention: bool, ssm_block: Optional[str], hca: bool) -> GatedFusionStage:
    """The skeleton with the named parts (components are built in this fixed order, so a variant's
    initial weights do not depend on how its factory is written)."""
    config, image_channels, lidar_channels = spec.config, spec.image_channels, spec.lidar_channels

    def ssm() -> nn.Module:
        if ssm_block == SSM_BLOCK_EFFIMAMBA:
            return EfficientMambaBlock(config.effimamba, lidar_channels)
        return BEVSSMBlock(config.bev_ssm, lidar_channels)

    return GatedFusionStage(
        config.gm_fusion,
        image_channels,
        lidar_channels,
        cross_attention=GatedCrossAttention(config.cross_attention, lidar_channels, image_channels),
        align=ChannelAttentionAlign(config.channel_attention, image_channels, lidar_channels) if channel_attention else None,
        bev_blocks=ParallelBEVBlocks(ssm(), ssm(), ssm()) if ssm_block is not None else None,
        hca=HierarchicalDeformableCrossAttention(config.hca, lidar_channels, spec.pyramid_channels) if hca else None,
        image_output_used=spec.image_output_used,
    )
