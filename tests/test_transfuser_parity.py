"""Parity of the ``sa`` baseline with NAVSIM's own TransFuser (backbone, neck, agent and BEV heads).

NAVSIM's TransfuserModel, converted by ``convert_state_dict(..., "transfuser")`` and loaded into our
``histogram`` + ``sa`` agent, must give its BEV map, its fused BEV features and its agent boxes (its
MLP trajectory head has no counterpart: our planner is DiffusionDrive's). Runs on NAVSIM v1.1 and v2.
"""

from __future__ import annotations

import inspect

import pytest
import torch

tf_model = pytest.importorskip("navsim.agents.transfuser.transfuser_model")
tf_config = pytest.importorskip("navsim.agents.transfuser.transfuser_config")

from navsim_gmf.tools.ablations import DIFFUSIONDRIVE_ROW, ablation_config  # noqa: E402
from navsim_gmf.agent import GMFDriveAgent  # noqa: E402
from navsim_gmf.checkpoint import convert_state_dict  # noqa: E402

pytestmark = pytest.mark.navsim
BATCH = 2


@pytest.fixture(scope="module")
def transfuser():
    import timm

    original = timm.create_model
    timm.create_model = lambda name, pretrained=False, **kwargs: original(name, pretrained=False, **kwargs)
    try:
        config = tf_config.TransfuserConfig()
        torch.manual_seed(0)
        if "trajectory_sampling" in inspect.signature(tf_model.TransfuserModel.__init__).parameters:
            from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

            model = tf_model.TransfuserModel(TrajectorySampling(time_horizon=4, interval_length=0.5), config)
        else:
            model = tf_model.TransfuserModel(config)
    finally:
        timm.create_model = original
    return model.eval()


def test_sa_backbone_neck_and_heads_equal_navsim_transfuser(transfuser):
    converted = convert_state_dict(transfuser.state_dict(), "transfuser")
    agent = GMFDriveAgent(ablation_config(DIFFUSIONDRIVE_ROW, {"backbone": {"pretrained": False},
                                                                "use_builtin_anchors": True})).eval()
    result = agent.load_state_dict(converted, strict=False)
    assert result.unexpected_keys == []
    # Only the planner is left as built: TransFuser's backbone, neck and heads are all ours to load.
    assert all(key.startswith("model.planner.") for key in result.missing_keys)
    assert sum(1 for key in converted if "fusion_stages" in key and ".lidar_in." in key) == 2 * 4  # the 1x1 convs
    generator = torch.Generator().manual_seed(1)
    features = {
        "camera_feature": torch.rand(BATCH, 3, 256, 1024, generator=generator),
        "lidar_feature": (torch.rand(BATCH, 1, 256, 256, generator=generator) > 0.9).float(),
        "status_feature": torch.randn(BATCH, 8, generator=generator),
    }
    with torch.no_grad():
        theirs = transfuser(features)
        ours = agent(features)
        their_upscale, their_bev, _ = transfuser._backbone(features["camera_feature"], features["lidar_feature"])
        backbone = agent.model.backbone(features["camera_feature"], features["lidar_feature"])
    torch.testing.assert_close(backbone.bev_feature, their_bev, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(backbone.bev_feature_upscale, their_upscale, rtol=1e-4, atol=1e-4)
    for key in ("bev_semantic_map", "agent_states", "agent_labels"):
        torch.testing.assert_close(ours[key], theirs[key], rtol=1e-4, atol=1e-4, msg=key)


def test_transfuser_checkpoint_keys_outside_the_planner_are_all_mapped(transfuser):
    prefixed = {f"agent._transfuser_model.{k}": v for k, v in transfuser.state_dict().items()}
    converted = convert_state_dict(prefixed, "transfuser")
    assert not any(key.startswith("model.planner.") for key in converted)
    with pytest.raises(ValueError, match="no counterpart"):
        convert_state_dict(prefixed, "diffusiondrive")  # TransFuser's MLP trajectory head is not ours
