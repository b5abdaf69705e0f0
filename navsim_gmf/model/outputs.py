"""What the network returns: the prediction keys, and the planner's typed output.

``GMFDriveModel.forward`` returns a flat ``Dict[str, Tensor]`` because NAVSIM's agent contract
(``AbstractAgent.forward`` / ``compute_loss``) and Lightning pass dicts around; every reader of that
dict (losses, callbacks, the visualisation, the demo, the memorisation check, benchmarks) names the
entries with the constants below and reads the planner's part through :class:`PlannerOutput`, which
checks that the entries are there and agree in shape.

Shapes: B batch, L decoder layers, K modes (anchors), P poses, A agent slots.

    trajectory          (B, P, 3)        x, y (m), heading (rad): the plan NAVSIM scores
    mode_trajectories   (B, L, K, P, 3)  every decoder layer's every mode (layer -1 is the output)
    mode_logits         (B, L, K)        mode classification logits per layer
    mode_anchors        (B, K, P, 2)     the anchors (m), which the loss needs for the positive mode
    agent_states        (B, A, 5)        x, y, heading, length, width of each agent slot
    agent_labels        (B, A)           agent-presence logits
    bev_semantic_map    (B, C, H, W)     BEV semantic logits at the target's resolution

The auxiliary heads' keys equal the names of the targets they are trained against
(``features.builders``), TransFuser's convention; the loss pairs them by these constants.
"""

from __future__ import annotations

from typing import Dict, Mapping, NamedTuple

import torch

from navsim_gmf.geometry import POSE_DIMS, XY_DIMS

TRAJECTORY_KEY = "trajectory"
MODE_TRAJECTORIES_KEY = "mode_trajectories"
MODE_LOGITS_KEY = "mode_logits"
MODE_ANCHORS_KEY = "mode_anchors"
AGENT_STATES_KEY = "agent_states"
AGENT_LABELS_KEY = "agent_labels"
BEV_SEMANTIC_MAP_KEY = "bev_semantic_map"

PLANNER_KEYS = (TRAJECTORY_KEY, MODE_TRAJECTORIES_KEY, MODE_LOGITS_KEY, MODE_ANCHORS_KEY)


class PlannerOutput(NamedTuple):
    """The planner's contract (module docstring for the shapes)."""

    trajectory: torch.Tensor
    mode_trajectories: torch.Tensor
    mode_logits: torch.Tensor
    mode_anchors: torch.Tensor

    def as_dict(self) -> Dict[str, torch.Tensor]:
        """The entries under their prediction keys."""
        return dict(zip(PLANNER_KEYS, self))

    @property
    def last_layer_modes(self) -> torch.Tensor:
        """(B, K, P, 3) the modes the plan is chosen from."""
        return self.mode_trajectories[:, -1]

    @property
    def last_layer_logits(self) -> torch.Tensor:
        """(B, K) the scores the plan is chosen by."""
        return self.mode_logits[:, -1]

    @classmethod
    def from_predictions(cls, predictions: Mapping[str, torch.Tensor]) -> "PlannerOutput":
        """The planner's entries of a prediction dict, checked for presence and agreeing shapes."""
        missing = [key for key in PLANNER_KEYS if key not in predictions]
        if missing:
            raise KeyError(f"predictions lack the planner entries {missing} (present: {sorted(predictions)})")
        output = cls(*(predictions[key] for key in PLANNER_KEYS))
        output.check()
        return output

    def check(self) -> None:
        """Raise ValueError when the entries disagree with each other's shapes."""
        trajectory, modes, logits, anchors = self
        if trajectory.dim() != 3 or trajectory.shape[-1] != POSE_DIMS:
            raise ValueError(f"{TRAJECTORY_KEY} must be (B, P, {POSE_DIMS}), got {tuple(trajectory.shape)}")
        batch, poses = trajectory.shape[:2]
        if modes.dim() != 5 or modes.shape[0] != batch or modes.shape[3:] != (poses, POSE_DIMS):
            raise ValueError(
                f"{MODE_TRAJECTORIES_KEY} must be (B={batch}, L, K, P={poses}, {POSE_DIMS}), got {tuple(modes.shape)}"
            )
        if logits.shape != modes.shape[:3]:
            raise ValueError(f"{MODE_LOGITS_KEY} must be (B, L, K) = {tuple(modes.shape[:3])}, got {tuple(logits.shape)}")
        expected_anchors = (batch, modes.shape[2], poses, XY_DIMS)
        if tuple(anchors.shape) != expected_anchors:
            raise ValueError(f"{MODE_ANCHORS_KEY} must be (B, K, P, {XY_DIMS}) = {expected_anchors}, got {tuple(anchors.shape)}")


__all__ = [
    "AGENT_LABELS_KEY",
    "AGENT_STATES_KEY",
    "BEV_SEMANTIC_MAP_KEY",
    "MODE_ANCHORS_KEY",
    "MODE_LOGITS_KEY",
    "MODE_TRAJECTORIES_KEY",
    "PLANNER_KEYS",
    "PlannerOutput",
    "TRAJECTORY_KEY",
]
