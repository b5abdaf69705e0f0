"""Tests of navsim_gmf.model.planner.decoder (DiffusionDrive's planner and our switches)."""

from __future__ import annotations

import math

import pytest
import torch

from navsim_gmf.model.planner.anchors import kinematic_anchor_set
from navsim_gmf.model.planner import decoder as decoder_module
from navsim_gmf.model.planner.decoder import (
    LayerValue,
    PlannerConfig,
    TrajectoryBEVSampler,
    TruncatedDiffusionPlanner,
    bev_bilinear_sample,
    bev_bilinear_sample_ref,
    bilinear_footprint,
    waypoint_embedding,
)
from navsim_gmf.ops.numerics import sine_embedding

D, K, A, P = 32, 6, 5, 8
TOKENS = 2  # the neck's token grid side in these tests


def _config(**overrides) -> PlannerConfig:
    kwargs = dict(d_model=D, num_heads=4, d_ffn=64, num_modes=K, dropout=0.0)
    kwargs.update(overrides)
    return PlannerConfig(**kwargs)


def _planner(**overrides) -> TruncatedDiffusionPlanner:
    torch.manual_seed(0)
    return TruncatedDiffusionPlanner(_config(**overrides), torch.tensor(kinematic_anchor_set(K)))


def _inputs(batch: int = 2, status: bool = False):
    generator = torch.Generator().manual_seed(1)
    ego = torch.randn(batch, 1, D, generator=generator)
    agents = torch.randn(batch, A, D, generator=generator)
    bev = torch.randn(batch, 64, 16, 16, generator=generator)
    tokens = torch.randn(batch, D, TOKENS, TOKENS, generator=generator)
    return ego, agents, bev, tokens, (torch.randn(batch, 8, generator=generator) if status else None)


def _record_decode(monkeypatch, planner):
    """Record (noisy input, timesteps) of every cascade pass."""
    calls = []
    original = planner.decode
    monkeypatch.setattr(planner, "decode", lambda *a: calls.append((a[0].clone(), a[1].clone())) or original(*a))
    return calls


def test_output_shapes_train_and_eval():
    planner = _planner()
    for training in (True, False):
        planner.train(training)
        out = planner(*_inputs())
        assert out.trajectory.shape == (2, P, 3)
        assert out.mode_trajectories.shape == (2, 2, K, P, 3)
        assert out.mode_logits.shape == (2, 2, K)
        assert out.mode_anchors.shape == (2, K, P, 2)
        best = out.mode_logits[:, -1].argmax(-1)
        assert torch.equal(out.trajectory, out.mode_trajectories[torch.arange(2), -1, best])
        assert out.trajectory[..., 2].abs().max() <= torch.pi


def test_defaults_are_diffusiondrives_and_our_additions_are_off():
    config = PlannerConfig().resolved()
    assert (config.d_model, config.num_heads, config.d_ffn, config.num_layers, config.num_modes) == (256, 8, 1024, 2, 20)
    assert (config.dropout, config.attention_dropout, config.cls_prior_prob) == (0.1, 0.0, 0.01)
    assert (config.sampling_heads, config.sampling_points, config.learn_offsets, config.status_dim) == (1, 1, False, 0)
    assert not (config.carry_query or config.ffn_residual or config.bev_sampling_norm or config.zero_init_film)
    assert config.bev_value == "diffusiondrive" and config.waypoint_embed_space == "metric"
    assert config.diffusion.inference_schedule == "diffusiondrive"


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


def test_point_sampler_reads_the_waypoint_cells_with_uniform_weights():
    """DiffusionDrive's sampler: one bilinear sample per waypoint, softmax weights zero-initialised
    (uniform), so one waypoint on a spike contributes 1/P of it."""
    sampler = TrajectoryBEVSampler(_config())
    assert sampler.offsets is None
    with torch.no_grad():
        sampler.output_proj.weight.copy_(torch.eye(D))
    value = torch.zeros(1, D, 64, 64)
    value[0, :, 42, 27] = torch.arange(1.0, D + 1)
    points = torch.full((1, 1, P, 2), 20.5)
    points[0, 0, 3] = torch.tensor([10.5, -4.5])
    out = sampler(torch.randn(1, 1, D), points, LayerValue(value, projected=True))
    torch.testing.assert_close(out[0, 0], torch.arange(1.0, D + 1) / P)


def test_deformable_sampler_with_zero_offsets_reads_the_waypoint_cell():
    config = _config(sampling_heads=2, sampling_points=3, learn_offsets=True)
    sampler = TrajectoryBEVSampler(config)
    with torch.no_grad():
        sampler.offsets.bias.zero_()
        sampler.output_proj.weight.copy_(torch.eye(D))
    value = torch.zeros(1, D, 64, 64)
    value[0, :, 42, 27] = torch.arange(1.0, D + 1)
    points = torch.zeros(1, 1, P, 2)
    points[..., 0], points[..., 1] = 10.5, -4.5
    out = sampler(torch.randn(1, 1, D), points, LayerValue(value, projected=True))
    torch.testing.assert_close(out[0, 0], torch.arange(1.0, D + 1))
    # Moving the waypoints one cell forward (x + 1 m) leaves the spike behind.
    points[..., 0] = 11.5
    assert sampler(torch.randn(1, 1, D), points, LayerValue(value, projected=True)).abs().max() == 0.0


def test_waypoint_embedding_puts_y_first():
    """DiffusionDrive's gen_sineembed_for_position concatenates (y, x)."""
    point = torch.tensor([[3.0, -0.25]])
    embed = waypoint_embedding(point, 8)
    torch.testing.assert_close(embed[0, :4], sine_embedding(point[:, 1:], 4)[0])
    torch.testing.assert_close(embed[0, 4:], sine_embedding(point[:, :1], 4)[0])


@pytest.mark.parametrize("space", ["metric", "normalised"])
def test_waypoint_embedding_sees_the_configured_coordinates(space):
    """metric (DiffusionDrive): the embedding of the denormalised metres; normalised: of the [-1, 1] values."""
    planner = _planner(waypoint_embed_space=space)
    seen = {}
    planner.trajectory_embed.register_forward_pre_hook(lambda module, args: seen.update(x=args[0]))
    noisy = torch.rand(2, K, P, 2, generator=torch.Generator().manual_seed(3)) * 2 - 1
    ego, agents, bev, tokens, _ = _inputs()
    planner.decode(noisy, torch.tensor([3, 7]), planner.layer_values(bev, tokens), agents, ego)
    coords = planner.diffusion.denormalise(noisy) if space == "metric" else noisy
    expected = waypoint_embedding(coords, planner.config.waypoint_embed_dim).reshape(2, K, -1)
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


@pytest.mark.parametrize("field,value", [("waypoint_embed_space", "polar"), ("bev_value", "camera"),
                                         ("cls_prior_prob", 1.0), ("attention_dropout", 1.0), ("d_model", 2)])
def test_config_rejects(field, value):
    with pytest.raises(ValueError, match=field):
        _config(**{field: value, **({"num_heads": 1} if field == "d_model" else {})})


@pytest.mark.parametrize("carry", [False, True])
def test_every_layer_gets_the_anchor_query_unless_carry_query(carry):
    """DiffusionDrive feeds both cascade layers the same anchor embedding; carry_query (ours) passes
    the first layer's output query on."""
    planner = _planner(carry_query=carry)
    seen, outputs = [], []
    for layer in planner.layers:
        layer.register_forward_pre_hook(lambda module, args: seen.append(args[0].clone()))
        layer.register_forward_hook(lambda module, args, out: outputs.append(out[0].clone()))
    planner.train()
    planner(*_inputs())
    if carry:
        torch.testing.assert_close(seen[1], outputs[0])
    else:
        torch.testing.assert_close(seen[1], seen[0])
        assert not torch.allclose(seen[1], outputs[0])


@pytest.mark.parametrize("residual", [False, True])
def test_ffn_has_no_residual_unless_asked(residual):
    """q = LN(FFN(q)) (DiffusionDrive): with an FFN that outputs zeros every mode's query becomes the
    LayerNorm bias, so all modes score the same; ffn_residual keeps them apart."""
    planner = _planner(ffn_residual=residual).eval()
    with torch.no_grad():
        for layer in planner.layers:
            layer.ffn[-1].weight.zero_()
            layer.ffn[-1].bias.zero_()
            layer.ffn_norm.bias.normal_()
        out = planner(*_inputs())
    logits = out.mode_logits[:, -1]
    spread = (logits.max(-1).values - logits.min(-1).values).max()
    assert (spread > 1e-3) == residual


def test_heads_and_inits():
    planner = _planner()
    layer = planner.layers[0]
    # Classification starts at the 0.01 prior, through two Linear-ReLU-LayerNorm blocks.
    assert layer.cls_head[-1].bias.item() == pytest.approx(-math.log(99.0))
    assert sum(isinstance(m, torch.nn.LayerNorm) for m in layer.cls_head) == 2
    assert sum(isinstance(m, torch.nn.Linear) for m in layer.reg_head) == 3
    assert sum(isinstance(m, torch.nn.LayerNorm) for m in planner.trajectory_embed) == 1
    # The FiLM keeps nn.Linear's init (zero only with zero_init_film); the cascade layers are copies.
    assert layer.film[-1].weight.abs().sum() > 0
    assert _planner(zero_init_film=True).layers[0].film[-1].weight.abs().sum() == 0
    for (name, a), b in zip(planner.layers[0].state_dict().items(), planner.layers[1].state_dict().values()):
        assert torch.equal(a, b), name


def test_bev_value_map_modes():
    ego, agents, bev, tokens, _ = _inputs()
    planner = _planner()
    value = planner.bev_value(bev, tokens)
    assert value.shape == (2, D, 16, 16)
    assert not torch.allclose(value, planner.bev_value(bev, tokens + 1.0))  # the neck's tokens matter
    with pytest.raises(ValueError, match="bev_tokens"):
        planner.bev_value(bev, None)
    fpn = _planner(bev_value="fpn")
    torch.testing.assert_close(fpn.bev_value(bev, None), fpn.bev_value(bev, tokens))


@pytest.mark.parametrize(
    "token_grid,map_grid", [((2, 2), (16, 16)), ((3, 5), (12, 20)), ((4, 4), (4, 4)), ((8, 8), (5, 7))]
)
@pytest.mark.parametrize("memory_format", [torch.contiguous_format, torch.channels_last])
def test_bev_value_map_matches_upsample_concat_linear_reference(token_grid, map_grid, memory_format):
    # Upsampling by integer and odd factors, none, and down; the backbone's channels-last layout.
    torch.manual_seed(0)
    module = _planner().bev_value.double()
    bev = torch.randn(2, module.proj[0].in_features - D, *map_grid, dtype=torch.float64)
    bev = bev.contiguous(memory_format=memory_format).requires_grad_(True)
    tokens = torch.randn(2, D, *token_grid, dtype=torch.float64, requires_grad=True)
    got, want = module(bev, tokens), module.forward_ref(bev, tokens)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    weights = torch.randn_like(want)
    grads = torch.autograd.grad((got * weights).sum(), (bev, tokens, module.proj[0].weight))
    grads_ref = torch.autograd.grad((want * weights).sum(), (bev, tokens, module.proj[0].weight))
    for grad, grad_ref in zip(grads, grads_ref):
        torch.testing.assert_close(grad, grad_ref, rtol=1e-10, atol=1e-10)


def test_bev_value_map_under_bf16_autocast_trains_like_reference():
    # The in-place map term must not mix dtypes under autocast (Linear outputs are bf16 there).
    torch.manual_seed(0)
    module = _planner().bev_value
    bev = torch.randn(2, module.proj[0].in_features - D, 16, 16).contiguous(memory_format=torch.channels_last)
    tokens = torch.randn(2, D, 4, 4, requires_grad=True)
    with torch.autocast("cpu", torch.bfloat16):
        got, want = module(bev, tokens), module.forward_ref(bev, tokens)
    torch.testing.assert_close(got.float(), want.float(), rtol=0.05, atol=0.05)
    (grad,) = torch.autograd.grad(got.float().square().sum(), tokens)
    (grad_ref,) = torch.autograd.grad(want.float().square().sum(), tokens)
    assert torch.isfinite(grad).all()
    torch.testing.assert_close(grad, grad_ref, rtol=0.1, atol=0.1)


def test_value_projection_runs_once_per_layer_and_forward(monkeypatch):
    planner = _planner(value_projection="dense").eval()
    calls = []
    for layer in planner.layers:
        layer.bev_sampler.value_proj.register_forward_hook(lambda *args: calls.append(1))
    with torch.no_grad():
        planner(*_inputs())
    assert len(calls) == planner.config.num_layers  # not once per denoising pass


def test_eval_passes_use_diffusiondrives_timesteps(monkeypatch):
    planner = _planner().eval()
    calls = _record_decode(monkeypatch, planner)
    with torch.no_grad():
        planner(*_inputs())
        planner(*_inputs(), num_inference_steps=3)
    assert [int(t[0]) for _, t in calls] == [10, 0, 13, 7, 0]
    even = _planner(diffusion={"inference_schedule": "even"}).eval()
    calls = _record_decode(monkeypatch, even)
    with torch.no_grad():
        even(*_inputs())
    assert [int(t[0]) for _, t in calls] == [8, 4]


def test_random_number_contract(monkeypatch):
    """Train: randint(0, T_trunc, (B,)) then randn((B, K, P, 2)) from the global RNG; eval with seed -1:
    one randn((B, K, P, 2)) before anything else random (as DiffusionDrive's code draws them)."""
    planner = _planner(diffusion={"inference_noise_seed": -1})
    anchors = planner.diffusion.normalise(planner.anchors)[None].expand(2, -1, -1, -1)
    calls = _record_decode(monkeypatch, planner)
    planner.train()
    torch.manual_seed(11)
    timesteps = torch.randint(0, 50, (2,))
    noise = torch.randn(2, K, P, 2)
    torch.manual_seed(11)
    planner(*_inputs())
    assert torch.equal(calls[0][1], timesteps)
    torch.testing.assert_close(calls[0][0], planner.diffusion.clip(planner.diffusion.add_noise(anchors, noise, timesteps)))
    planner.eval()
    calls.clear()
    torch.manual_seed(12)
    noise = torch.randn(2, K, P, 2)
    torch.manual_seed(12)
    with torch.no_grad():
        planner(*_inputs())
    start = torch.full((2,), 8)
    torch.testing.assert_close(calls[0][0], planner.diffusion.clip(planner.diffusion.add_noise(anchors, noise, start)))


def test_training_is_stochastic_and_seeded_eval_is_reproducible_per_sample():
    planner = _planner()
    inputs = _inputs()
    planner.train()
    first, second = planner(*inputs), planner(*inputs)
    assert not torch.allclose(first.mode_trajectories, second.mode_trajectories)
    planner.eval()
    with torch.no_grad():
        a, b = planner(*inputs), planner(*inputs)
        alone = planner(*(x[1:] if x is not None else None for x in inputs))
    assert torch.equal(a.trajectory, b.trajectory)
    # Every sample draws the same seeded noise, so its plan does not depend on its batch.
    torch.testing.assert_close(alone.trajectory[0], a.trajectory[1], rtol=1e-5, atol=1e-5)


def test_gradients_reach_every_parameter():
    planner = _planner(learn_offsets=True, sampling_heads=2, sampling_points=2, status_dim=8, bev_sampling_norm=True)
    # Re-draw the zero-initialised layers (sampling weights / offsets) so every gradient is non-zero.
    with torch.no_grad():
        for layer in planner.layers:
            for module in (layer.bev_sampler.weights, layer.bev_sampler.offsets):
                module.weight.normal_(0.0, 0.1)
    planner.train()
    out = planner(*_inputs(status=True))
    loss = out.mode_trajectories.square().mean() + out.mode_logits.square().mean()
    loss.backward()
    missing = [n for n, p in planner.named_parameters() if p.grad is None or p.grad.abs().max() == 0]
    assert missing == []
    assert "anchors" in dict(planner.named_buffers())


def test_batch_one_cpu_eval_and_bf16_autocast():
    planner = _planner().eval()
    ego, agents, bev, tokens, _ = _inputs(batch=1)
    with torch.no_grad():
        out = planner(ego, agents, bev, tokens)
        assert out.trajectory.shape == (1, P, 3) and torch.isfinite(out.trajectory).all()
        with torch.autocast("cpu", torch.bfloat16):
            low = planner(ego, agents, bev, tokens)
    assert low.trajectory.dtype == torch.float32 and torch.isfinite(low.mode_trajectories).all()
    planner.train()
    with torch.autocast("cpu", torch.bfloat16):
        low = planner(ego, agents, bev, tokens)
    assert torch.isfinite(low.mode_trajectories).all() and torch.isfinite(low.mode_logits).all()


def test_anchors_travel_in_the_checkpoint():
    source = _planner()
    state = source.state_dict()
    assert torch.equal(state["anchors"], torch.tensor(kinematic_anchor_set(K)))
    target = TruncatedDiffusionPlanner(_config(), torch.zeros(K, P, 2))
    target.load_state_dict(state)
    assert torch.equal(target.anchors, source.anchors)


def test_status_optional_and_errors():
    planner = _planner().eval()
    ego, agents, bev, tokens, _ = _inputs()
    with torch.no_grad():
        assert planner(ego, agents, bev, tokens).trajectory.shape == (2, P, 3)
    with_status = _planner(status_dim=8)
    with pytest.raises(ValueError, match="status"):
        with_status(ego, agents, bev, tokens)
    with pytest.raises(ValueError, match="anchors must have shape"):
        TruncatedDiffusionPlanner(_config(), torch.zeros(K + 1, P, 2))
    with pytest.raises(ValueError, match="bev_map"):
        with_status(ego, agents, bev[:, :32], tokens, torch.zeros(2, 8))
    with pytest.raises(ValueError, match="bev_tokens"):
        planner(ego, agents, bev, tokens[:, :8])
    with pytest.raises(ValueError, match="sampling_heads"):
        _config(sampling_heads=5)
    with pytest.raises(ValueError, match="sampling_points"):
        _config(learn_offsets=False, sampling_points=2)


# ----------------------------------------------------------------------------------------------
# Sampled value projection (the batch-1 fast path) against the dense reference
# ----------------------------------------------------------------------------------------------
def _sample_points(batch: int, range_m: float, height: int) -> torch.Tensor:
    """Random points, points past the map edge, and points exactly on cell centres and boundaries."""
    generator = torch.Generator().manual_seed(4)
    random = (torch.rand(batch, 5, 8, 2, generator=generator, dtype=torch.float64) * 2.4 - 1.2) * range_m
    cell = 2 * range_m / height
    on_grid = torch.tensor([[-range_m, -range_m], [range_m - cell / 2, 0.0], [0.0, cell], [cell / 2, -cell / 2],
                            [range_m, range_m], [-range_m + cell, 3 * cell], [1e-9, -1e-9], [range_m - 1e-9, 0.0]],
                           dtype=torch.float64)
    return torch.cat([random, on_grid.expand(batch, 1, -1, -1)], dim=1)


@pytest.mark.parametrize("memory_format", [torch.contiguous_format, torch.channels_last])
def test_projection_at_the_footprint_samples_like_the_dense_projection(memory_format):
    # channels_last: the layout the backbone's maps arrive in.
    torch.manual_seed(0)
    config = _config(bev_range_m=8.0).resolved()
    sampler = TrajectoryBEVSampler(config).double()
    bev = torch.randn(2, D, 16, 16, dtype=torch.float64).contiguous(memory_format=memory_format)
    points = _sample_points(2, 8.0, 16)
    dense = sampler.project_value(bev)
    cells = bilinear_footprint(points, 8.0, 16, 16)
    sparse = sampler.project_value_at(bev, cells)
    # Equal to the dense projection on the footprint, zero elsewhere.
    flat_dense, flat_sparse = dense.permute(0, 2, 3, 1).reshape(-1, D), sparse.permute(0, 2, 3, 1).reshape(-1, D)
    torch.testing.assert_close(flat_sparse[cells], flat_dense[cells], rtol=0, atol=1e-12)
    outside = torch.ones(flat_sparse.shape[0], dtype=torch.bool)
    outside[cells] = False
    assert flat_sparse[outside].abs().max() == 0
    assert len(cells) < flat_dense.shape[0] / 2  # it is a footprint, not the map
    # ... and every bilinear sample reads only footprint cells.
    torch.testing.assert_close(bev_bilinear_sample(sparse, points, 8.0), bev_bilinear_sample(dense, points, 8.0),
                               rtol=0, atol=1e-12)
    torch.testing.assert_close(bev_bilinear_sample(sparse, points, 8.0), bev_bilinear_sample_ref(dense, points, 8.0),
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("overrides", [{}, {"sampling_heads": 2, "sampling_points": 3, "learn_offsets": True}])
def test_sampled_value_projection_plans_and_learns_like_dense(overrides, monkeypatch):
    # float32 (the planner's diffusion runs in float32): agreement to float rounding. The gathered
    # path is forced (the test's 16 x 16 map is small enough for the footprint rule to pick dense).
    monkeypatch.setattr(decoder_module, "SAMPLED_PROJECTION_MAX_FRACTION", 1.0)
    gathered = []
    project_value_at = TrajectoryBEVSampler.project_value_at
    monkeypatch.setattr(TrajectoryBEVSampler, "project_value_at",
                        lambda self, *args: gathered.append(1) or project_value_at(self, *args))
    outputs, grads = {}, {}
    for mode in ("dense", "sampled"):
        planner = _planner(value_projection=mode, **overrides)
        ego, agents, bev, tokens, _ = _inputs()
        planner.eval()
        with torch.no_grad():
            outputs[mode] = planner(ego, agents, bev, tokens)
        planner.train()
        torch.manual_seed(5)
        bev.requires_grad_(True)
        out = planner(ego, agents, bev, tokens)
        (out.mode_trajectories.sum() + out.mode_logits.sum()).backward()
        grads[mode] = (bev.grad.clone(), planner.layers[0].bev_sampler.value_proj[0].weight.grad.clone())
    assert gathered  # the sampled planner ran the gathered projection
    for a, b in zip(outputs["dense"], outputs["sampled"]):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
    for a, b in zip(grads["dense"], grads["sampled"]):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)


def test_auto_value_projection_is_sampled_on_cpu_with_and_without_gradients():
    planner = _planner()
    assert planner.config.value_projection == "auto"
    ego, agents, bev, tokens, _ = _inputs()
    with torch.no_grad():
        assert {value.projected for value in planner.layer_values(bev, tokens)} == {False}
    assert {value.projected for value in planner.layer_values(bev, tokens)} == {False}
    dense = _planner(value_projection="dense")
    assert {value.projected for value in dense.layer_values(bev, tokens)} == {True}
    with pytest.raises(ValueError, match="value_projection"):
        _config(value_projection="sparse")


@pytest.mark.parametrize("fraction, gathered", [(0.0, False), (1.0, True)])
def test_sampled_projection_runs_dense_when_the_footprint_covers_much_of_the_map(monkeypatch, fraction, gathered):
    monkeypatch.setattr(decoder_module, "SAMPLED_PROJECTION_MAX_FRACTION", fraction)
    calls = {"at": 0, "dense": 0}
    project_value_at, project_value = TrajectoryBEVSampler.project_value_at, TrajectoryBEVSampler.project_value

    def count(name, function):
        return lambda self, *args: calls.__setitem__(name, calls[name] + 1) or function(self, *args)

    monkeypatch.setattr(TrajectoryBEVSampler, "project_value_at", count("at", project_value_at))
    monkeypatch.setattr(TrajectoryBEVSampler, "project_value", count("dense", project_value))
    planner = _planner(value_projection="sampled").eval()
    ego, agents, bev, tokens, _ = _inputs()
    with torch.no_grad():
        planner(ego, agents, bev, tokens)
    assert (calls["at"] > 0) == gathered and (calls["dense"] > 0) != gathered
