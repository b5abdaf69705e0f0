"""GM-Fusion and the other compositions of fusion components (the paper's Figure 2, right).

`GMFusionStage` is one skeleton whose components are injected by the variant factories of
`registry.py`; with all of them present it is the full GM-Fusion stage:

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

`CrossMambaFusionStage` is the `c_effimamba` baseline: TransFuser's fusion block with its GPT replaced
by one EfficientVMamba block over a canvas that places the LiDAR map and the camera map (pooled to
the BEV grid) side by side. `SelfAttentionStage` adapts TransFuser's GPT stage to `FusionStage`.
See docs/fusion.md for why each choice was made.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from navsim_gmf.model.fusion.base import FusionStage
from navsim_gmf.common.validation import reject_non_finite

# Width axis of a (B, C, H, W) map: the c_effimamba canvas is laid out along it.
WIDTH_DIM = 3


@dataclass
class GMFusionConfig:
    """Settings of the GM-Fusion skeleton that belong to no single component."""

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


class GMFusionStage(FusionStage):
    """The GM-Fusion skeleton (module docstring); `None` components are replaced as documented.

    :param align: cross-modal channel alignment, or None for the identity.
    :param cross_attention: gated BEV-to-camera cross-attention (always present: the skeleton's
        gated fusion).
    :param bev_blocks: the three parallel SSM blocks, or None (query = fused map).
    :param hca: hierarchical deformable cross-attention over the image pyramid, or None (skipped).
    :param image_output_used: False when nothing reads the camera output (no feedback layer then).
    """

    def __init__(
        self,
        config: GMFusionConfig,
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
        self.out_proj = nn.Conv2d(lidar_channels, lidar_channels, kernel_size=1)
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


class SelfAttentionStage(FusionStage):
    """`sa`: adapts TransFuser's GPT fusion module (self_attention.py) to the stage contract."""

    def __init__(self, image_channels: int, lidar_channels: int, module: nn.Module) -> None:
        super().__init__(image_channels, lidar_channels)
        self.module = module

    def fuse(
        self, image: torch.Tensor, lidar: torch.Tensor, image_pyramid: Sequence[torch.Tensor]
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        return self.module(image, lidar, image_pyramid)
