"""GM-Fusion data flow: the composition equations checked exactly with hand-made components."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from navsim_gmf.model.fusion.gated_fusion import GatedFusionConfig, GatedFusionStage, ParallelBEVBlocks
from navsim_gmf.model.fusion.variants.c_effimamba import CrossMambaFusionStage
from navsim_gmf.model.fusion.variants.sa import SelfAttentionStage

CHANNELS = 8


pytestmark = pytest.mark.usefixtures("single_thread")


class ScaleBranches(nn.Module):
    """Channel alignment stand-in: (image, lidar) -> (2 image, 3 lidar)."""

    def forward(self, image, lidar):
        return 2.0 * image, 3.0 * lidar


class MeanCrossAttention(nn.Module):
    """Gated cross-attention stand-in: bev + 0.5 * (mean of the camera map per channel)."""

    def __init__(self):
        super().__init__()
        self.seen = None

    def forward(self, bev, image):
        self.seen = (bev, image)
        return bev + 0.5 * image.mean(dim=(2, 3), keepdim=True)


class Scale(nn.Module):
    def __init__(self, factor: float):
        super().__init__()
        self.factor = factor

    def forward(self, x):
        return self.factor * x


class RecordingHCA(nn.Module):
    """HCA stand-in: query + sum over levels of each level's mean; records the levels it saw."""

    def __init__(self):
        super().__init__()
        self.levels = None

    def forward(self, query, levels):
        self.levels = list(levels)
        return query + sum(level.mean(dim=(2, 3), keepdim=True)[:, : query.shape[1]] for level in levels)


def identity_1x1(conv: nn.Conv2d) -> None:
    with torch.no_grad():
        conv.weight.copy_(torch.eye(conv.out_channels, conv.in_channels)[:, :, None, None])
        conv.bias.zero_()


def inputs(batch=2):
    generator = torch.Generator().manual_seed(0)
    finer = torch.randn(batch, CHANNELS, 8, 32, generator=generator)
    image = torch.randn(batch, CHANNELS, 4, 16, generator=generator)
    lidar = torch.randn(batch, CHANNELS, 4, 4, generator=generator)
    return image, lidar, [finer, image]


def test_full_skeleton_follows_the_documented_equations():
    hca = RecordingHCA()
    cross = MeanCrossAttention()
    stage = GatedFusionStage(
        GatedFusionConfig(image_feedback=True),
        CHANNELS,
        CHANNELS,
        cross_attention=cross,
        align=ScaleBranches(),
        bev_blocks=ParallelBEVBlocks(Scale(1.0), Scale(10.0), Scale(100.0)),
        hca=hca,
    )
    identity_1x1(stage.out_proj)
    with torch.no_grad():
        stage.image_feedback.weight.copy_(2.0 * torch.eye(CHANNELS))
        stage.image_feedback.bias.fill_(1.0)
    image, lidar, pyramid = inputs()
    with torch.no_grad():
        image_out, lidar_out = stage(image, lidar, pyramid)

    image_a, lidar_a = 2.0 * image, 3.0 * lidar
    fused = lidar_a + 0.5 * image_a.mean(dim=(2, 3), keepdim=True)
    camera = fused - lidar_a
    query = 1.0 * lidar_a + 10.0 * camera + 100.0 * fused
    # HCA reads the earlier pyramid levels unchanged and the *aligned* current image.
    assert hca.levels[0] is pyramid[0]
    torch.testing.assert_close(hca.levels[1], image_a)
    torch.testing.assert_close(cross.seen[0], lidar_a)
    torch.testing.assert_close(cross.seen[1], image_a)
    bev = query + pyramid[0].mean(dim=(2, 3), keepdim=True)[:, :CHANNELS] + image_a.mean(dim=(2, 3), keepdim=True)
    torch.testing.assert_close(lidar_out, lidar + bev)
    expected_image = image_a + (2.0 * bev.mean(dim=(2, 3)) + 1.0)[:, :, None, None]
    torch.testing.assert_close(image_out, expected_image)


def test_missing_components_are_replaced_as_documented():
    """No alignment -> identity; no SSM blocks -> query = fused map; no HCA -> skipped."""
    stage = GatedFusionStage(GatedFusionConfig(image_feedback=False), CHANNELS, CHANNELS, cross_attention=MeanCrossAttention())
    identity_1x1(stage.out_proj)
    assert stage.image_feedback is None
    image, lidar, pyramid = inputs()
    with torch.no_grad():
        image_out, lidar_out = stage(image, lidar, pyramid)
    fused = lidar + 0.5 * image.mean(dim=(2, 3), keepdim=True)
    torch.testing.assert_close(lidar_out, lidar + fused)
    torch.testing.assert_close(image_out, image, rtol=0, atol=0)


def test_image_feedback_is_dropped_when_the_camera_output_is_unused():
    stage = GatedFusionStage(
        GatedFusionConfig(image_feedback=True), CHANNELS, CHANNELS, cross_attention=MeanCrossAttention(),
        image_output_used=False,
    )
    assert stage.image_feedback is None


def test_cross_mamba_canvas_is_lidar_then_camera_pooled_to_the_bev_grid():
    seen = {}

    class RecordCanvas(nn.Module):
        def forward(self, canvas):
            seen["canvas"] = canvas
            # Mark the halves so the split order is observable in the outputs.
            return torch.cat((canvas[..., :4], -canvas[..., 4:]), dim=3)

    stage = CrossMambaFusionStage(CHANNELS, CHANNELS, RecordCanvas())
    for conv in (stage.image_to_bev, stage.lidar_out, stage.image_out):
        identity_1x1(conv)
    image, lidar, pyramid = inputs()
    with torch.no_grad():
        image_out, lidar_out = stage(image, lidar, pyramid)
    pooled = F.adaptive_avg_pool2d(image, (4, 4))
    assert seen["canvas"].shape == (2, CHANNELS, 4, 8)
    torch.testing.assert_close(seen["canvas"][..., :4], lidar)
    torch.testing.assert_close(seen["canvas"][..., 4:], pooled)
    torch.testing.assert_close(lidar_out, 2.0 * lidar)
    upsampled = F.interpolate(-pooled, size=(4, 16), mode="bilinear", align_corners=False)
    torch.testing.assert_close(image_out, image + upsampled)


def test_cross_mamba_without_camera_output_returns_the_camera_unchanged():
    stage = CrossMambaFusionStage(CHANNELS, CHANNELS, nn.Identity(), image_output_used=False)
    assert stage.image_out is None
    image, lidar, pyramid = inputs()
    image_out, _ = stage(image, lidar, pyramid)
    assert image_out is image


def test_self_attention_stage_passes_the_pyramid_through():
    class Record(nn.Module):
        def forward(self, image, lidar, pyramid):
            self.pyramid = pyramid
            return image + 1.0, lidar - 1.0

    module = Record()
    stage = SelfAttentionStage(CHANNELS, CHANNELS, module)
    image, lidar, pyramid = inputs()
    image_out, lidar_out = stage(image, lidar, pyramid)
    assert module.pyramid is pyramid
    torch.testing.assert_close(image_out, image + 1.0)
    torch.testing.assert_close(lidar_out, lidar - 1.0)


def test_stage_that_changes_shapes_is_rejected():
    class Shrink(nn.Module):
        def forward(self, image, lidar, pyramid):
            return image, lidar[..., :2]

    stage = SelfAttentionStage(CHANNELS, CHANNELS, Shrink())
    image, lidar, pyramid = inputs()
    with pytest.raises(RuntimeError, match="changed shapes"):
        stage(image, lidar, pyramid)


def test_config_validation():
    with pytest.raises(ValueError, match="image_feedback"):
        GatedFusionConfig(image_feedback="no")
