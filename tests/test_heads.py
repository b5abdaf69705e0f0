"""Tests of navsim_gmf.model.heads."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from navsim_gmf.model.heads import (
    AgentHead,
    AgentHeadConfig,
    BEVSemanticHead,
    BEVSemanticHeadConfig,
    Float32MultiheadAttention,
    PerceptionNeck,
    PerceptionNeckConfig,
    TransformerDecoderLayer,
)

D = 32


def _copy_mha(ours: Float32MultiheadAttention, ref: nn.MultiheadAttention) -> None:
    q, k, v = ref.in_proj_weight.chunk(3)
    qb, kb, vb = ref.in_proj_bias.chunk(3)
    with torch.no_grad():
        for proj, w, b in ((ours.q_proj, q, qb), (ours.k_proj, k, kb), (ours.v_proj, v, vb)):
            proj.weight.copy_(w)
            proj.bias.copy_(b)
        ours.out_proj.weight.copy_(ref.out_proj.weight)
        ours.out_proj.bias.copy_(ref.out_proj.bias)


def test_attention_matches_torch_float64():
    torch.manual_seed(0)
    ref = nn.MultiheadAttention(D, 4, batch_first=True).double()
    ours = Float32MultiheadAttention(D, 4).double()
    _copy_mha(ours, ref)
    q, kv = torch.randn(2, 5, D, dtype=torch.float64), torch.randn(2, 7, D, dtype=torch.float64)
    mask = torch.zeros(2, 7, dtype=torch.bool)
    mask[1, 3:] = True
    expected = ref(q, kv, kv, key_padding_mask=mask, need_weights=False)[0]
    torch.testing.assert_close(ours(q, kv, kv, key_padding_mask=mask), expected, rtol=1e-10, atol=1e-10)


def test_decoder_layer_matches_torch_float64():
    torch.manual_seed(1)
    ref = nn.TransformerDecoderLayer(D, 4, 64, dropout=0.0, batch_first=True).double().eval()
    ours = TransformerDecoderLayer(D, 4, 64, dropout=0.0).double().eval()
    _copy_mha(ours.self_attn, ref.self_attn)
    _copy_mha(ours.cross_attn, ref.multihead_attn)
    with torch.no_grad():
        for name in ("linear1", "linear2", "norm1", "norm2", "norm3"):
            getattr(ours, name).weight.copy_(getattr(ref, name).weight)
            getattr(ours, name).bias.copy_(getattr(ref, name).bias)
    x, memory = torch.randn(2, 6, D, dtype=torch.float64), torch.randn(2, 9, D, dtype=torch.float64)
    torch.testing.assert_close(ours(x, memory), ref(x, memory), rtol=1e-10, atol=1e-10)


def test_neck_shapes_and_errors():
    config = PerceptionNeckConfig(d_model=D, num_heads=4, d_ffn=64, num_layers=2, num_agents=5, dropout=0.0)
    neck = PerceptionNeck(config)
    bev = torch.randn(2, 512, 8, 8)
    ego, agents, tokens = neck(bev, torch.randn(2, 8))
    assert ego.shape == (2, 1, D) and agents.shape == (2, 5, D) and tokens.shape == (2, D, 8, 8)
    # The token map is the downscaled BEV map plus the positional embedding, cell by cell (row-major).
    expected = neck.bev_downscale(bev) + neck.keyval_embedding[:-1].T.reshape(1, D, 8, 8)
    torch.testing.assert_close(tokens, expected)
    # The status token is attended to: changing status changes the queries.
    ego2 = neck(torch.zeros(2, 512, 8, 8), torch.ones(2, 8)).ego_query
    ego3 = neck(torch.zeros(2, 512, 8, 8), -torch.ones(2, 8)).ego_query
    assert not torch.allclose(ego2, ego3)
    with pytest.raises(ValueError, match="bev_feature"):
        neck(torch.randn(2, 512, 4, 4), torch.randn(2, 8))
    with pytest.raises(ValueError, match="status"):
        neck(torch.randn(2, 512, 8, 8), torch.randn(2, 7))
    with pytest.raises(ValueError, match="num_heads"):
        PerceptionNeckConfig(d_model=30, num_heads=4)


def test_neck_bf16_autocast_finite():
    neck = PerceptionNeck(PerceptionNeckConfig(d_model=D, num_heads=4, d_ffn=64, num_layers=1, num_agents=3))
    with torch.autocast("cpu", torch.bfloat16):
        ego, agents, _ = neck(torch.randn(1, 512, 8, 8), torch.randn(1, 8))
    assert torch.isfinite(ego.float()).all() and torch.isfinite(agents.float()).all()


def test_inits_follow_torch_and_transfuser():
    """nn.Embedding's N(0, 1) embeddings, copies of one decoder layer (nn.TransformerDecoder), and
    nn.MultiheadAttention's Xavier bound on the stacked input projection."""
    torch.manual_seed(0)
    neck = PerceptionNeck(PerceptionNeckConfig())
    assert neck.keyval_embedding.std().item() == pytest.approx(1.0, abs=0.05)
    for (name, a), b in zip(neck.layers[0].state_dict().items(), neck.layers[2].state_dict().values()):
        assert torch.equal(a, b), name
    attention = neck.layers[0].self_attn
    bound = math.sqrt(6.0 / (256 + 3 * 256))
    assert attention.q_proj.weight.abs().max() <= bound and attention.q_proj.weight.abs().max() > 0.95 * bound
    assert attention.q_proj.bias.abs().max() == 0 and attention.out_proj.bias.abs().max() == 0


def test_agent_head_ranges():
    head = AgentHead(AgentHeadConfig(d_model=D, d_ffn=64))
    out = head(torch.randn(2, 5, D) * 100)
    assert out["agent_states"].shape == (2, 5, 5) and out["agent_labels"].shape == (2, 5)
    assert out["agent_states"][..., :2].abs().max() <= 32.0
    assert out["agent_states"][..., 2].abs().max() <= math.pi
    assert out["agent_states"][..., :2].abs().max() > 1.0  # saturates towards the range, not stuck near 0


def _identity_head(mode: str) -> BEVSemanticHead:
    """A head whose convs pass channel 0 through unchanged (positive inputs)."""
    head = BEVSemanticHead(BEVSemanticHeadConfig(in_channels=7, mode=mode))
    with torch.no_grad():
        head.conv.weight.zero_()
        head.conv.bias.zero_()
        head.classifier.weight.zero_()
        head.classifier.bias.zero_()
        for c in range(7):
            head.conv.weight[c, c, 1, 1] = 1.0
            head.classifier.weight[c, c, 0, 0] = 1.0
    return head


def _map_cell(x_m: float, y_m: float) -> "tuple[int, int]":
    # 64 x 64 map, 1 m cells, rows = x from -32, columns = y from -32.
    return int(math.floor(x_m + 32)), int(math.floor(y_m + 32))


def _target_pixel(x_m: float, y_m: float) -> "tuple[int, int]":
    # NAVSIM's target: row r -> x = 0.25 r, column c -> y = 0.25 c - 32.
    return int(math.floor(x_m / 0.25)), int(math.floor((y_m + 32) / 0.25))


def test_bev_head_front_crop_is_spatially_aligned():
    features = torch.zeros(1, 7, 64, 64)
    row, col = _map_cell(10.0, -5.0)
    features[0, 0, row, col] = 1.0
    out = _identity_head("front_crop")(features)["bev_semantic_map"]
    assert out.shape == (1, 7, 128, 256)
    r, c = _target_pixel(10.0, -5.0)
    peak = divmod(int(out[0, 0].argmax()), 256)
    # The spike's map cell covers x in [10, 11), y in [-5, -4): target pixels r..r+3, c..c+3.
    assert r <= peak[0] < r + 4 and c <= peak[1] < c + 4
    block = out[0, 0, r : r + 4, c : c + 4]
    outside = out[0, 0].clone()
    outside[r : r + 4, c : c + 4] = 0
    assert block.min() > outside.max()
    assert out[0, 0, r, c] > 0.3


def test_bev_head_transfuser_mode_is_misaligned():
    features = torch.zeros(1, 7, 64, 64)
    row, col = _map_cell(10.0, -5.0)
    features[0, 0, row, col] = 1.0
    out = _identity_head("transfuser")(features)["bev_semantic_map"]
    assert out.shape == (1, 7, 128, 256)
    r, c = _target_pixel(10.0, -5.0)
    peak = divmod(int(out[0, 0].argmax()), 256)
    assert not (r <= peak[0] < r + 4)  # the original head moves the feature (here to about x = 21 m)
    assert out[0, 0, r, c] == 0.0


def test_bev_head_errors():
    assert BEVSemanticHeadConfig().mode == "transfuser"  # TransFuser's / DiffusionDrive's head by default
    with pytest.raises(ValueError, match="front_crop"):
        BEVSemanticHeadConfig(output_height=256, output_width=256, map_range_m=32.0, target_pixel_size_m=0.25,
                              mode="front_crop")
    BEVSemanticHeadConfig(output_height=256, mode="transfuser")  # the original accepts any size
    with pytest.raises(ValueError, match="mode"):
        BEVSemanticHeadConfig(mode="centre")
    head = BEVSemanticHead(BEVSemanticHeadConfig())
    with pytest.raises(ValueError, match="bev_feature_upscale"):
        head(torch.zeros(1, 32, 64, 64))
