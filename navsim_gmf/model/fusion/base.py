"""The contract every fusion stage of the backbone obeys, and what a variant's factory is given.

The backbone runs the camera and LiDAR encoders stage by stage and, after each of the four stages,
hands both feature maps to one `FusionStage`, which exchanges information between the branches and
returns both maps with their shapes unchanged. Which stage is used (TransFuser's GPT, cross-attention,
GM-Fusion, ...) is chosen by name through `navsim_gmf.model.fusion.registry`: a variant's factory
takes a :class:`StageSpec` and returns a `FusionStage` (docs/contributing.md, "Adding a fusion
variant").
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, Sequence, Tuple

import torch
from torch import nn

# Image and BEV maps are (B, C, H, W).
FEATURE_MAP_NDIM = 4


@dataclass(frozen=True)
class StageSpec:
    """Everything a variant's factory needs to build the stage after one encoder stage."""

    # The whole FusionConfig: a variant reads its components' configs from it.
    config: Any
    # Channels of the camera and LiDAR maps at this stage (64 / 128 / 256 / 512 for ResNet-34).
    image_channels: int
    lidar_channels: int
    # 0-based encoder stage.
    stage_index: int
    # Camera channels of stages 0..stage_index (the last one = image_channels), for multi-level reads.
    pyramid_channels: Tuple[int, ...]
    # False when nothing reads this stage's camera output (the backbone's last stage by default):
    # create no parameters that only feed it, so every parameter gets a gradient under DDP.
    image_output_used: bool = True


class FusionStage(nn.Module, abc.ABC):
    """One fusion block between the camera and LiDAR branches at one encoder scale.

    Subclasses implement `fuse`; `forward` checks the contract (4-D maps, same batch, a pyramid
    whose last level has the current image's channels) and that shapes are preserved.
    """

    def __init__(self, image_channels: int, lidar_channels: int) -> None:
        super().__init__()
        if image_channels <= 0:
            raise ValueError(f"image_channels must be positive, got {image_channels}")
        if lidar_channels <= 0:
            raise ValueError(f"lidar_channels must be positive, got {lidar_channels}")
        self.image_channels = image_channels
        self.lidar_channels = lidar_channels

    @abc.abstractmethod
    def fuse(
        self, image: torch.Tensor, lidar: torch.Tensor, image_pyramid: Sequence[torch.Tensor]
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        """Exchange information between the branches.

        :param image: (B, Ci, Hi, Wi) camera features of the current stage.
        :param lidar: (B, Cl, Hl, Wl) LiDAR (BEV) features of the current stage.
        :param image_pyramid: camera features of stages 1..k (k = this stage), finest first; the
            last entry is `image` itself.
        :return: (image (B, Ci, Hi, Wi), lidar (B, Cl, Hl, Wl)) updated.
        """

    def forward(
        self, image: torch.Tensor, lidar: torch.Tensor, image_pyramid: Sequence[torch.Tensor]
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        """See `fuse`; validates the inputs and that the shapes are preserved."""
        check_stage_inputs(image, lidar, image_pyramid, self.image_channels, self.lidar_channels)
        image_out, lidar_out = self.fuse(image, lidar, image_pyramid)
        if image_out.shape != image.shape or lidar_out.shape != lidar.shape:
            raise RuntimeError(
                f"{type(self).__name__} changed shapes: image {tuple(image.shape)} -> "
                f"{tuple(image_out.shape)}, lidar {tuple(lidar.shape)} -> {tuple(lidar_out.shape)}"
            )
        return image_out, lidar_out


def check_stage_inputs(
    image: torch.Tensor,
    lidar: torch.Tensor,
    image_pyramid: Sequence[torch.Tensor],
    image_channels: int,
    lidar_channels: int,
) -> None:
    """Raise ValueError when the inputs of a fusion stage break the contract."""
    if image.ndim != FEATURE_MAP_NDIM or lidar.ndim != FEATURE_MAP_NDIM:
        raise ValueError(
            f"image and lidar must be (B, C, H, W), got {tuple(image.shape)} and {tuple(lidar.shape)}"
        )
    if image.shape[0] != lidar.shape[0]:
        raise ValueError(f"batch sizes differ: image {image.shape[0]}, lidar {lidar.shape[0]}")
    if image.shape[1] != image_channels:
        raise ValueError(f"image has {image.shape[1]} channels, stage expects {image_channels}")
    if lidar.shape[1] != lidar_channels:
        raise ValueError(f"lidar has {lidar.shape[1]} channels, stage expects {lidar_channels}")
    if len(image_pyramid) == 0:
        raise ValueError("image_pyramid must hold at least the current image features")
    for level, feature in enumerate(image_pyramid):
        if feature.ndim != FEATURE_MAP_NDIM or feature.shape[0] != image.shape[0]:
            raise ValueError(
                f"image_pyramid[{level}] must be (B, C, H, W) with B = {image.shape[0]}, "
                f"got {tuple(feature.shape)}"
            )
    if image_pyramid[-1].shape[1] != image_channels:
        raise ValueError(
            f"the last image_pyramid level must be the current image ({image_channels} channels), "
            f"got {image_pyramid[-1].shape[1]} channels"
        )
