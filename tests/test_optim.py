"""Learning-rate schedules: the paper's step schedule and DiffusionDrive's cosine."""

import pytest
import torch

from navsim_gmf.optim import OptimizerConfig, build_optimizers


def _lrs(config: OptimizerConfig, epochs: int):
    result = build_optimizers([torch.nn.Parameter(torch.zeros(1))], config)
    optimizer, scheduler = result["optimizer"], result["lr_scheduler"]["scheduler"]
    lrs = []
    for _ in range(epochs):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    return lrs


def test_paper_step_schedule():
    lrs = _lrs(OptimizerConfig(), 100)
    assert lrs[0] == pytest.approx(1e-4) and lrs[89] == pytest.approx(1e-4)
    assert lrs[90] == pytest.approx(1e-5) and lrs[99] == pytest.approx(1e-5)


def test_cosine_schedule_warms_up_and_decays_to_min():
    config = OptimizerConfig(schedule="cosine", lr=6e-4, max_epochs=10, warmup_epochs=2, min_lr=1e-6)
    lrs = _lrs(config, 11)
    # DiffusionDrive's WarmupCosLR: lr (e + 1) / warmup, so the last warm-up epoch is at the peak.
    assert lrs[0] == pytest.approx(3e-4) and lrs[1] == pytest.approx(6e-4) and lrs[2] == pytest.approx(6e-4)
    assert all(a >= b for a, b in zip(lrs[2:], lrs[3:]))
    assert lrs[10] == pytest.approx(1e-6)


def test_invalid_schedule_names_the_field():
    with pytest.raises(ValueError, match="optimizer.schedule"):
        OptimizerConfig(schedule="linear")
