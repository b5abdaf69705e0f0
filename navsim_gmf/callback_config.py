"""Configuration of the agent's training callbacks (:mod:`navsim_gmf.callbacks`).

Kept apart from the callbacks, which subclass Lightning's ``Callback``, so that
:class:`navsim_gmf.config.GMFDriveConfig` can hold it without importing pytorch_lightning.
"""

from __future__ import annotations

from dataclasses import dataclass

from navsim_gmf.common.validation import reject_non_finite


@dataclass
class VisualizationConfig:
    """The validation pictures the agent's training callbacks draw (:class:`navsim_gmf.callbacks.VisualizationCallback`)."""

    # Draw validation samples at the end of validation epochs (rank 0 only, beside the logger's files),
    # as NAVSIM's TransFuser agent does with its own callback. false: no pictures, no matplotlib work.
    enabled: bool = True
    # Samples drawn per validation epoch (the first ones of the first validation batch).
    num_samples: int = 1
    # Draw only when current_epoch % every_n_epochs == 0.
    every_n_epochs: int = 1

    def __post_init__(self) -> None:
        reject_non_finite(self)
        for name in ("num_samples", "every_n_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"visualization.{name} must be >= 1, got {getattr(self, name)}")
