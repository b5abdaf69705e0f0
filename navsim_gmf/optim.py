"""Optimiser and learning-rate schedule of the agent (``AbstractAgent.get_optimizers``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, Iterable, List

import torch

from navsim_gmf.common.validation import reject_non_finite

SCHEDULES = ("step", "cosine", "constant")


@dataclass
class OptimizerConfig:
    """AdamW with one of three epoch-wise schedules.

    The default is the paper's: AdamW, lr 1e-4, reduced 10x after epoch 90 of 100 (batch 64 total).
    ``cosine`` is DiffusionDrive's: linear warm-up, then cosine decay to ``min_lr``.
    """

    lr: float = 1e-4  # paper: 1e-4 at a total batch of 64
    weight_decay: float = 1e-4  # DiffusionDrive's AdamW weight decay
    betas: List[float] = field(default_factory=lambda: [0.9, 0.999])  # AdamW defaults
    schedule: str = "step"  # one of SCHEDULES
    step_milestones: List[int] = field(default_factory=lambda: [90])  # paper: x0.1 after epoch 90
    step_gamma: float = 0.1  # paper: "reduced 10x"
    max_epochs: int = 100  # cosine horizon; NAVSIM's default trainer runs 100 epochs
    warmup_epochs: int = 3  # cosine only: DiffusionDrive warms up for 3 epochs
    min_lr: float = 1e-6  # cosine only: DiffusionDrive decays to 1e-6

    def __post_init__(self) -> None:
        reject_non_finite(self)
        if self.schedule not in SCHEDULES:
            raise ValueError(f"optimizer.schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.lr <= 0:
            raise ValueError(f"optimizer.lr must be positive, got {self.lr}")
        if len(self.betas) != 2:
            raise ValueError(f"optimizer.betas must have two values, got {self.betas}")
        if self.schedule == "cosine" and not 0 <= self.warmup_epochs < self.max_epochs:
            raise ValueError("optimizer.warmup_epochs must lie in [0, max_epochs) for the cosine schedule")


def _cosine_factor(config: OptimizerConfig, epoch: int) -> float:
    # DiffusionDrive's WarmupCosLR: lr (e + 1) / warmup for the first epochs, so the last warm-up
    # epoch already runs at the peak.
    if epoch < config.warmup_epochs:
        return (epoch + 1) / config.warmup_epochs
    progress = min(1.0, (epoch - config.warmup_epochs) / max(1, config.max_epochs - config.warmup_epochs))
    floor = config.min_lr / config.lr
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def build_optimizers(parameters: Iterable[torch.nn.Parameter], config: OptimizerConfig) -> Dict[str, object]:
    """``{"optimizer", "lr_scheduler"}`` as Lightning (and NAVSIM's AgentLightningModule) expect."""
    optimizer = torch.optim.AdamW(
        [p for p in parameters if p.requires_grad],
        lr=config.lr,
        weight_decay=config.weight_decay,
        betas=tuple(config.betas),
    )
    if config.schedule == "step":
        scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, config.step_milestones, config.step_gamma)
    elif config.schedule == "cosine":
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda epoch: _cosine_factor(config, epoch))
    else:
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda epoch: 1.0)
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}
