"""Tests of navsim_gmf.model.planner.decoder."""

from __future__ import annotations

import math

import pytest
import torch

from navsim_gmf.model.planner.anchors import kinematic_anchor_set
from navsim_gmf.model.planner.decoder import (
    PlannerConfig,
    TrajectoryBEVSampler,
    TruncatedDiffusionPlanner,
    bev_bilinear_sample,
    bev_bilinear_sample_ref,
    sine_embedding,
)

D, K, A = 32, 6, 5


def _config(**overrides) -> PlannerConfig:
    kwargs = dict(d_model=D, num_heads=4, d_ffn=64, num_modes=K, sampling_heads=2, sampling_points=3, dropout=0.0)
    kwargs.update(overrides)
    return PlannerConfig(**kwargs)


def _planner(**overrides) -> TruncatedDiffusionPlanner:
    torch.manual_seed(0)
    return TruncatedDiffusionPlanner(_config(**overrides), torch.tensor(kinematic_anchor_set(K)))


def _inputs(batch: int = 2, status: bool = True):
    generator = torch.Generator().manual_seed(1)
    ego = torch.randn(batch, 1, D, generator=generator)
    agents = torch.randn(batch, A, D, generator=generator)
    bev = torch.randn(batch, 64, 64, 64, generator=generator)
    return ego, agents, bev, (torch.randn(batch, 8, generator=generator) if status else None)


def test_output_shapes_train_and_eval():
    planner = _planner()
    for training in (True, False):
        planner.train(training)
        out = planner(*_inputs())
        assert out["trajectory"].shape == (2, 8, 3)
        assert out["mode_trajectories"].shape == (2, 2, K, 8, 3)
        assert out["mode_logits"].shape == (2, 2, K)
        assert out["mode_anchors"].shape == (2, K, 8, 2)
        best = out["mode_logits"][:, -1].argmax(-1)
        assert torch.equal(out["trajectory"], out["mode_trajectories"][torch.arange(2), -1, best])
        assert out["trajectory"][..., 2].abs().max() <= torch.pi


def test_bilinear_sample_matches_reference_float64():
    torch.manual_seed(0)
    value = torch.randn(2, 3, 8, 16, dtype=torch.float64)
    points = (torch.rand(2, 4, 5, 2, dtype=torch.float64) * 2 - 1) * 36.0  # some beyond the +-32 m map
    fast = bev_bilinear_sample(value, points, 32.0)
    assert fast.dtype == torch.float64
    torch.testing.assert_close(fast, bev_bilinear_sample_ref(value, points, 32.0), rtol=1e-12, atol=1e-12)


def test_bev_sampling_hits_the_metric_cell():
    value = torch.zeros(1, 2, 64, 64)
    row, col = 42, 27  # the cell of x in [10, 11) m, y in [-5, -4) m: rows = x from -32, columns = y
    value[0, 0, row, col] = 1.0
    points = torch.tensor([[[[10.5, -4.5], [10.0, -5.0], [-10.5, -4.5], [10.5, 4.5], [-4.5, 10.5]]]])
    sampled = bev_bilinear_sample(value, points, 32.0)[0, 0, 0]
    torch.testing.assert_close(sampled, torch.tensor([1.0, 0.25, 0.0, 0.0, 0.0]))


def test_deformable_sampler_with_zero_offsets_reads_the_waypoint_cell():
    config = _config(sampling_heads=2, sampling_points=3, num_poses=8)
    sampler = TrajectoryBEVSampler(config)
    with torch.no_grad():
        sampler.offsets.bias.zero_()
        sampler.output_proj.weight.copy_(torch.eye(D))
        sampler.output_proj.bias.zero_()
    value = torch.zeros(1, D, 64, 64)
    value[0, :, 42, 27] = torch.arange(1.0, D + 1)
    points = torch.zeros(1, 1, 8, 2)
    points[..., 0], points[..., 1] = 10.5, -4.5
    out = sampler(torch.randn(1, 1, D), points, value)
    torch.testing.assert_close(out[0, 0], torch.arange(1.0, D + 1))
    # Moving the waypoints one cell forward (x + 1 m) leaves the spike behind.
    points[..., 0] = 11.5
    assert sampler(torch.randn(1, 1, D), points, value).abs().max() == 0.0


def test_sine_embedding_values():
    embed = sine_embedding(torch.tensor([[0.0, 0.5]]), 4)
    assert embed.shape == (1, 8)
    # Channel pairs (sin, cos) at frequencies 1 and 1/100 of 2*pi*v.
    expected_x = torch.tensor([0.0, 1.0, 0.0, 1.0])
    v = 0.5 * 2 * math.pi
    expected_y = torch.tensor([math.sin(v), math.cos(v), math.sin(v / 100), math.cos(v / 100)])
    torch.testing.assert_close(embed[0], torch.cat([expected_x, expected_y]))


@pytest.mark.parametrize("space", ["metric", "normalised"])
def test_waypoint_embedding_sees_the_configured_coordinates(space):
    """metric (DiffusionDrive): the embedding of the denormalised metres; normalised: of the [-1, 1] values."""
    planner = _planner(waypoint_embed_space=space)
    seen = {}
    planner.trajectory_embed.register_forward_pre_hook(lambda module, args: seen.update(x=args[0]))
    noisy = torch.rand(2, K, 8, 2, generator=torch.Generator().manual_seed(3)) * 2 - 1
    ego, agents, bev, status = _inputs()
    planner.decode(noisy, torch.tensor([3, 7]), planner.bev_proj(bev), agents, planner._ego_memory(ego, status))
    coords = planner.diffusion.denormalise(noisy) if space == "metric" else noisy
    expected = sine_embedding(coords, planner.config.waypoint_embed_dim // 2).reshape(2, K, -1)
    torch.testing.assert_close(seen["x"], expected)


def test_metric_waypoint_embedding_resolves_half_a_metre():
    """The finest (sin, cos) pair has period 1 in its input: half a metre flips its cosine in metric
    coordinates (difference 2) but moves it by at most 2 pi * 0.5 / 28.45 in normalised ones."""
    diffusion = _planner().diffusion
    a = torch.tensor([[10.0, 0.0]])
    b = a + torch.tensor([[0.5, 0.0]])
    finest_cos = 1  # channel 0 = sin, 1 = cos of x at frequency 1
    metric = sine_embedding(a, 32)[0, finest_cos] - sine_embedding(b, 32)[0, finest_cos]
    normalised = (sine_embedding(diffusion.normalise(a), 32) - sine_embedding(diffusion.normalise(b), 32))[0, finest_cos]
    assert float(metric.abs()) == pytest.approx(2.0, abs=1e-4)
    half_span_m = (diffusion.config.x_max_m - diffusion.config.x_min_m) / 2
    assert float(normalised.abs()) <= 2 * math.pi * 0.5 / half_span_m


def test_unknown_waypoint_embed_space_is_rejected():
    with pytest.raises(ValueError, match="waypoint_embed_space"):
        _config(waypoint_embed_space="polar")


def test_training_is_stochastic_eval_is_seeded(monkeypatch):
    planner = _planner()
    inputs = _inputs()
    planner.train()
    calls = []
    original = planner.decode
    monkeypatch.setattr(planner, "decode", lambda *a: calls.append(a[1].clone()) or original(*a))
    first, second = planner(*inputs), planner(*inputs)
    assert not torch.allclose(first["mode_trajectories"], second["mode_trajectories"])
    assert len(calls) == 2 and all(int(t.max()) < 50 for t in calls)
    planner.eval()
    calls.clear()
    with torch.no_grad():
        a, b = planner(*inputs), planner(*inputs)
        three = planner(*inputs, num_inference_steps=3)
    assert torch.equal(a["trajectory"], b["trajectory"])
    assert [int(t[0]) for t in calls] == [8, 4, 8, 4, 8, 5, 2]
    assert torch.isfinite(three["trajectory"]).all()


def test_gradients_reach_every_parameter():
    planner = _planner()
    # Re-draw the zero-initialised layers (FiLM, sampling weights/offsets) so every gradient is non-zero.
    with torch.no_grad():
        for layer in planner.layers:
            for module in (layer.film[-1], layer.bev_sampler.weights, layer.bev_sampler.offsets):
                module.weight.normal_(0.0, 0.1)
    planner.train()
    out = planner(*_inputs())
    loss = out["mode_trajectories"].square().mean() + out["mode_logits"].square().mean()
    loss.backward()
    missing = [n for n, p in planner.named_parameters() if p.grad is None or p.grad.abs().max() == 0]
    assert missing == []
    assert "anchors" in dict(planner.named_buffers())


def test_batch_one_cpu_eval_and_bf16_autocast():
    planner = _planner().eval()
    ego, agents, bev, status = _inputs(batch=1)
    with torch.no_grad():
        out = planner(ego, agents, bev, status)
        assert out["trajectory"].shape == (1, 8, 3) and torch.isfinite(out["trajectory"]).all()
        with torch.autocast("cpu", torch.bfloat16):
            low = planner(ego, agents, bev, status)
    assert low["trajectory"].dtype == torch.float32 and torch.isfinite(low["mode_trajectories"]).all()
    planner.train()
    with torch.autocast("cpu", torch.bfloat16):
        low = planner(ego, agents, bev, status)
    assert torch.isfinite(low["mode_trajectories"]).all() and torch.isfinite(low["mode_logits"]).all()


def test_anchors_travel_in_the_checkpoint():
    source = _planner()
    state = source.state_dict()
    assert torch.equal(state["anchors"], torch.tensor(kinematic_anchor_set(K)))
    target = TruncatedDiffusionPlanner(_config(), torch.zeros(K, 8, 2))
    target.load_state_dict(state)
    assert torch.equal(target.anchors, source.anchors)


def test_status_optional_and_errors():
    planner = _planner(status_dim=0).eval()
    ego, agents, bev, _ = _inputs(status=False)
    with torch.no_grad():
        assert planner(ego, agents, bev)["trajectory"].shape == (2, 8, 3)
    with_status = _planner()
    with pytest.raises(ValueError, match="status"):
        with_status(ego, agents, bev)
    with pytest.raises(ValueError, match="anchors must have shape"):
        TruncatedDiffusionPlanner(_config(), torch.zeros(K + 1, 8, 2))
    with pytest.raises(ValueError, match="bev_map"):
        with_status(ego, agents, bev[:, :32], torch.zeros(2, 8))
    with pytest.raises(ValueError, match="sampling_heads"):
        _config(sampling_heads=5)


def test_point_sampler_ablation_without_offsets():
    planner = _planner(learn_offsets=False, sampling_heads=1, sampling_points=1)
    assert all(layer.bev_sampler.offsets is None for layer in planner.layers)
    out = planner(*_inputs())
    (out["mode_trajectories"].sum() + out["mode_logits"].sum()).backward()
    assert all(p.grad is not None for p in planner.parameters())
    sampler = planner.layers[0].bev_sampler
    points = torch.randn(2, K, 8, 2)
    locations = sampler.sampling_locations(torch.randn(2, K, D), points)
    torch.testing.assert_close(locations[:, :, 0], points)
    with pytest.raises(ValueError, match="sampling_points"):
        _config(learn_offsets=False, sampling_points=2)
