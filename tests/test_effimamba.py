"""EfficientVMamba baseline block: shapes, gradients, atrous scan against a per-lattice reference."""

from __future__ import annotations

import pytest
import torch

import navsim_gmf.model.fusion.aware_ssm as aware_ssm_module
from navsim_gmf.model.fusion.aware_ssm import PATTERN_RASTER, AwareSSMConfig, aware_ssm_ref
from navsim_gmf.model.fusion.effimamba import EffiMambaConfig, EfficientMambaBlock
from navsim_gmf.model.fusion.scan_orders import atrous_orders, grid_to_sequence
from navsim_gmf.ops.scan import diagonal_scan_ref

STAGES = [(64, 64), (128, 32), (256, 16), (512, 8)]


@pytest.mark.parametrize("channels,side", STAGES)
def test_stage_shapes_and_every_parameter_gets_a_gradient(channels, side, assert_all_grads):
    torch.manual_seed(0)
    block = EfficientMambaBlock(EffiMambaConfig(), channels)
    x = torch.randn(1, channels, side, side)
    out = block(x)
    assert out.shape == x.shape and torch.isfinite(out).all()
    out.square().mean().backward()
    assert_all_grads(block)


def test_plain_ssm_has_no_direction_no_decay():
    block = EfficientMambaBlock(EffiMambaConfig(), 8)
    names = {name for name, _ in block.named_parameters()}
    assert "ssm.transition" in names
    assert not any("direction" in n or "decay" in n or "transition_forward" in n for n in names)


def _atrous_reference(block, n):
    """Per sub-lattice: gather, reference SSM, write each output back into its own cells."""
    batch, channels, height, width = n.shape
    out = torch.zeros_like(n)
    for order in atrous_orders(height, width, block.config.scan_line_axis, block.config.cross_directions):
        seq = grid_to_sequence(n, order)
        scanned = aware_ssm_ref(block.ssm, seq[None], None, (PATTERN_RASTER,))[0]
        for t, cell in enumerate(order.tolist()):
            out[:, :, cell // width, cell % width] = scanned[:, t]
    return out


@pytest.mark.parametrize("cross_directions", [True, False])
def test_atrous_scan_matches_per_lattice_reference_in_float64(cross_directions):
    torch.manual_seed(1)
    block = EfficientMambaBlock(EffiMambaConfig(cross_directions=cross_directions), 6).double()
    n = torch.randn(2, 6, 6, 8, dtype=torch.float64)
    torch.testing.assert_close(block.atrous_scan(n), _atrous_reference(block, n), rtol=1e-12, atol=1e-12)


def test_four_sub_lattices_in_one_scan_call(monkeypatch):
    calls = []

    def spy(a, u):
        calls.append(tuple(a.shape))
        return diagonal_scan_ref(a, u)

    monkeypatch.setattr(aware_ssm_module, "diagonal_scan", spy)
    block = EfficientMambaBlock(EffiMambaConfig(), 8)
    block(torch.randn(3, 8, 8, 6))
    assert calls == [(4 * 3, 8 * 6 // 4, 8)]


def test_scan_stays_on_its_sub_lattice_and_reaches_across_it():
    torch.manual_seed(2)
    block = EfficientMambaBlock(EffiMambaConfig(), 4).double()
    side = 8
    n = torch.randn(1, 4, side, side, dtype=torch.float64)
    order = atrous_orders(side, side)[0]
    first, last = order[0].item(), order[-1].item()
    perturbed = n.clone()
    perturbed[0, :, first // side, first % side] += 2.0
    delta = (block.atrous_scan(perturbed) - block.atrous_scan(n)).abs().amax(dim=1)[0]
    on_lattice = torch.zeros(side, side, dtype=torch.bool)
    on_lattice[0::2, 0::2] = True
    assert delta[~on_lattice].abs().max() == 0
    assert delta[last // side, last % side] > 0


def test_odd_sizes_bf16_and_batch_one(assert_all_grads):
    torch.manual_seed(3)
    block = EfficientMambaBlock(EffiMambaConfig(), 16)
    x = torch.randn(2, 16, 7, 9)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = block(x)
    assert out.shape == x.shape and torch.isfinite(out.float()).all()
    out.float().sum().backward()
    assert_all_grads(block)
    block.eval()
    with torch.no_grad():
        assert block(x[:1]).shape == (1, 16, 7, 9)


def test_bad_config_and_input_raise():
    with pytest.raises(ValueError, match="direction_aware"):
        EffiMambaConfig(ssm=AwareSSMConfig(distance_decay=False))
    with pytest.raises(ValueError, match="distance_decay"):
        EffiMambaConfig(ssm=AwareSSMConfig(direction_aware=False))
    with pytest.raises(ValueError, match="se_reduction"):
        EffiMambaConfig(se_reduction=0)
    with pytest.raises(ValueError, match="expected"):
        EfficientMambaBlock(EffiMambaConfig(), 8)(torch.randn(1, 4, 8, 8))
