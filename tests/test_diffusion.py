"""Tests of navsim_gmf.model.planner.diffusion."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler

from navsim_gmf.model.planner.diffusion import DiffusionConfig, TruncatedDiffusion, alphas_cumprod_ref


@pytest.mark.parametrize("schedule", ["scaled_linear", "linear"])
def test_schedule_equals_diffusers_and_definition(schedule):
    config = DiffusionConfig(beta_schedule=schedule)
    diffusion = TruncatedDiffusion(config)
    independent = DDIMScheduler(num_train_timesteps=1000, beta_start=1e-4, beta_end=0.02, beta_schedule=schedule)
    torch.testing.assert_close(diffusion.scheduler.alphas_cumprod, independent.alphas_cumprod, rtol=0, atol=0)
    np.testing.assert_allclose(diffusion.scheduler.alphas_cumprod.numpy(), alphas_cumprod_ref(config), rtol=1e-5)
    t = torch.tensor([0, 49, 999])
    np.testing.assert_allclose(diffusion.alphas_cumprod(t).numpy(), alphas_cumprod_ref(config)[[0, 49, 999]], rtol=1e-5)


def test_add_noise_matches_diffusers():
    diffusion = TruncatedDiffusion(DiffusionConfig())
    sample, noise = torch.randn(3, 4, 8, 2), torch.randn(3, 4, 8, 2)
    t = torch.tensor([0, 8, 49])
    torch.testing.assert_close(diffusion.add_noise(sample, noise, t), diffusion.scheduler.add_noise(sample, noise, t))


def test_normalise_denormalise():
    diffusion = TruncatedDiffusion(DiffusionConfig())
    corners = torch.tensor([[-1.2, -20.0], [55.7, 26.0], [27.25, 3.0]])
    torch.testing.assert_close(diffusion.normalise(corners), torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]))
    xy = torch.randn(5, 8, 2) * 20
    torch.testing.assert_close(diffusion.denormalise(diffusion.normalise(xy)), xy, rtol=1e-6, atol=1e-5)


def test_truncated_noise_timesteps_in_range_and_seeded():
    diffusion = TruncatedDiffusion(DiffusionConfig())
    anchors = torch.zeros(512, 3, 8, 2)
    noisy, t = diffusion.add_truncated_noise(anchors, torch.Generator().manual_seed(0))
    assert noisy.shape == anchors.shape and t.shape == (512,) and t.dtype == torch.int64
    assert int(t.min()) == 0 and int(t.max()) == 49  # uniform over [0, 50): both ends are hit
    again, t2 = diffusion.add_truncated_noise(anchors, torch.Generator().manual_seed(0))
    assert torch.equal(noisy, again) and torch.equal(t, t2)
    # Noise scale follows the schedule: std of x_t for x_0 = 0 is sqrt(1 - abar_t).
    expected = (1 - diffusion.alphas_cumprod(t)).sqrt()
    torch.testing.assert_close(noisy.flatten(1).std(1), expected, rtol=0.35, atol=1e-4)
    with pytest.raises(ValueError, match=r"\(B, K, P, 2\)"):
        diffusion.add_truncated_noise(torch.zeros(3, 8, 2))


def test_inference_steps_diffusiondrive_schedule():
    """DiffusionDrive: passes at round(i * 20 / n) for i = n-1..0, each DDIM update stepping t -> t - 1."""
    diffusion = TruncatedDiffusion(DiffusionConfig())
    assert diffusion.inference_steps(1) == [(0, -1)]
    assert diffusion.inference_steps(2) == [(10, 9), (0, -1)]
    assert diffusion.inference_steps(3) == [(13, 12), (7, 6), (0, -1)]
    assert diffusion.inference_steps(4) == [(15, 14), (10, 9), (5, 4), (0, -1)]
    with pytest.raises(ValueError, match="num_steps"):
        diffusion.inference_steps(21)


def test_inference_steps_even_schedule():
    diffusion = TruncatedDiffusion(DiffusionConfig(inference_schedule="even"))
    assert diffusion.inference_steps(1) == [(8, -1)]
    assert diffusion.inference_steps(2) == [(8, 4), (4, -1)]
    assert diffusion.inference_steps(3) == [(8, 5), (5, 2), (2, -1)]
    assert [t for t, _ in diffusion.inference_steps(8)] == list(range(8, 0, -1))
    with pytest.raises(ValueError, match="num_steps"):
        diffusion.inference_steps(9)


def test_ddim_step_matches_diffusers_float64():
    diffusion = TruncatedDiffusion(DiffusionConfig())
    torch.manual_seed(0)
    x0 = torch.rand(2, 3, 8, 2, dtype=torch.float64) * 1.6 - 0.8
    sample = torch.randn(2, 3, 8, 2, dtype=torch.float64)
    for t, prev in [(8, 4), (10, 5), (4, 2)]:
        ours = diffusion.ddim_step(x0, t, prev, sample)
        assert ours.dtype == torch.float64
        torch.testing.assert_close(ours, diffusion.ddim_step_ref(x0, t, prev, sample), rtol=1e-10, atol=1e-10)
    # Clipping applies to the predicted clean sample, as diffusers' clip_sample.
    wild = x0 * 5
    torch.testing.assert_close(diffusion.ddim_step(wild, 8, 4, sample), diffusion.ddim_step_ref(wild, 8, 4, sample),
                               rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("steps", [1, 2, 3])
def test_denoise_with_perfect_model_follows_ddim_on_the_even_schedule(steps):
    diffusion = TruncatedDiffusion(DiffusionConfig(inference_schedule="even"))
    clean = torch.rand(2, 3, 8, 2) * 0.4 - 0.2
    seen = []

    def model_fn(sample, t):
        seen.append((sample.clone(), t.clone()))
        return clean

    noise = torch.randn(clean.shape, generator=torch.Generator().manual_seed(5))
    out = diffusion.denoise(model_fn, clean, steps, noise=noise)
    assert torch.isfinite(out).all() and torch.equal(out, clean)
    timesteps = [t for t, _ in diffusion.inference_steps(steps)]
    assert [int(t[0]) for _, t in seen] == timesteps
    # With the true x_0, deterministic DDIM keeps the same noise: x_t' = q(x_t' | x_0, eps).
    for (sample, t), timestep in zip(seen, timesteps):
        expected = diffusion.add_noise(clean, noise, torch.full((2,), timestep))
        torch.testing.assert_close(sample, expected.clamp(-1, 1), rtol=1e-5, atol=1e-5)


def test_denoise_follows_diffusiondrives_use_of_diffusers():
    """DiffusionDrive: noise at t = 8, scheduler.set_timesteps(1000), then for k in [10, 0] the model
    sees clamp(x) and scheduler.step(x0, k, x) updates x (diffusers' own arithmetic as reference)."""
    from diffusers import DDIMScheduler

    diffusion = TruncatedDiffusion(DiffusionConfig())
    anchors = torch.rand(2, 3, 8, 2) * 1.6 - 0.8
    noise = torch.randn(anchors.shape, generator=torch.Generator().manual_seed(2))
    layer = torch.nn.Linear(2, 2)
    predict = lambda sample: (layer(sample) * 1.5).detach()  # noqa: E731 - an untrained denoiser
    seen = []
    out = diffusion.denoise(lambda s, t: seen.append((s.clone(), int(t[0]))) or predict(s), anchors, noise=noise)

    reference = DDIMScheduler(num_train_timesteps=1000, beta_schedule="scaled_linear", prediction_type="sample")
    reference.set_timesteps(1000)
    sample = reference.add_noise(anchors, noise, torch.full((2,), 8))
    expected_inputs = []
    for k in (10, 0):
        expected_inputs.append((sample.clamp(-1, 1), k))
        x0 = predict(sample.clamp(-1, 1))
        sample = reference.step(model_output=x0, timestep=k, sample=sample).prev_sample
    assert [t for _, t in seen] == [10, 0]
    for (ours, _), (theirs, _) in zip(seen, expected_inputs):
        torch.testing.assert_close(ours, theirs, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(out, predict(expected_inputs[-1][0]))


def test_denoise_finite_with_untrained_model():
    diffusion = TruncatedDiffusion(DiffusionConfig())
    layer = torch.nn.Linear(2, 2)
    for steps in (1, 2, 3):
        out = diffusion.denoise(lambda s, t: layer(s) * 3.0, torch.zeros(1, 4, 8, 2), steps)
        assert out.shape == (1, 4, 8, 2) and torch.isfinite(out).all()


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"truncation_timesteps": 0}, "truncation_timesteps"),
        ({"beta_schedule": "cosine"}, "beta_schedule"),
        ({"prediction_type": "epsilon"}, "prediction_type"),
        ({"num_inference_steps": 21}, "num_inference_steps"),
        ({"num_inference_steps": 9, "inference_schedule": "even"}, "num_inference_steps"),
        ({"inference_schedule": "karras"}, "inference_schedule"),
        ({"inference_timestep_span": 0}, "inference_timestep_span"),
        ({"x_min_m": 60.0}, "x_max_m"),
        ({"beta_start": 0.5}, "beta_start"),
        ({"inference_start_timestep": 1000}, "inference_start_timestep"),
    ],
)
def test_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        DiffusionConfig(**kwargs)
