"""The prediction contract: PlannerOutput's keys, shape checks and the model's flat dict."""

from __future__ import annotations

import pytest
import torch

from navsim_gmf.model import outputs
from navsim_gmf.model.outputs import PlannerOutput

B, L, K, P = 2, 3, 4, 5


def plan(**replace) -> PlannerOutput:
    fields = dict(
        trajectory=torch.zeros(B, P, 3), mode_trajectories=torch.zeros(B, L, K, P, 3),
        mode_logits=torch.zeros(B, L, K), mode_anchors=torch.zeros(B, K, P, 2),
    )
    fields.update(replace)
    return PlannerOutput(**fields)


def test_public_key_names_are_pinned():
    # NAVSIM scores predictions["trajectory"]; the other names are read by users' tools.
    assert outputs.PLANNER_KEYS == ("trajectory", "mode_trajectories", "mode_logits", "mode_anchors")
    assert (outputs.AGENT_STATES_KEY, outputs.AGENT_LABELS_KEY, outputs.BEV_SEMANTIC_MAP_KEY) == (
        "agent_states", "agent_labels", "bev_semantic_map")


def test_round_trip_through_a_prediction_dict():
    original = plan(mode_logits=torch.arange(B * L * K, dtype=torch.float32).reshape(B, L, K))
    predictions = {**original.as_dict(), "agent_states": torch.zeros(B, 1, 5)}
    restored = PlannerOutput.from_predictions(predictions)
    for mine, theirs in zip(restored, original):
        assert mine is theirs
    assert torch.equal(restored.last_layer_logits, original.mode_logits[:, -1])
    assert restored.last_layer_modes.shape == (B, K, P, 3)


def test_missing_entries_are_named():
    predictions = plan().as_dict()
    del predictions["mode_anchors"]
    with pytest.raises(KeyError, match=r"lack the planner entries \['mode_anchors'\]"):
        PlannerOutput.from_predictions(predictions)


@pytest.mark.parametrize("field,bad,message", [
    ("trajectory", torch.zeros(B, P, 2), "trajectory must be"),
    ("mode_trajectories", torch.zeros(B, L, K, P + 1, 3), "mode_trajectories must be"),
    ("mode_logits", torch.zeros(B, L, K + 1), "mode_logits must be"),
    ("mode_anchors", torch.zeros(B, K, P, 3), "mode_anchors must be"),
])
def test_disagreeing_shapes_are_refused(field, bad, message):
    with pytest.raises(ValueError, match=message):
        PlannerOutput.from_predictions(plan(**{field: bad}).as_dict())
