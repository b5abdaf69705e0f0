"""AwareSSM: agreement with its reference, decay, direction init, one scan call, precision."""

from __future__ import annotations

import copy
import math

import pytest
import torch

import navsim_gmf.model.fusion.aware_ssm as aware_ssm_module
from navsim_gmf.model.fusion.aware_ssm import (
    PATTERN_RASTER,
    PATTERN_ZIGZAG,
    AwareSSM,
    AwareSSMConfig,
    aware_ssm_ref,
)
from navsim_gmf.ops.scan import diagonal_scan_ref


def _inputs(patterns=2, batch=2, length=19, channels=6, dtype=torch.float64, seed=0):
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn(patterns, batch, length, channels, generator=generator, dtype=dtype)
    distance = torch.rand(patterns, length, generator=generator, dtype=dtype)
    return x, distance


@pytest.mark.parametrize(
    "config",
    [
        AwareSSMConfig(),
        AwareSSMConfig(expansion=2, direction_aware=False, distance_decay=False, output_norm=False),
        AwareSSMConfig(delta_init_gain=1.0),
    ],
)
def test_fast_path_matches_reference_in_float64(config):
    torch.manual_seed(1)
    module = AwareSSM(config, 6).double()
    x, distance = _inputs()
    x.requires_grad_(True)
    fast = module.forward_patterns(x, distance, (PATTERN_RASTER, PATTERN_ZIGZAG))
    ref = aware_ssm_ref(module, x, distance, (PATTERN_RASTER, PATTERN_ZIGZAG))
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-12)
    grads_fast = torch.autograd.grad(fast.square().sum(), [x, *module.parameters()])
    grads_ref = torch.autograd.grad(ref.square().sum(), [x, *module.parameters()])
    for g_fast, g_ref in zip(grads_fast, grads_ref):
        torch.testing.assert_close(g_fast, g_ref, rtol=1e-10, atol=1e-10)



@pytest.mark.parametrize(
    "config",
    [AwareSSMConfig(), AwareSSMConfig(expansion=2, direction_aware=False, distance_decay=False, output_norm=False)],
)
def test_cell_path_equals_the_reference_on_the_gathered_sequences(config):
    # forward_cells projects each cell once and gathers Delta and the drive into every order.
    torch.manual_seed(3)
    module = AwareSSM(config, 6).double()
    generator = torch.Generator().manual_seed(4)
    batch, num_cells = 2, 15
    cells = torch.randn(batch, num_cells, 6, generator=generator, dtype=torch.float64, requires_grad=True)
    distance = torch.rand(num_cells, generator=generator, dtype=torch.float64)
    # Two permutations, and a partial order that visits some cells twice.
    orders = torch.stack([
        torch.randperm(num_cells, generator=generator),
        torch.randperm(num_cells, generator=generator),
        torch.randint(0, num_cells, (num_cells,), generator=generator),
    ])
    patterns = (PATTERN_RASTER, PATTERN_ZIGZAG, PATTERN_RASTER)
    decay = distance if config.distance_decay else None
    fast = module.forward_cells(cells, orders, decay, patterns)
    sequences = cells[:, orders].transpose(0, 1)  # (P, B, L, C)
    ref = aware_ssm_ref(module, sequences, distance[orders] if config.distance_decay else None, patterns)
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-12)
    grads_fast = torch.autograd.grad(fast.square().sum(), [cells, *module.parameters()])
    grads_ref = torch.autograd.grad(ref.square().sum(), [cells, *module.parameters()])
    for g_fast, g_ref in zip(grads_fast, grads_ref):
        torch.testing.assert_close(g_fast, g_ref, rtol=1e-10, atol=1e-10)


def test_cell_path_rejects_bad_shapes():
    module = AwareSSM(AwareSSMConfig(), 6)
    cells, distance, orders = torch.randn(1, 8, 6), torch.rand(8), torch.arange(8)[None]
    with pytest.raises(ValueError, match="cells of shape"):
        module.forward_cells(cells[..., :5], orders, distance, (0,))
    with pytest.raises(ValueError, match="orders must be"):
        module.forward_cells(cells, orders, distance, (0, 1))
    with pytest.raises(ValueError, match="distance"):
        module.forward_cells(cells, orders, distance[:5], (0,))
    with pytest.raises(ValueError, match="outside the 8 cells"):
        module.forward_cells(cells, orders + 1, distance, (0,))
    with pytest.raises(ValueError, match="pattern indices"):
        module.forward_cells(cells, orders, distance, (7,))

def test_single_pattern_forward_equals_its_slot_of_the_stack():
    torch.manual_seed(2)
    module = AwareSSM(AwareSSMConfig(), 6).double()
    x, distance = _inputs()
    stacked = module.forward_patterns(x, distance, (PATTERN_RASTER, PATTERN_ZIGZAG))
    torch.testing.assert_close(module(x[1], distance[1], PATTERN_ZIGZAG), stacked[1], rtol=1e-13, atol=1e-13)
    # The two patterns really are treated differently (different A).
    same_input = module.forward_patterns(x[:1].expand(2, -1, -1, -1), distance[:1].expand(2, -1), (0, 1))
    assert not torch.allclose(same_input[0], same_input[1])


def test_reference_recurrence_by_hand():
    # One channel, d_state 1, identity-like projections: check h_t = a_t h_{t-1} + B_t C_t literally.
    module = AwareSSM(AwareSSMConfig(distance_decay=False, output_norm=False), 1).double()
    with torch.no_grad():
        module.in_proj.weight.copy_(torch.tensor([[0.5], [2.0], [1.0]]))
        module.in_proj.bias.copy_(torch.tensor([0.0, 0.0, 1.0]))
        module.out_proj.weight.fill_(1.0)
        module.out_proj.bias.zero_()
    x = torch.tensor([[[1.0], [-2.0], [0.5]]], dtype=torch.float64)
    A = module.transition_bias((PATTERN_RASTER,), torch.float64)[0, 0]
    h, expected = 0.0, []
    for value in x[0, :, 0].tolist():
        a = 1 / (1 + math.exp(-(A.item() + 0.5 * value)))
        h = a * h + (2.0 * value) * (value + 1.0)
        expected.append(h)
    out = module(x, None, PATTERN_RASTER)
    torch.testing.assert_close(out[0, :, 0], torch.tensor(expected, dtype=torch.float64), rtol=1e-12, atol=1e-12)


def test_decay_is_one_at_zero_and_strictly_decreasing():
    module = AwareSSM(AwareSSMConfig(decay_init=0.7), 4)
    assert module.decay_rate().item() == pytest.approx(0.7, rel=1e-6)
    distance = torch.linspace(0.0, 1.0, 11)
    decay = module.decay_factor(distance)
    assert decay[0].item() == 1.0
    assert bool((decay[1:] < decay[:-1]).all())
    assert decay[-1].item() == pytest.approx(math.exp(-0.7), rel=1e-6)
    # lambda stays positive wherever rho goes.
    with torch.no_grad():
        module.decay_rho.fill_(-30.0)
    assert module.decay_rate().item() > 0


def test_zero_distance_is_the_same_as_no_decay():
    torch.manual_seed(3)
    with_decay = AwareSSM(AwareSSMConfig(), 6).double()
    without = AwareSSM(AwareSSMConfig(distance_decay=False), 6).double()
    without.load_state_dict({k: v for k, v in with_decay.state_dict().items() if k != "decay_rho"})
    x, _ = _inputs()
    zeros = torch.zeros(2, x.shape[2], dtype=torch.float64)
    torch.testing.assert_close(with_decay.forward_patterns(x, zeros, (0, 1)), without.forward_patterns(x, None, (0, 1)))
    ones = torch.ones_like(zeros)
    assert not torch.allclose(with_decay.forward_patterns(x, ones, (0, 1)), without.forward_patterns(x, None, (0, 1)))


def test_direction_init_forward_over_lateral_over_backward():
    config = AwareSSMConfig()
    module = AwareSSM(config, 8)
    for row in module.direction_weights.detach():
        assert row[0] > row[1] > row[2]
    raster, zigzag = module.direction_weights.detach()
    assert torch.equal(raster, torch.tensor(config.raster_weights_init))
    assert torch.equal(zigzag, torch.tensor(config.zigzag_weights_init))
    assert (raster[0] - raster[2]) > (zigzag[0] - zigzag[2])  # zigzag is the more balanced
    assert bool((module.transition_forward > module.transition_lateral).all())
    assert bool((module.transition_lateral > module.transition_backward).all())
    bias = module.transition_bias((PATTERN_RASTER, PATTERN_ZIGZAG))
    assert bool((bias[0] > bias[1]).all())  # raster keeps a longer memory than zigzag


def test_memory_lengths_at_init():
    config = AwareSSMConfig(init_memory_min=2.0, init_memory_max=64.0, direction_aware=False)
    module = AwareSSM(config, 5)
    memory = 1.0 / (1.0 - torch.sigmoid(module.transition.double()))
    assert memory[0].item() == pytest.approx(2.0, rel=1e-5)
    assert memory[-1].item() == pytest.approx(64.0, rel=1e-4)
    assert bool((memory[1:] > memory[:-1]).all())


def test_output_is_causal_along_the_sequence():
    torch.manual_seed(4)
    module = AwareSSM(AwareSSMConfig(), 6).double()
    x, distance = _inputs(patterns=1)
    perturbed = x.clone()
    perturbed[:, :, 10] += 1.0
    out, out_perturbed = module.forward_patterns(x, distance, (0,)), module.forward_patterns(perturbed, distance, (0,))
    assert torch.equal(out[:, :, :10], out_perturbed[:, :, :10])
    assert bool(((out[:, :, -1] - out_perturbed[:, :, -1]).abs() > 1e-9).all())


def test_one_scan_call_in_float32_under_autocast(monkeypatch):
    calls = []

    def spy(a, u):
        calls.append((tuple(a.shape), a.dtype, u.dtype))
        return diagonal_scan_ref(a, u)

    monkeypatch.setattr(aware_ssm_module, "diagonal_scan", spy)
    module = AwareSSM(AwareSSMConfig(), 8)
    x, distance = _inputs(batch=3, channels=8, dtype=torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = module.forward_patterns(x, distance, (PATTERN_RASTER, PATTERN_ZIGZAG))
    assert calls == [((6, x.shape[2], 8), torch.float32, torch.float32)]
    assert torch.isfinite(out).all()
    out.float().sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in module.parameters())


def test_every_parameter_gets_a_gradient():
    for config in (AwareSSMConfig(), AwareSSMConfig(direction_aware=False, distance_decay=False)):
        module = AwareSSM(config, 4)
        x, distance = _inputs(channels=4, dtype=torch.float32)
        module.forward_patterns(x, distance, (0, 1)).sum().backward()
        for name, p in module.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name


def test_bad_inputs_and_config_raise():
    module = AwareSSM(AwareSSMConfig(), 4)
    x, distance = _inputs(channels=4, dtype=torch.float32)
    with pytest.raises(ValueError, match="distance"):
        module.forward_patterns(x, None, (0, 1))
    with pytest.raises(ValueError, match="pattern"):
        module.forward_patterns(x, distance, (0, 5))
    with pytest.raises(ValueError, match="pattern"):
        module.forward_patterns(x, distance, (0,))
    with pytest.raises(ValueError, match="expected"):
        module.forward_patterns(x[..., :3], distance, (0, 1))
    with pytest.raises(ValueError, match="distance"):
        module.forward_patterns(x, distance[:, :5], (0, 1))
    with pytest.raises(ValueError, match="decay_init"):
        AwareSSMConfig(decay_init=0.0)
    with pytest.raises(ValueError, match="raster_weights_init"):
        AwareSSMConfig(raster_weights_init=(1.0, 0.0))
    with pytest.raises(ValueError, match="expansion"):
        AwareSSMConfig(expansion=0)
    with pytest.raises(ValueError, match="init_memory_min"):
        AwareSSMConfig(init_memory_min=1.0)


def test_state_dict_names_per_switch():
    full = set(AwareSSM(AwareSSMConfig(), 4).state_dict())
    assert {"direction_weights", "transition_forward", "transition_lateral", "transition_backward", "decay_rho"} <= full
    assert "transition" not in full
    plain = set(AwareSSM(AwareSSMConfig(direction_aware=False, distance_decay=False), 4).state_dict())
    assert "transition" in plain and not {"direction_weights", "decay_rho"} & plain
    assert set(copy.deepcopy(AwareSSM(AwareSSMConfig(), 4)).state_dict()) == full
