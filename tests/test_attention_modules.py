"""Tests of the attention family of GM-Fusion: channel attention, gated cross-attention, HCA and the
TransFuser self-attention baseline stage."""

from __future__ import annotations


import pytest
import torch
import torch.nn.functional as F

from navsim_gmf.model.fusion import hca as hca_module
from navsim_gmf.model.fusion.channel_attention import ChannelAttentionAlign, ChannelAttentionConfig
from navsim_gmf.model.fusion.cross_attention import (
    CrossAttentionConfig,
    GatedCrossAttention,
)
from navsim_gmf.ops.numerics import sine_position_2d
from navsim_gmf.model.fusion.hca import (
    HCAConfig,
    HierarchicalDeformableCrossAttention,
    bearing_reference_points,
)
from navsim_gmf.model.fusion.self_attention import SelfAttentionFusion, SelfAttentionFusionConfig
from navsim_gmf.ops.deformable import ms_deform_attn_ref

# TransFuser's four stages: channels, camera map (H, W), LiDAR map (H, W).
STAGE_CHANNELS = (64, 128, 256, 512)
IMAGE_SIZES = ((64, 256), (32, 128), (16, 64), (8, 32))
LIDAR_SIZES = ((64, 64), (32, 32), (16, 16), (8, 8))
# Reduced widths for the backward tests, at the real spatial sizes.
SMALL_CHANNELS = (16, 16, 32, 32)
STAGES = range(len(STAGE_CHANNELS))


def _randn(*shape, seed=0, dtype=torch.float32):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _stage_inputs(stage, channels=STAGE_CHANNELS, batch=1, seed=0):
    image = _randn(batch, channels[stage], *IMAGE_SIZES[stage], seed=seed)
    lidar = _randn(batch, channels[stage], *LIDAR_SIZES[stage], seed=seed + 1)
    pyramid = [_randn(batch, channels[k], *IMAGE_SIZES[k], seed=seed + 2 + k) for k in range(stage + 1)]
    return image, lidar, pyramid


def _backward_and_check_every_grad(module, outputs):
    """A random projection of the outputs (a plain sum is blind through LayerNorm) is backpropagated;
    every parameter must get a finite, non-zero gradient (DDP without find_unused_parameters)."""
    loss = sum((out * _randn(*out.shape, seed=99 + i)).sum() for i, out in enumerate(outputs))
    loss.backward()
    for name, parameter in module.named_parameters():
        assert parameter.grad is not None, f"{name} got no gradient"
        assert torch.isfinite(parameter.grad).all(), f"{name} has a non-finite gradient"
        assert parameter.grad.abs().sum() > 0, f"{name} has an all-zero gradient"


# ----------------------------------------------------------------------------- channel attention


@pytest.mark.parametrize("stage", STAGES)
def test_channel_attention_shapes_at_transfuser_scales(stage):
    image, lidar, _ = _stage_inputs(stage)
    module = ChannelAttentionAlign(ChannelAttentionConfig(), STAGE_CHANNELS[stage], STAGE_CHANNELS[stage])
    with torch.no_grad():
        image_out, lidar_out = module(image, lidar)
    assert image_out.shape == image.shape and lidar_out.shape == lidar.shape


@pytest.mark.parametrize(
    "form, expected", [("centred", lambda b: 2 * torch.sigmoid(b)), ("residual", lambda b: 1 + torch.sigmoid(b)),
                       ("plain", torch.sigmoid)]
)
def test_channel_attention_gate_forms_exact(form, expected):
    module = ChannelAttentionAlign(ChannelAttentionConfig(gate_form=form), 3, 2)
    bias = torch.tensor([0.0, 1.0, -2.0, 3.0, -0.5])
    with torch.no_grad():
        module.excite.weight.zero_()
        module.excite.bias.copy_(bias)
    image, lidar = _randn(1, 3, 4, 6), _randn(1, 2, 5, 5, seed=1)
    image_out, lidar_out = module(image, lidar)
    scale = expected(bias)
    torch.testing.assert_close(image_out, image * scale[:3, None, None])
    torch.testing.assert_close(lidar_out, lidar * scale[3:, None, None])


def test_channel_attention_centred_gate_is_identity_when_logits_vanish():
    module = ChannelAttentionAlign(ChannelAttentionConfig(gate_init_std=0.0), 8, 4)
    image, lidar = _randn(2, 8, 3, 5), _randn(2, 4, 6, 6, seed=1)
    image_out, lidar_out = module(image, lidar)
    torch.testing.assert_close(image_out, image, rtol=0.0, atol=0.0)
    torch.testing.assert_close(lidar_out, lidar, rtol=0.0, atol=0.0)


def test_channel_attention_gates_use_both_modalities():
    module = ChannelAttentionAlign(ChannelAttentionConfig(gate_init_std=0.5), 8, 8)
    image, lidar = _randn(1, 8, 4, 4), _randn(1, 8, 4, 4, seed=1)
    image_gate, _ = module.gates(image, lidar)
    image_gate_other_lidar, _ = module.gates(image, lidar + 3.0)
    assert not torch.allclose(image_gate, image_gate_other_lidar)
    assert image_gate.dtype == torch.float32


def test_channel_attention_gradients_and_autocast():
    image, lidar, _ = _stage_inputs(0, SMALL_CHANNELS)
    module = ChannelAttentionAlign(ChannelAttentionConfig(), SMALL_CHANNELS[0], SMALL_CHANNELS[0])
    _backward_and_check_every_grad(module, module(image, lidar))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        image_gate, _ = module.gates(image, lidar)
        outs = module(image, lidar)
    assert image_gate.dtype == torch.float32
    assert all(torch.isfinite(out.float()).all() for out in outs)


def test_channel_attention_errors():
    with pytest.raises(ValueError, match="reduction"):
        ChannelAttentionConfig(reduction=0)
    with pytest.raises(ValueError, match="gate_form"):
        ChannelAttentionConfig(gate_form="tanh")
    module = ChannelAttentionAlign(ChannelAttentionConfig(), 4, 4)
    with pytest.raises(ValueError, match="lidar"):
        module(_randn(1, 4, 2, 2), _randn(1, 5, 2, 2))
    with pytest.raises(ValueError, match="batch"):
        module(_randn(1, 4, 2, 2), _randn(2, 4, 2, 2))


# ----------------------------------------------------------------------------- cross-attention


@pytest.mark.parametrize("stage", STAGES)
def test_cross_attention_shapes_at_transfuser_scales(stage):
    image, lidar, _ = _stage_inputs(stage)
    channels = STAGE_CHANNELS[stage]
    module = GatedCrossAttention(CrossAttentionConfig(), channels, channels)
    with torch.no_grad():
        out = module(lidar, image)
    assert out.shape == lidar.shape


def test_cross_attention_weights_sum_to_one_and_paths_agree():
    module = GatedCrossAttention(CrossAttentionConfig(num_heads=4), 16, 8).double().eval()
    bev, image = _randn(1, 16, 6, 5, dtype=torch.float64), _randn(1, 8, 16, 64, seed=1, dtype=torch.float64)
    out, weights = module(bev, image, return_attention=True)
    assert weights.shape == (1, 4, 30, 8 * 32)
    torch.testing.assert_close(weights.sum(-1), torch.ones(1, 4, 30, dtype=torch.float64), rtol=0.0, atol=1e-12)
    torch.testing.assert_close(module(bev, image), out, rtol=0.0, atol=1e-12)


def test_cross_attention_keys_are_the_pooled_token_grid():
    module = GatedCrossAttention(CrossAttentionConfig(num_heads=2), 8, 4).double().eval()
    bev, image = _randn(1, 8, 4, 4, dtype=torch.float64), _randn(1, 4, 32, 128, seed=1, dtype=torch.float64)
    pooled = F.avg_pool2d(image, kernel_size=4)  # 8 x 32: exactly the token grid
    torch.testing.assert_close(module(bev, image), module(bev, pooled), rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("mode", ["residual", "convex"])
def test_cross_attention_gate_merge_exact(mode):
    module = GatedCrossAttention(CrossAttentionConfig(num_heads=2, gate_mode=mode), 8, 4).double().eval()
    with torch.no_grad():
        module.out_proj.weight.zero_()
        module.out_proj.bias.zero_()
    bev, image = _randn(1, 8, 3, 4, dtype=torch.float64), _randn(1, 4, 8, 32, seed=1, dtype=torch.float64)
    out = module(bev, image)
    if mode == "residual":
        expected = bev  # nothing attended: the identity path is untouched
    else:
        tokens = bev.flatten(2).transpose(1, 2)
        gate = torch.sigmoid(module.gate(torch.cat((tokens, torch.zeros_like(tokens)), dim=-1)))
        expected = ((1 - gate) * tokens).transpose(1, 2).reshape_as(bev)
    torch.testing.assert_close(out, expected, rtol=0.0, atol=1e-12)


def test_cross_attention_query_pos_and_batch_independence():
    module = GatedCrossAttention(CrossAttentionConfig(num_heads=2), 8, 4).eval()
    bev, image = _randn(2, 8, 4, 4), _randn(2, 4, 8, 32, seed=1)
    both = module(bev, image)
    torch.testing.assert_close(module(bev[:1], image[:1]), both[:1], rtol=1e-5, atol=1e-6)
    sine = sine_position_2d(4, 4, 8, bev.device).T.reshape(1, 8, 4, 4)
    torch.testing.assert_close(module(bev, image, query_pos=sine.expand(2, -1, -1, -1)), both)
    assert not torch.allclose(module(bev, image, query_pos=torch.zeros_like(bev)), both)


@pytest.mark.parametrize("stage", [0, 3])
def test_cross_attention_gradients_reach_every_parameter(stage):
    image, lidar, _ = _stage_inputs(stage, SMALL_CHANNELS)
    channels = SMALL_CHANNELS[stage]
    module = GatedCrossAttention(CrossAttentionConfig(), channels, channels)
    _backward_and_check_every_grad(module, [module(lidar, image)])


def test_cross_attention_autocast_and_errors():
    image, lidar, _ = _stage_inputs(1, SMALL_CHANNELS)
    module = GatedCrossAttention(CrossAttentionConfig(), SMALL_CHANNELS[1], SMALL_CHANNELS[1])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, weights = module(lidar, image, return_attention=True)
    assert torch.isfinite(out.float()).all()
    assert weights.dtype == torch.float32
    with pytest.raises(ValueError, match="gate_mode"):
        CrossAttentionConfig(gate_mode="sum")
    with pytest.raises(ValueError, match="divisible"):
        GatedCrossAttention(CrossAttentionConfig(num_heads=3), 16, 8)
    with pytest.raises(ValueError, match="image must be"):
        module(lidar, image[:, :3])


# ----------------------------------------------------------------------------- HCA


def test_bearing_prior_values():
    # Odd width: column 2 of 5 is centred on y = 0; rows 2, 3 of 4 lie ahead (x > 0).
    prior = bearing_reference_points(4, 5, half_fov_deg=90.0).view(4, 5, 2)
    torch.testing.assert_close(prior[2:, 2, 0], torch.full((2,), 0.5, dtype=torch.float64))
    assert (prior[..., 1] == 0.5).all()
    # Columns > 2 are on the ego's left (+y) and map to the left half of the stitched image.
    assert (prior[2:, 3:, 0] < 0.5).all() and (prior[2:, :2, 0] > 0.5).all()
    # 45 degrees left maps a quarter of the way in from the left edge; straight behind clamps to an edge.
    square = bearing_reference_points(2, 2, half_fov_deg=90.0, x_range_m=(-2.0, 2.0), y_range_m=(-2.0, 2.0))
    torch.testing.assert_close(square.view(2, 2, 2)[1, 1, 0], torch.tensor(0.25, dtype=torch.float64))
    torch.testing.assert_close(square.view(2, 2, 2)[1, 0, 0], torch.tensor(0.75, dtype=torch.float64))
    behind = bearing_reference_points(4, 5, half_fov_deg=60.0).view(4, 5, 2)
    assert behind[0, 3, 0] == 0.0 and behind[0, 1, 0] == 1.0


@pytest.mark.parametrize("stage", STAGES)
def test_hca_shapes_at_transfuser_scales(stage):
    _, lidar, pyramid = _stage_inputs(stage)
    channels = STAGE_CHANNELS[stage]
    module = HierarchicalDeformableCrossAttention(HCAConfig(), channels, STAGE_CHANNELS[: stage + 1])
    with torch.no_grad():
        out, locations, weights = module(lidar, pyramid, return_sampling=True)
    assert out.shape == lidar.shape
    queries = LIDAR_SIZES[stage][0] * LIDAR_SIZES[stage][1]
    assert locations.shape == (1, queries, 8, stage + 1, 4, 2)
    assert weights.shape == (1, queries, 8, stage + 1, 4)


def test_hca_initial_reference_is_the_bearing_prior_and_weights_uniform():
    config = HCAConfig(num_heads=2, num_points=3, num_levels=2)
    module = HierarchicalDeformableCrossAttention(config, 8, (4, 6)).eval()
    with torch.no_grad():
        module.sampling_offsets.bias.zero_()
    query = _randn(1, 8, 4, 5)
    levels = [_randn(1, 4, 8, 16, seed=1), _randn(1, 6, 4, 8, seed=2)]
    _, locations, weights = module(query, levels, return_sampling=True)
    prior = bearing_reference_points(4, 5, config.half_fov_deg).clamp(1e-3, 1 - 1e-3).float()
    torch.testing.assert_close(locations, prior.view(1, 20, 1, 1, 1, 2).expand_as(locations))
    torch.testing.assert_close(weights.sum(dim=(-2, -1)), torch.ones(1, 20, 2))
    torch.testing.assert_close(weights, torch.full_like(weights, 1.0 / 6.0))


def test_hca_weights_sum_to_one_after_training_like_perturbation():
    module = HierarchicalDeformableCrossAttention(HCAConfig(num_heads=2), 8, (4, 4, 4))
    with torch.no_grad():
        module.attention_logits.weight.normal_()
    _, _, weights = module(_randn(2, 8, 3, 3), [_randn(2, 4, 6, 6, seed=k) for k in range(3)],
                           return_sampling=True)
    assert weights.dtype == torch.float32
    torch.testing.assert_close(weights.sum(dim=(-2, -1)), torch.ones(2, 9, 2))
    assert weights.std() > 0


def test_hca_straight_ahead_cell_looks_at_the_image_centre():
    config = HCAConfig(num_heads=1, num_points=1, num_levels=1, dropout=0.0)
    module = HierarchicalDeformableCrossAttention(config, 8, (4,)).double().eval()
    with torch.no_grad():
        module.sampling_offsets.bias.zero_()
    query = _randn(1, 8, 4, 5, dtype=torch.float64)
    image = _randn(1, 4, 4, 16, seed=1, dtype=torch.float64)
    base = module(query, [image])
    # u = 0.5 on a 16-wide map is between columns 7 and 8; v = 0.5 between rows 1 and 2.
    far_left = image.clone()
    far_left[..., 0] += 5.0
    centre = image.clone()
    centre[..., 7] += 5.0
    ahead = (slice(None), slice(None), slice(2, 4), 2)
    torch.testing.assert_close(module(query, [far_left])[ahead], base[ahead], rtol=0.0, atol=1e-12)
    assert (module(query, [centre])[ahead] - base[ahead]).abs().max() > 1e-3


def test_hca_uses_only_the_last_levels():
    module = HierarchicalDeformableCrossAttention(HCAConfig(num_heads=2, num_levels=2), 8, (4, 6, 8)).eval()
    assert len(module.value_proj) == 2 and module.level_embed.shape == (2, 8)
    query = _randn(1, 8, 3, 3)
    levels = [_randn(1, 4, 16, 32, seed=1), _randn(1, 6, 8, 16, seed=2), _randn(1, 8, 4, 8, seed=3)]
    base = module(query, levels)
    torch.testing.assert_close(module(query, [levels[0] + 7.0, levels[1], levels[2]]), base, rtol=0.0, atol=0.0)
    assert not torch.allclose(module(query, [levels[0], levels[1] + 7.0, levels[2]]), base)


def test_hca_matches_reference_sampler_float64(monkeypatch):
    config = HCAConfig(num_heads=2, value_projection="before")
    module = HierarchicalDeformableCrossAttention(config, 8, (4, 6)).double().eval()
    with torch.no_grad():
        module.sampling_offsets.weight.normal_(std=0.3)
    query = _randn(1, 8, 4, 4, dtype=torch.float64)
    levels = [_randn(1, 4, 8, 32, seed=1, dtype=torch.float64), _randn(1, 6, 4, 16, seed=2, dtype=torch.float64)]
    fast = module(query, levels)
    monkeypatch.setattr(hca_module, "ms_deform_attn", ms_deform_attn_ref)
    torch.testing.assert_close(module(query, levels), fast, rtol=0.0, atol=1e-10)


@pytest.mark.parametrize("mode", ["after", "auto"])
def test_hca_value_projection_orders_agree_float64(mode):
    levels = [_randn(2, 4, 8, 32, seed=1, dtype=torch.float64), _randn(2, 32, 4, 16, seed=2, dtype=torch.float64)]
    query = _randn(2, 8, 3, 3, dtype=torch.float64)
    outputs = {}
    for order in ("before", mode):
        torch.manual_seed(0)
        module = HierarchicalDeformableCrossAttention(HCAConfig(num_heads=2, value_projection=order), 8, (4, 32))
        module = module.double().eval()
        with torch.no_grad():
            # Large offsets push many points across and beyond the borders, where the projected
            # map's bias meets the zero padding.
            module.sampling_offsets.weight.normal_(std=3.0)
            module.attention_logits.weight.normal_()
            for proj in module.value_proj:
                proj.bias.normal_()
        out, locations, _ = module(query, levels, return_sampling=True)
        outputs[order] = out
    assert ((locations < 0) | (locations > 1)).any()
    if mode == "auto":
        # 9 queries x 4 points x 2 heads: level 0 stores 4 x 72 (after) < 8 x (256 + 36) / 2 (before);
        # level 1 stores 32 x 72 (after) > 8 x (64 + 36) (before).
        assert [module._project_after_sampling(9, level) for level in levels] == [True, False]
    torch.testing.assert_close(outputs[mode], outputs["before"], rtol=0.0, atol=1e-10)


def test_hca_learned_prior_and_query_pos():
    module = HierarchicalDeformableCrossAttention(HCAConfig(num_heads=2, reference_prior="learned"), 8, (4,)).eval()
    assert (module.prior_logits(3, 3, torch.device("cpu")) == 0).all()
    query, levels = _randn(1, 8, 3, 3), [_randn(1, 4, 8, 32, seed=1)]
    out, locations, _ = module(query, levels, return_sampling=True)
    assert torch.isfinite(out).all()
    assert not torch.allclose(module(query, levels, query_pos=_randn(1, 8, 3, 3, seed=5)), out)


@pytest.mark.parametrize("stage, order", [(0, "auto"), (3, "auto"), (3, "before")])
def test_hca_gradients_reach_every_parameter(stage, order):
    _, lidar, pyramid = _stage_inputs(stage, SMALL_CHANNELS)
    channels = SMALL_CHANNELS[stage]
    config = HCAConfig(value_projection=order)
    module = HierarchicalDeformableCrossAttention(config, channels, SMALL_CHANNELS[: stage + 1])
    _backward_and_check_every_grad(module, [module(lidar, pyramid)])


def test_hca_autocast_batch_one_and_errors():
    _, lidar, pyramid = _stage_inputs(2, SMALL_CHANNELS)
    module = HierarchicalDeformableCrossAttention(HCAConfig(), SMALL_CHANNELS[2], SMALL_CHANNELS[:3])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, _, weights = module(lidar, pyramid, return_sampling=True)
    assert torch.isfinite(out.float()).all() and weights.dtype == torch.float32
    with pytest.raises(ValueError, match="reference_prior"):
        HCAConfig(reference_prior="calibrated")
    with pytest.raises(ValueError, match="embed_dim"):
        HCAConfig(num_heads=8, embed_dim=12)
    with pytest.raises(ValueError, match="value_projection"):
        HCAConfig(value_projection="never")
    with pytest.raises(ValueError, match="bev_x_range_m"):
        HCAConfig(bev_x_range_m=(32.0, -32.0))
    with pytest.raises(ValueError, match="image levels"):
        module(lidar, pyramid[:2])
    with pytest.raises(ValueError, match="image level 1"):
        module(lidar, [pyramid[0], pyramid[2], pyramid[2]])


# ----------------------------------------------------------------------------- self-attention (sa)


@pytest.mark.parametrize("stage", STAGES)
def test_self_attention_shapes_at_transfuser_scales(stage):
    image, lidar, pyramid = _stage_inputs(stage)
    channels = STAGE_CHANNELS[stage]
    module = SelfAttentionFusion(SelfAttentionFusionConfig(), channels, channels)
    assert module.position.shape == (1, 8 * 32 + 8 * 8, channels)
    with torch.no_grad():
        image_out, lidar_out = module(image, lidar, pyramid)
    assert image_out.shape == image.shape and lidar_out.shape == lidar.shape


def test_self_attention_weights_sum_to_one_and_paths_agree():
    module = SelfAttentionFusion(SelfAttentionFusionConfig(), 8, 12).double().eval()
    image, lidar = _randn(1, 8, 16, 64, dtype=torch.float64), _randn(1, 12, 16, 16, seed=1, dtype=torch.float64)
    image_out, lidar_out, weights = module(image, lidar, [image], return_attention=True)
    assert len(weights) == 2 and weights[0].shape == (1, 4, 320, 320)
    for layer_weights in weights:
        torch.testing.assert_close(layer_weights.sum(-1), torch.ones(1, 4, 320, dtype=torch.float64))
    sdpa_image, sdpa_lidar = module(image, lidar, [image])
    torch.testing.assert_close(sdpa_image, image_out, rtol=0.0, atol=1e-12)
    torch.testing.assert_close(sdpa_lidar, lidar_out, rtol=0.0, atol=1e-12)


def test_self_attention_is_residual_and_mixes_modalities():
    module = SelfAttentionFusion(SelfAttentionFusionConfig(), 8, 4).double().eval()
    assert isinstance(module.image_in, torch.nn.Identity)  # TransFuser width = camera width
    image, lidar = _randn(1, 8, 16, 64, dtype=torch.float64), _randn(1, 4, 16, 16, seed=1, dtype=torch.float64)
    image_out, lidar_out = module(image, lidar)
    # The LiDAR input reaches the camera branch through attention.
    assert not torch.allclose(module(image, lidar + 1.0)[0], image_out)
    with torch.no_grad():
        module.final_norm.weight.zero_()
        module.final_norm.bias.zero_()
        module.lidar_out.bias.zero_()
    zero_image, zero_lidar = module(image, lidar)
    torch.testing.assert_close(zero_image, image, rtol=0.0, atol=0.0)
    torch.testing.assert_close(zero_lidar, lidar, rtol=0.0, atol=0.0)


@pytest.mark.parametrize("stage", [0, 3])
def test_self_attention_gradients_reach_every_parameter(stage):
    image, lidar, pyramid = _stage_inputs(stage, SMALL_CHANNELS)
    channels = SMALL_CHANNELS[stage]
    module = SelfAttentionFusion(SelfAttentionFusionConfig(), channels, channels // 2 if stage else channels)
    lidar = lidar[:, : module.lidar_channels]
    _backward_and_check_every_grad(module, list(module(image, lidar, pyramid)))


def test_self_attention_autocast_and_errors():
    image, lidar, pyramid = _stage_inputs(3, SMALL_CHANNELS)
    module = SelfAttentionFusion(SelfAttentionFusionConfig(), SMALL_CHANNELS[3], SMALL_CHANNELS[3])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        outs = module(image, lidar, pyramid)
    assert all(torch.isfinite(out.float()).all() for out in outs)
    with pytest.raises(ValueError, match="mlp_activation"):
        SelfAttentionFusionConfig(mlp_activation="swish")
    with pytest.raises(ValueError, match="num_layers"):
        SelfAttentionFusionConfig(num_layers=0)
    with pytest.raises(ValueError, match="divisible"):
        SelfAttentionFusion(SelfAttentionFusionConfig(num_heads=3), 8, 8)
    with pytest.raises(ValueError, match="lidar must be"):
        module(image, lidar[:, :3])
