"""Parity with hustvl/DiffusionDrive's own code (its NAVSIM fork on the path, as its users install it).

Skipped unless ``navsim.agents.diffusiondrive`` imports. Run by hand against a DiffusionDrive tree:

    PYTHONPATH=$PWD:/path/to/DiffusionDrive python -m pytest -m diffusiondrive tests -q

A randomly initialised DiffusionDrive, converted by :func:`navsim_gmf.checkpoint.convert_state_dict`
and loaded strictly into ``agent=gmf_drive_diffusiondrive``, must give its eval outputs and its
train-mode loss; our histogram builders must give its features.
"""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np
import pytest
import torch

dd_model = pytest.importorskip("navsim.agents.diffusiondrive.transfuser_model_v2")
dd_config = pytest.importorskip("navsim.agents.diffusiondrive.transfuser_config")
dd_loss = pytest.importorskip("navsim.agents.diffusiondrive.transfuser_loss")
dd_features = pytest.importorskip("navsim.agents.diffusiondrive.transfuser_features")
navsim_dataclasses = pytest.importorskip("navsim.common.dataclasses")

from navsim_gmf.tools.ablations import DIFFUSIONDRIVE_ROW, ablation_config  # noqa: E402
from navsim_gmf.agent import GMFDriveAgent  # noqa: E402
from navsim_gmf.checkpoint import convert_state_dict, import_checkpoint  # noqa: E402
from navsim_gmf.features.builders import GMFFeatureBuilder  # noqa: E402
from navsim_gmf.features.storage import decode_features, transfuser_layout  # noqa: E402

pytestmark = pytest.mark.diffusiondrive

BATCH = 2
NUM_MODES, NUM_POSES = 20, 8
# Every output is float32 arithmetic in a different order; agent boxes reach +-32 m.
ATOL = 1e-4


@contextlib.contextmanager
def _no_pretrained_download():
    """DiffusionDrive's backbone asks timm for ImageNet weights (then for a file of its author's
    machine); build it from scratch instead, as ours is here."""
    import timm

    original = timm.create_model

    def create(name, pretrained=False, **kwargs):
        kwargs.pop("pretrained_cfg_overlay", None)
        return original(name, pretrained=False, **kwargs)

    timm.create_model = create
    try:
        yield
    finally:
        timm.create_model = original


@pytest.fixture(scope="module")
def diffusiondrive(tmp_path_factory):
    rng = np.random.default_rng(0)
    steps = rng.uniform(0.5, 3.0, (NUM_MODES, NUM_POSES, 1)) * np.array([1.0, 0.1])
    anchors = np.cumsum(steps, axis=1).astype(np.float32)
    path = tmp_path_factory.mktemp("dd") / "anchors.npy"
    np.save(path, anchors)
    config = dd_config.TransfuserConfig(plan_anchor_path=str(path))
    torch.manual_seed(0)
    with _no_pretrained_download():
        model = dd_model.V2TransfuserModel(config)
    return config, model


def _ours(state_dict):
    config = ablation_config(
        DIFFUSIONDRIVE_ROW,
        {"backbone": {"pretrained": False}, "planner": {"diffusion": {"inference_noise_seed": -1}},
         "use_builtin_anchors": True},
    )
    agent = GMFDriveAgent(config)
    agent.load_state_dict(state_dict, strict=True)
    return agent


def _features(seed=1):
    generator = torch.Generator().manual_seed(seed)
    return {
        "camera_feature": torch.rand(BATCH, 3, 256, 1024, generator=generator),
        "lidar_feature": (torch.rand(BATCH, 1, 256, 256, generator=generator) > 0.9).float(),
        "status_feature": torch.randn(BATCH, 8, generator=generator),
    }


def _targets(seed=2, with_agents=True):
    generator = torch.Generator().manual_seed(seed)
    steps = torch.rand(BATCH, NUM_POSES, 3, generator=generator) * torch.tensor([3.0, 0.4, 0.05])
    return {
        "trajectory": torch.cumsum(steps, dim=1),
        "agent_states": torch.randn(BATCH, 30, 5, generator=generator) * 8.0,
        "agent_labels": (torch.rand(BATCH, 30, generator=generator) > 0.7) & with_agents,
        "bev_semantic_map": torch.randint(0, 7, (BATCH, 128, 256), generator=generator),
    }


def _separated_boxes(seed=6):
    """Box predictions on a 6 x 5 grid 10 m apart, so every matching cost is far from a tie."""
    generator = torch.Generator().manual_seed(seed)
    grid = torch.stack(torch.meshgrid(torch.arange(6.0), torch.arange(5.0), indexing="ij"), -1).reshape(30, 2)
    states = torch.randn(BATCH, 30, 5, generator=generator)
    states[..., :2] = (grid - 2.5) * 10.0
    return {"agent_states": states, "agent_labels": torch.randn(BATCH, 30, generator=generator)}


def _compare(theirs, ours, keys=("trajectory", "bev_semantic_map", "agent_states", "agent_labels")):
    for key in keys:
        torch.testing.assert_close(ours[key], theirs[key], rtol=1e-4, atol=ATOL, msg=key)


def test_converted_weights_give_diffusiondrives_eval_outputs(diffusiondrive):
    config, model = diffusiondrive
    ours = _ours(convert_state_dict(model.state_dict(), "diffusiondrive"))
    model.eval()
    ours.eval()
    features = _features()
    with torch.no_grad():
        torch.manual_seed(5)
        theirs = model(features)
        torch.manual_seed(5)
        mine = ours(features)
    _compare(theirs, mine)
    assert torch.equal(ours.model.planner.anchors, model._trajectory_head.plan_anchor)


def test_train_mode_total_loss_equals_transfuser_loss_with_dropout_off(diffusiondrive):
    """The whole train-mode pass and loss. The boxes of an untrained network sit almost on top of each
    other, so with labelled agents the Hungarian matching has near-ties that float rounding flips
    (and a flip moves the box loss through heading and size, which the matching cost ignores): the
    total is compared on a scene without agents, and the agent loss on labelled agents with
    well-separated boxes, the other predictions the network's."""
    config, model = diffusiondrive
    ours = _ours(convert_state_dict(model.state_dict(), "diffusiondrive"))
    features = _features(3)
    for network in (model, ours):
        network.train()
        for module in network.modules():
            if isinstance(module, torch.nn.Dropout):
                module.eval()
    for with_agents in (False, True):
        targets = _targets(with_agents=with_agents)
        torch.manual_seed(7)
        predictions = model(features, targets)
        theirs = dd_loss.transfuser_loss(targets, predictions, config)
        torch.manual_seed(7)
        mine = ours(features)
        _compare(predictions, mine)
        total = ours.compute_loss(features, targets, mine)
        parts = ours.last_loss_components
        torch.testing.assert_close(12.0 * parts["trajectory"], theirs["trajectory_loss"], rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(14.0 * parts["bev_semantic"], theirs["bev_semantic_loss"], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(10.0 * parts["agent_class"], theirs["agent_class_loss"], rtol=1e-5, atol=1e-5)
        if not with_agents:
            torch.testing.assert_close(total, theirs["loss"], rtol=1e-5, atol=1e-4)
            continue
        boxes = _separated_boxes()
        theirs = dd_loss.transfuser_loss(targets, dict(predictions, **boxes), config)
        total = ours.compute_loss(features, targets, dict(mine, **boxes))
        torch.testing.assert_close(total, theirs["loss"], rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(ours.last_loss_components["agent_box"], theirs["agent_box_loss"], rtol=1e-5, atol=1e-5)


def test_imported_lightning_checkpoint_loads_strictly_through_the_agent(diffusiondrive, tmp_path):
    """The route a user takes: DiffusionDrive's Lightning checkpoint -> navsim-gmf import-checkpoint ->
    agent=gmf_drive_diffusiondrive agent.checkpoint_path=converted.safetensors."""
    _, model = diffusiondrive
    source = tmp_path / "diffusiondrive.ckpt"
    torch.save({"state_dict": {f"agent._transfuser_model.{k}": v for k, v in model.state_dict().items()}}, source)
    converted = tmp_path / "diffusiondrive.safetensors"
    assert import_checkpoint(source, converted, "diffusiondrive") == len(GMFDriveAgent(
        ablation_config(DIFFUSIONDRIVE_ROW, {"backbone": {"pretrained": False}, "use_builtin_anchors": True})
    ).state_dict())
    config = ablation_config(
        DIFFUSIONDRIVE_ROW, {"backbone": {"pretrained": False}, "planner": {"diffusion": {"inference_noise_seed": -1}}}
    )
    agent = GMFDriveAgent(config, checkpoint_path=str(converted))
    agent.initialize()
    model.eval()
    agent.eval()
    features = _features(4)
    with torch.no_grad():
        torch.manual_seed(9)
        theirs = model(features)
        torch.manual_seed(9)
        _compare(theirs, agent(features))


def test_gmf_drive_warm_starts_from_diffusiondrive(diffusiondrive, tmp_path):
    _, model = diffusiondrive
    converted = tmp_path / "dd.safetensors"
    torch.save({"state_dict": {f"agent._transfuser_model.{k}": v for k, v in model.state_dict().items()}},
               tmp_path / "dd.ckpt")
    import_checkpoint(tmp_path / "dd.ckpt", converted, "diffusiondrive")
    agent = GMFDriveAgent({"backbone": {"pretrained": False}, "init_from": str(converted)})
    ours = agent.state_dict()
    reference = convert_state_dict(model.state_dict(), "diffusiondrive")
    for key in ("model.backbone.image_encoder.layer3.0.conv1.weight", "model.neck.query_embedding",
                "model.planner.layers.1.cls_head.6.bias", "model.planner.anchors"):
        assert torch.equal(ours[key], reference[key]), key
    # The 14-channel LiDAR stem cannot take the histogram's 1-channel weights; GM-Fusion starts fresh.
    assert not torch.equal(ours["model.backbone.lidar_encoder.conv1.weight"][:, :1],
                           reference["model.backbone.lidar_encoder.conv1.weight"])
    assert agent.anchors_source == "checkpoint"


def _agent_input(seed=11):
    rng = np.random.default_rng(seed)
    cameras, lidars, statuses = [], [], []
    names = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
    for frame in range(4):
        current = frame == 3
        cameras.append(navsim_dataclasses.Cameras(**{
            name: navsim_dataclasses.Camera(
                image=rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8)
                if current and name in ("cam_l0", "cam_f0", "cam_r0") else None
            )
            for name in names
        }))
        cloud = np.zeros((6, 5000), np.float32)
        cloud[:2] = rng.uniform(-40, 40, (2, 5000))
        cloud[2] = rng.uniform(-1.0, 3.0, 5000)
        lidars.append(navsim_dataclasses.Lidar(cloud if current else None))
        statuses.append(navsim_dataclasses.EgoStatus(
            ego_pose=rng.normal(size=3), ego_velocity=rng.normal(size=2).astype(np.float32),
            ego_acceleration=rng.normal(size=2).astype(np.float32), driving_command=np.array([0, 0, 1, 0]),
        ))
    return navsim_dataclasses.AgentInput(ego_statuses=statuses, cameras=cameras, lidars=lidars)


def test_histogram_builders_give_diffusiondrives_features(diffusiondrive):
    config, _ = diffusiondrive
    agent_input = _agent_input()
    theirs = dd_features.TransfuserFeatureBuilder(config).compute_features(agent_input)
    features = ablation_config(DIFFUSIONDRIVE_ROW).features
    layout = dataclasses.replace(features, storage=transfuser_layout())
    ours = GMFFeatureBuilder(layout).compute_features(agent_input)
    assert set(ours) == set(theirs)
    for key in theirs:
        np.testing.assert_array_equal(ours[key].numpy(), theirs[key].numpy(), err_msg=key)
    # The default cache storage decodes to the same camera and to float16-rounded LiDAR.
    stored = decode_features(GMFFeatureBuilder(features).compute_features(agent_input))
    np.testing.assert_array_equal(stored["camera_feature"].numpy(), theirs["camera_feature"].numpy())
    np.testing.assert_array_equal(stored["lidar_feature"].numpy(), theirs["lidar_feature"].numpy().astype(np.float16))


def test_seeded_training_pass_with_dropout_draws_diffusiondrives_masks(diffusiondrive):
    """Dropout on: the same seed gives the same masks (the same draws in the same order and memory
    layout), so one seeded training pass gives DiffusionDrive's loss exactly."""
    config, model = diffusiondrive
    ours = _ours(convert_state_dict(model.state_dict(), "diffusiondrive"))
    features, targets = _features(5), _targets(with_agents=False)
    model.train()
    ours.train()
    torch.manual_seed(21)
    theirs = dd_loss.transfuser_loss(targets, model(features, targets), config)["loss"]
    torch.manual_seed(21)
    mine = ours.compute_loss(features, targets, ours(features))
    torch.testing.assert_close(mine, theirs, rtol=1e-5, atol=1e-4)
