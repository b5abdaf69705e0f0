"""Lightning callbacks the agent hands to NAVSIM's trainer (``get_training_callbacks``).

NAVSIM's ``AgentLightningModule`` logs only the scalar returned by ``compute_loss``; the agent keeps
the loss components of its last call, and :class:`LossComponentsLogger` logs them beside it.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping

import pytorch_lightning as pl
import torch


class LossComponentsLogger(pl.Callback):
    """Logs ``pl_module.agent.last_loss_components`` as ``train/<name>`` and ``val/<name>``."""

    def __init__(self, attribute: str = "last_loss_components") -> None:
        super().__init__()
        self.attribute = attribute

    def _components(self, pl_module: pl.LightningModule) -> Mapping[str, torch.Tensor]:
        agent = getattr(pl_module, "agent", pl_module)
        return getattr(agent, self.attribute, None) or {}

    def _log(self, pl_module: pl.LightningModule, prefix: str, batch: Any) -> None:
        batch_size = _batch_size(batch)
        for name, value in self._components(pl_module).items():
            pl_module.log(
                f"{prefix}/{name}", value.detach().float(), on_step=prefix == "train", on_epoch=True,
                batch_size=batch_size, sync_dist=prefix == "val",
            )

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:  # noqa: D102
        self._log(pl_module, "train", batch)

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:  # noqa: D102
        self._log(pl_module, "val", batch)


def _batch_size(batch: Any) -> int:
    # NAVSIM's batches are (features, targets) dicts of batched tensors.
    features: Dict[str, torch.Tensor] = batch[0] if isinstance(batch, (tuple, list)) else batch
    for value in features.values():
        if isinstance(value, torch.Tensor):
            return int(value.shape[0])
    return 1
