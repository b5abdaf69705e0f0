"""Polar positional encoding: exact layout, geometry conventions, continuity, gating."""

from __future__ import annotations

import math

import pytest
import torch

from navsim_gmf.model.fusion.positional import (
    BEVPolarPositionalEncoding,
    PolarPEConfig,
    angle_harmonics,
    cell_centres,
    distance_frequencies,
    normalised_distance,
    polar_positional_encoding,
)


def test_interleaved_layout_matches_hand_formula_exactly():
    # 2 frequency groups (F = 2): wavelengths are exactly (max, min), harmonics exactly (1, M).
    height, width, channels = 2, 3, 8
    x_range, y_range = (-4.0, 6.0), (-3.0, 3.0)
    lam_min, lam_max, max_harmonic = 1.5, 40.0, 5
    pe = polar_positional_encoding(height, width, channels, x_range, y_range, lam_min, lam_max, max_harmonic)
    assert pe.shape == (channels, height, width) and pe.dtype == torch.float32
    omegas = [2 * math.pi / lam_max, 2 * math.pi / lam_min]
    harmonics = [1, max_harmonic]
    for i in range(height):
        for j in range(width):
            x = -4.0 + (i + 0.5) * 10.0 / height
            y = -3.0 + (j + 0.5) * 6.0 / width
            d, theta = math.hypot(x, y), math.atan2(y, x)
            expected = []
            for omega, m in zip(omegas, harmonics):
                expected += [math.sin(omega * d), math.sin(m * theta), math.cos(omega * d), math.cos(m * theta)]
            torch.testing.assert_close(pe[:, i, j], torch.tensor(expected, dtype=torch.float32), rtol=0, atol=1e-6)


def test_even_channels_depend_on_distance_only_odd_on_angle_only():
    pe = polar_positional_encoding(16, 16, 16)
    x, y = cell_centres(16, 16)
    # Mirror y -> -y: distance unchanged, bearing negated.
    mirrored = pe.flip(-1)
    torch.testing.assert_close(pe[0::2], mirrored[0::2], rtol=0, atol=1e-6)  # distance channels
    torch.testing.assert_close(pe[1::4], -mirrored[1::4], rtol=0, atol=1e-6)  # sin(m theta) is odd in theta
    torch.testing.assert_close(pe[3::4], mirrored[3::4], rtol=0, atol=1e-6)  # cos(m theta) is even
    assert not torch.allclose(pe[1::4], mirrored[1::4])


def test_axis_conventions_rows_forward_columns_left():
    # Two rows at x = -1 (row 0, behind) and x = +1 (row 1, ahead), on the y = 0 axis.
    pe = polar_positional_encoding(2, 1, 4, x_range=(-2.0, 2.0), y_range=(-1.0, 1.0))
    assert pe[3, 0, 0].item() == pytest.approx(-1.0, abs=1e-6)  # cos(pi): behind
    assert pe[3, 1, 0].item() == pytest.approx(1.0, abs=1e-6)  # cos(0): ahead
    # Two columns at y = -1 (column 0, right) and y = +1 (column 1, left), on the x = 0 axis.
    pe = polar_positional_encoding(1, 2, 4, x_range=(-1.0, 1.0), y_range=(-2.0, 2.0))
    assert pe[1, 0, 0].item() == pytest.approx(-1.0, abs=1e-6)  # sin(-pi/2): right
    assert pe[1, 0, 1].item() == pytest.approx(1.0, abs=1e-6)  # sin(+pi/2): left
    # Distance channels of equidistant cells are equal.
    torch.testing.assert_close(pe[0::2, 0, 0], pe[0::2, 0, 1])


def test_angle_encoding_continuous_across_the_cut_behind_the_ego():
    size, max_harmonic = 64, 32
    pe = polar_positional_encoding(size, size, 64, angle_max_harmonic=max_harmonic)
    # Row 0 is the rearmost; columns 31 / 32 straddle y = 0, where atan2 jumps from -pi to +pi.
    x, y = cell_centres(size, size)
    step = abs(torch.atan2(y[0, 32], x[0, 32]) - torch.atan2(-y[0, 32], x[0, 32]))
    step = 2 * math.pi - step.item()  # the true angular gap, not the 2 pi jump
    jump = (pe[1::2, 0, 31] - pe[1::2, 0, 32]).abs().max().item()
    assert jump <= max_harmonic * step + 1e-5


def test_frequencies_geometric_and_harmonics_integer():
    omega = distance_frequencies(6, 2.0, 64.0)
    wavelengths = 2 * math.pi / omega
    torch.testing.assert_close(wavelengths[0], torch.tensor(64.0, dtype=torch.float64))
    torch.testing.assert_close(wavelengths[-1], torch.tensor(2.0, dtype=torch.float64))
    ratios = wavelengths[1:] / wavelengths[:-1]
    torch.testing.assert_close(ratios, torch.full_like(ratios, 0.5))
    harmonics = angle_harmonics(16, 32)
    assert torch.equal(harmonics, harmonics.round())
    assert harmonics[0] == 1 and harmonics[-1] == 32
    assert bool((harmonics[1:] >= harmonics[:-1]).all())
    assert torch.equal(angle_harmonics(3, 16), torch.tensor([1.0, 4.0, 16.0], dtype=torch.float64))


def test_deterministic_bounded_and_distinct_per_cell():
    a = polar_positional_encoding(16, 16, 64)
    b = polar_positional_encoding(16, 16, 64)
    assert torch.equal(a, b)
    assert a.abs().max() <= 1.0
    cells = a.flatten(1).t()
    assert torch.cdist(cells, cells).add(torch.eye(cells.shape[0]) * 10).min() > 1e-3


def test_normalised_distance_range():
    d = normalised_distance(8, 8)
    assert d.max().item() == 1.0 and d.min().item() > 0.0
    assert d[0, 0].item() == 1.0 and d[3, 3].item() == d.min().item()


def test_bad_channels_and_config_raise():
    with pytest.raises(ValueError, match="multiple of 4"):
        polar_positional_encoding(4, 4, 6)
    with pytest.raises(ValueError, match="x_range"):
        PolarPEConfig(x_range=(1.0, -1.0))
    with pytest.raises(ValueError, match="distance_max_wavelength"):
        PolarPEConfig(distance_min_wavelength=10.0, distance_max_wavelength=5.0)
    with pytest.raises(ValueError, match="angle_max_harmonic"):
        PolarPEConfig(angle_max_harmonic=0)


def test_module_gates_between_encoded_and_original_features():
    torch.manual_seed(0)
    module = BEVPolarPositionalEncoding(PolarPEConfig(), 8).double()
    x = torch.randn(2, 8, 6, 5, dtype=torch.float64)
    out, gate = module(x, return_gate=True)
    projected = module.pe_projection(polar_positional_encoding(6, 5, 8).double()[None])
    expected_gate = torch.sigmoid(module.gate_from_features(x) + module.gate_from_encoding(projected))
    torch.testing.assert_close(gate, expected_gate, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out, gate * (x + projected) + (1 - gate) * x, rtol=1e-12, atol=1e-12)
    assert bool(((gate > 0) & (gate < 1)).all())
    out.sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in module.parameters())


def test_module_caches_encoding_outside_state_dict():
    module = BEVPolarPositionalEncoding(PolarPEConfig(), 8)
    first = module.encoding(4, 4, torch.device("cpu"))
    second = module.encoding(4, 4, torch.device("cpu"))
    assert first is second
    assert "pe_4x4" in dict(module.named_buffers())
    assert "pe_4x4" not in module.state_dict()
    with pytest.raises(ValueError, match="expected"):
        module(torch.randn(1, 4, 4, 4))


def test_module_finite_under_bf16_autocast():
    module = BEVPolarPositionalEncoding(PolarPEConfig(), 16)
    x = torch.randn(1, 16, 8, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = module(x)
    assert out.shape == x.shape and torch.isfinite(out).all()


def _uncached(module: BEVPolarPositionalEncoding, x: torch.Tensor) -> torch.Tensor:
    projected = module.pe_projection(polar_positional_encoding(x.shape[2], x.shape[3], x.shape[1]).to(x.dtype)[None])
    gate = torch.sigmoid(module.gate_from_features(x) + module.gate_from_encoding(projected))
    return x + gate * projected


def test_inference_cache_reused_and_invalidated_by_every_weight_change():
    torch.manual_seed(0)
    module = BEVPolarPositionalEncoding(PolarPEConfig(), 8).double()
    x = torch.randn(1, 8, 6, 5, dtype=torch.float64)
    with torch.no_grad():
        first = module.projected_encoding(x)
        assert all(a is b for a, b in zip(module.projected_encoding(x), first))  # reused
        torch.testing.assert_close(module(x), _uncached(module, x), rtol=1e-12, atol=1e-12)
    # An optimizer step writes in place.
    optimizer = torch.optim.SGD(module.parameters(), lr=0.5)
    module(x).square().sum().backward()
    optimizer.step()
    with torch.no_grad():
        assert not torch.equal(module.projected_encoding(x)[0], first[0])
        torch.testing.assert_close(module(x), _uncached(module, x), rtol=1e-12, atol=1e-12)
        # load_state_dict copies in place; replacing a parameter changes its storage.
        other = BEVPolarPositionalEncoding(PolarPEConfig(), 8).double()
        module.load_state_dict(other.state_dict())
        torch.testing.assert_close(module(x), _uncached(other, x), rtol=1e-12, atol=1e-12)
        module.gate_from_encoding.weight = torch.nn.Parameter(torch.zeros_like(module.gate_from_encoding.weight))
        torch.testing.assert_close(module(x), _uncached(module, x), rtol=1e-12, atol=1e-12)


def test_no_cache_with_autograd_and_the_projection_gets_gradients():
    module = BEVPolarPositionalEncoding(PolarPEConfig(), 8)
    x = torch.randn(1, 8, 4, 4)
    with torch.no_grad():
        module(x)
    module(x).sum().backward()
    assert module.pe_projection.weight.grad is not None and module.gate_from_encoding.weight.grad is not None
    assert module.pe_projection.weight.grad.abs().sum() > 0


def test_cache_keyed_by_layout_and_autocast():
    torch.manual_seed(0)
    module = BEVPolarPositionalEncoding(PolarPEConfig(), 8)
    x = torch.randn(2, 8, 6, 6)
    x_last = x.contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        plain = module(x)
        last = module(x_last)
        assert module.projected_encoding(x_last)[0].is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(last, plain, rtol=1e-6, atol=1e-6)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert module.projected_encoding(x)[0].dtype == torch.bfloat16
        assert module.projected_encoding(x)[0].dtype == torch.float32
