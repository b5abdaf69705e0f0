"""Registry of fusion variants: configs, factory, shapes at four scales, gradients, precision."""

from __future__ import annotations

import pytest
import torch

from navsim_gmf.model.fusion.base import FusionStage
from navsim_gmf.model.fusion.gated_fusion import GatedFusionStage
from navsim_gmf.model.fusion.registry import FUSION_VARIANTS, FusionConfig, build_fusion_stage
from navsim_gmf.tools.ablations import PAPER_ABLATIONS, PAPER_SYSTEM_ROWS, paper_fusion_config
from navsim_gmf.model.fusion.cross_attention import CrossAttentionConfig
from navsim_gmf.model.fusion.hca import HCAConfig
from navsim_gmf.model.fusion.self_attention import SelfAttentionFusionConfig

# Reduced widths and sizes: the ResNet-34 schedule divided by 4, at a quarter of NAVSIM's sides.
STAGE_IMAGE_CHANNELS = (16, 32, 64, 128)
STAGE_LIDAR_CHANNELS = (16, 32, 64, 128)
STAGE_BEV_SIDES = (16, 8, 4, 2)
IMAGE_ASPECT = 4  # the stitched camera image is 4x wider than high, as NAVSIM's 1024 x 256


pytestmark = pytest.mark.usefixtures("single_thread")


def small_fusion_config(variant: str, **overrides) -> FusionConfig:
    """Component configs shrunk for speed, dropout off so that outputs are deterministic."""
    return FusionConfig(
        variant=variant,
        cross_attention=CrossAttentionConfig(num_heads=4, token_height=2, token_width=8, dropout=0.0),
        hca=HCAConfig(num_heads=4, num_points=2, dropout=0.0),
        self_attention=SelfAttentionFusionConfig(
            image_token_height=2,
            image_token_width=8,
            lidar_token_height=2,
            lidar_token_width=2,
            num_layers=1,
            embedding_dropout=0.0,
            attention_dropout=0.0,
            residual_dropout=0.0,
        ),
        **overrides,
    )


def stage_inputs(stage: int, batch: int, image_channels=STAGE_IMAGE_CHANNELS, lidar_channels=STAGE_LIDAR_CHANNELS):
    """(image, lidar, pyramid) of encoder stage `stage` at the reduced sizes."""
    generator = torch.Generator().manual_seed(stage)
    pyramid = [
        torch.randn(batch, image_channels[s], STAGE_BEV_SIDES[s], IMAGE_ASPECT * STAGE_BEV_SIDES[s], generator=generator)
        for s in range(stage + 1)
    ]
    side = STAGE_BEV_SIDES[stage]
    lidar = torch.randn(batch, lidar_channels[stage], side, side, generator=generator)
    return pyramid[-1], lidar, pyramid


def build_stage(config: FusionConfig, stage: int, image_channels=STAGE_IMAGE_CHANNELS, lidar_channels=STAGE_LIDAR_CHANNELS):
    torch.manual_seed(0)
    return build_fusion_stage(
        config,
        image_channels[stage],
        lidar_channels[stage],
        stage,
        pyramid_channels=image_channels[: stage + 1],
    )


@pytest.mark.parametrize("variant", FUSION_VARIANTS)
def test_every_variant_preserves_shapes_at_four_scales(variant):
    config = small_fusion_config(variant)
    for stage in range(len(STAGE_BEV_SIDES)):
        fusion = build_stage(config, stage).eval()
        assert isinstance(fusion, FusionStage)
        image, lidar, pyramid = stage_inputs(stage, batch=2)
        with torch.no_grad():
            image_out, lidar_out = fusion(image, lidar, pyramid)
        assert image_out.shape == image.shape
        assert lidar_out.shape == lidar.shape
        assert torch.isfinite(image_out).all() and torch.isfinite(lidar_out).all()
        # The stage must actually mix information into the LiDAR branch.
        assert not torch.allclose(lidar_out, lidar)


@pytest.mark.parametrize("variant", FUSION_VARIANTS)
def test_every_parameter_gets_a_gradient(variant):
    # Stage 2 has a 3-level pyramid, and image channels differ from LiDAR channels to catch mix-ups.
    image_channels = (16, 32, 48, 64)
    lidar_channels = (16, 32, 32, 64)
    stage = 2
    fusion = build_stage(small_fusion_config(variant), stage, image_channels, lidar_channels).train()
    image, lidar, pyramid = stage_inputs(stage, 2, image_channels, lidar_channels)
    image_out, lidar_out = fusion(image, lidar, pyramid)
    generator = torch.Generator().manual_seed(1)
    loss = (image_out * torch.randn(image_out.shape, generator=generator)).sum() + (
        lidar_out * torch.randn(lidar_out.shape, generator=generator)
    ).sum()
    loss.backward()
    missing = [name for name, p in fusion.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []


@pytest.mark.parametrize("variant", FUSION_VARIANTS)
def test_unused_camera_output_leaves_no_camera_only_parameter(variant):
    """With image_output_used=False a loss on the LiDAR output alone reaches every parameter."""
    stage = 1
    torch.manual_seed(0)
    fusion = build_fusion_stage(
        small_fusion_config(variant), 32, 32, stage, pyramid_channels=(16, 32), image_output_used=False
    )
    image, lidar, pyramid = stage_inputs(stage, 1)
    _, lidar_out = fusion(image, lidar, pyramid)
    lidar_out.square().mean().backward()
    assert [name for name, p in fusion.named_parameters() if p.grad is None] == []


@pytest.mark.parametrize("variant", FUSION_VARIANTS)
def test_batch_one_bf16_autocast_is_finite(variant):
    stage = 1
    fusion = build_stage(small_fusion_config(variant), stage).eval()
    image, lidar, pyramid = stage_inputs(stage, batch=1)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        image_out, lidar_out = fusion(image, lidar, pyramid)
    assert image_out.shape == image.shape and lidar_out.shape == lidar.shape
    assert torch.isfinite(image_out.float()).all() and torch.isfinite(lidar_out.float()).all()


def test_unknown_variant_raises():
    with pytest.raises(ValueError, match="variant"):
        FusionConfig(variant="transfuser")


@pytest.mark.parametrize("switch", ["use_hca", "use_channel_attention", "use_bev_ssm"])
@pytest.mark.parametrize("variant", [v for v in FUSION_VARIANTS if v != "gmf"])
def test_switches_raise_outside_gmf(variant, switch):
    with pytest.raises(ValueError, match=switch):
        FusionConfig(variant=variant, **{switch: True})
    with pytest.raises(ValueError, match=switch):
        FusionConfig(variant=variant, **{switch: False})


def test_gmf_with_every_component_off_raises():
    with pytest.raises(ValueError, match="'ca'"):
        FusionConfig(variant="gmf", use_hca=False, use_channel_attention=False, use_bev_ssm=False)


def test_non_bool_switch_raises():
    with pytest.raises(ValueError, match="use_hca"):
        FusionConfig(variant="gmf", use_hca="yes")


def test_hca_variant_needs_pyramid_channels_beyond_first_stage():
    with pytest.raises(ValueError, match="pyramid_channels"):
        build_fusion_stage(FusionConfig(variant="gmf"), 128, 128, 1)
    with pytest.raises(ValueError, match="pyramid_channels"):
        build_fusion_stage(FusionConfig(variant="sa"), 128, 128, 1, pyramid_channels=(64, 64))
    with pytest.raises(ValueError, match="stage_index"):
        build_fusion_stage(FusionConfig(variant="sa"), 64, 64, -1)


def test_stage_rejects_inputs_breaking_the_contract():
    fusion = build_stage(small_fusion_config("ca"), 1)
    image, lidar, pyramid = stage_inputs(1, 1)
    with pytest.raises(ValueError, match="channels"):
        fusion(image[:, :8], lidar, pyramid)
    with pytest.raises(ValueError, match="batch"):
        fusion(image, torch.cat((lidar, lidar)), pyramid)
    with pytest.raises(ValueError, match="image_pyramid"):
        fusion(image, lidar, [])


def test_paper_rows_cover_every_variant_and_table3_components():
    assert {row["variant"] for row in PAPER_ABLATIONS.values()} == set(FUSION_VARIANTS)
    expected_components = {
        # row: (align, bev_blocks, hca) present
        "gmf_components_hca": (False, False, True),
        "gmf_components_hca_channel_attention": (True, False, True),
        "gmf_components_hca_bev_ssm": (False, True, True),
        "gmf_components_all": (True, True, True),
    }
    for row, (align, blocks, hca) in expected_components.items():
        stage = build_fusion_stage(paper_fusion_config(row), 64, 64, 0)
        assert isinstance(stage, GatedFusionStage)
        assert (stage.align is not None, stage.bev_blocks is not None, stage.hca is not None) == (align, blocks, hca)
    for row in PAPER_SYSTEM_ROWS.values():
        FusionConfig(**row["fusion"])
    with pytest.raises(KeyError, match="gmf_components_all"):
        paper_fusion_config("no_such_row")


def test_hca_bevssm_is_gmf_without_channel_attention():
    stage = 1
    a = build_stage(small_fusion_config("hca_bevssm"), stage).eval()
    b = build_stage(small_fusion_config("gmf", use_channel_attention=False), stage).eval()
    assert {k: v.shape for k, v in a.state_dict().items()} == {k: v.shape for k, v in b.state_dict().items()}
    b.load_state_dict(a.state_dict())
    image, lidar, pyramid = stage_inputs(stage, 1)
    with torch.no_grad():
        for out_a, out_b in zip(a(image, lidar, pyramid), b(image, lidar, pyramid)):
            torch.testing.assert_close(out_a, out_b, rtol=0, atol=0)


def test_sa_with_camera_only_conv_and_unused_camera_output_raises():
    config = FusionConfig(variant="sa", self_attention=SelfAttentionFusionConfig(embed_dim=16))
    with pytest.raises(ValueError, match="embed_dim"):
        build_fusion_stage(config, 32, 32, 0, image_output_used=False)
    build_fusion_stage(config, 32, 32, 0, image_output_used=True)
