"""GMF-Drive inside real, unmodified NAVSIM (v1.1 and v2): base class, Hydra, Lightning, scoring input.

Skipped without NAVSIM. Run in the NAVSIM venv (docs/navsim_smoke.md):
    PYTHONPATH=$NAVSIM_V11:. $NAVSIM_PY -m pytest tests/test_agent_navsim.py -q
    PYTHONPATH=$NAVSIM_MAIN:. $NAVSIM_PY -m pytest tests/test_agent_navsim.py -q
Everything runs on a one-log synthetic split (navsim_gmf.tools.synth) read by NAVSIM's own SceneLoader,
Dataset and map API, plus one hand-built full-resolution AgentInput.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any, List

import numpy as np
import pytest
import torch

pytest.importorskip("navsim")
navsim_dataclasses = pytest.importorskip("navsim.common.dataclasses")

from hydra import compose, initialize_config_module  # noqa: E402
from hydra.core.global_hydra import GlobalHydra  # noqa: E402
from hydra.utils import instantiate  # noqa: E402

from navsim_gmf import navsim_api  # noqa: E402
from navsim_gmf.agent import GMFDriveAgent  # noqa: E402
from navsim_gmf.tools.presets import preset  # noqa: E402
from navsim_gmf.tools.smoke import preset_overrides  # noqa: E402

pytestmark = pytest.mark.navsim

if not navsim_api.NAVSIM_AVAILABLE:  # installed but broken: say why instead of testing stand-ins
    pytest.skip(f"navsim is installed but does not import: {navsim_api.NAVSIM_IMPORT_ERROR}", allow_module_level=True)

from navsim.agents.abstract_agent import AbstractAgent  # noqa: E402
from navsim.common.dataloader import SceneLoader  # noqa: E402
from navsim.planning.training.agent_lightning_module import AgentLightningModule  # noqa: E402
from navsim.planning.training.dataset import Dataset  # noqa: E402

TRAINING_CONFIG_MODULE = "navsim.planning.script.config.training"
TRAINING_CONFIG_NAME = "default_training"
SPLIT = "mini"
# One log, 16 frames at 2 Hz, scenes every frame: 3 scenes of 4 history + 10 future frames.
NUM_FRAMES = 16
SCENE_STRIDE = 1
NUM_HISTORY, NUM_FUTURE = 4, 10
SYNTH_SEED = 3
SYNTH_IMAGE_SIZE = (72, 128)  # (H, W): tiny JPEGs; the builder resizes to the preset's 64 x 256
FULL_IMAGE_SIZE = (1080, 1920)  # NAVSIM's camera resolution, for the hand-built AgentInput
NUM_FULL_LIDAR_POINTS = 20_000
LIDAR_ROWS = 6
NUM_POSES, POSE_DIMS, INTERVAL_S = 8, 3, 0.5
TRAIN_STEPS = 2
STRAIGHT_COMMAND = np.array([0, 1, 0, 0])


def small_overrides() -> List[str]:
    return preset_overrides("small_cpu", builtin_anchors=True)


def scene_loader(split, sensor_config) -> Any:
    """NAVSIM's SceneLoader on the split; the sensor-path keyword is the one API that differs."""
    scene_filter = navsim_dataclasses.SceneFilter(
        num_history_frames=NUM_HISTORY, num_future_frames=NUM_FUTURE, frame_interval=SCENE_STRIDE
    )
    parameters = inspect.signature(SceneLoader.__init__).parameters
    sensor_keyword = "original_sensor_path" if "original_sensor_path" in parameters else "sensor_blobs_path"
    return SceneLoader(
        data_path=split.logs_path, scene_filter=scene_filter, sensor_config=sensor_config,
        **{sensor_keyword: split.sensor_blobs_path},
    )


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    synth = pytest.importorskip("navsim_gmf.tools.synth")
    root = tmp_path_factory.mktemp("navsim_split")
    info = synth.generate_split(root, split=SPLIT, num_logs=1, frames_per_log=NUM_FRAMES, seed=SYNTH_SEED,
                                image_size=SYNTH_IMAGE_SIZE)
    # navsim.common.dataclasses reads NUPLAN_MAPS_ROOT once at import: point its copy at our maps.
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("NUPLAN_MAPS_ROOT", str(info.maps_root))
        patch.setenv("NUPLAN_MAP_VERSION", "nuplan-maps-v1.0")
        patch.setattr(navsim_dataclasses, "NUPLAN_MAPS_ROOT", str(info.maps_root))
        yield info


@pytest.fixture(scope="module")
def hydra_training_config(tmp_path_factory):
    """NAVSIM's own default_training, with agent=gmf_drive found through our SearchPathPlugin."""
    root = tmp_path_factory.mktemp("navsim_exp")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("NAVSIM_EXP_ROOT", str(root))
        patch.setenv("OPENSCENE_DATA_ROOT", str(root))
        GlobalHydra.instance().clear()
        try:
            with initialize_config_module(config_module=TRAINING_CONFIG_MODULE, version_base=None):
                yield lambda overrides: compose(TRAINING_CONFIG_NAME, overrides=overrides)
        finally:
            GlobalHydra.instance().clear()


@pytest.fixture(scope="module")
def hydra_agent(hydra_training_config):
    cfg = hydra_training_config(
        ["agent=gmf_drive", f"train_test_split={SPLIT}", "experiment_name=test", *small_overrides()]
    )
    torch.manual_seed(0)
    return instantiate(cfg.agent)


def full_resolution_agent_input(seed: int = 0) -> Any:
    """An AgentInput built from NAVSIM's dataclasses: 1080 x 1920 cameras, a (6, N) LiDAR cloud."""
    rng = np.random.default_rng(seed)
    height, width = FULL_IMAGE_SIZE

    def camera(requested: bool) -> Any:
        if not requested:
            return navsim_dataclasses.Camera()
        return navsim_dataclasses.Camera(
            image=rng.integers(0, 256, (height, width, 3), dtype=np.uint8),
            sensor2lidar_rotation=np.eye(3), sensor2lidar_translation=np.zeros(3),
            intrinsics=np.array([[1545.0, 0, width / 2], [0, 1545.0, height / 2], [0, 0, 1]]),
            distortion=np.zeros(5),
        )

    points = np.zeros((LIDAR_ROWS, NUM_FULL_LIDAR_POINTS), np.float32)
    points[0:2] = rng.uniform(-40, 40, (2, NUM_FULL_LIDAR_POINTS))
    points[2] = rng.uniform(-0.5, 3.0, NUM_FULL_LIDAR_POINTS)
    points[3] = rng.uniform(0, 255, NUM_FULL_LIDAR_POINTS)
    points[4] = rng.integers(0, 32, NUM_FULL_LIDAR_POINTS)
    statuses, cameras, lidars = [], [], []
    for frame in range(NUM_HISTORY):
        current = frame == NUM_HISTORY - 1
        statuses.append(navsim_dataclasses.EgoStatus(
            ego_pose=np.array([frame - NUM_HISTORY + 1.0, 0.0, 0.0], np.float32),
            ego_velocity=np.array([2.0, 0.0], np.float32), ego_acceleration=np.zeros(2, np.float32),
            driving_command=STRAIGHT_COMMAND,
        ))
        cameras.append(navsim_dataclasses.Cameras(**{
            name: camera(current and name in ("cam_l0", "cam_f0", "cam_r0")) for name in navsim_api.CAMERA_NAMES
        }))
        lidars.append(navsim_dataclasses.Lidar(points) if current else navsim_dataclasses.Lidar())
    return navsim_dataclasses.AgentInput(ego_statuses=statuses, cameras=cameras, lidars=lidars)


def assert_navsim_trajectory(trajectory: Any) -> None:
    assert type(trajectory) is navsim_dataclasses.Trajectory  # NAVSIM's own class, as its pickles need
    assert isinstance(trajectory.poses, np.ndarray)
    assert trajectory.poses.dtype == np.float32 and trajectory.poses.shape == (NUM_POSES, POSE_DIMS)
    assert np.isfinite(trajectory.poses).all()
    assert trajectory.trajectory_sampling.num_poses == NUM_POSES
    assert trajectory.trajectory_sampling.interval_length == pytest.approx(INTERVAL_S)


def test_agent_is_a_navsim_abstract_agent_of_the_detected_version(hydra_agent):
    assert isinstance(hydra_agent, AbstractAgent) and isinstance(hydra_agent, GMFDriveAgent)
    has_sampling = "trajectory_sampling" in inspect.signature(AbstractAgent.__init__).parameters
    assert navsim_api.NAVSIM_VERSION == (navsim_api.VERSION_V2 if has_sampling else navsim_api.VERSION_V1)
    assert type(hydra_agent.get_sensor_config()) is navsim_dataclasses.SensorConfig
    assert hydra_agent.get_sensor_config().get_sensors_at_iteration(NUM_HISTORY - 1) == [
        "cam_f0", "cam_l0", "cam_r0", "lidar_pc"
    ]


def test_hydra_composes_agent_inside_navsim_training_config(hydra_training_config, hydra_agent):
    # The preset's values came through NAVSIM's composed config into the instantiated agent.
    config = hydra_agent.config
    assert config.backbone.image_architecture == preset("small_cpu")["backbone"]["image_architecture"]
    assert config.features.camera.output_shape[1:] == tuple(preset("small_cpu")["features"]["camera"].values())
    assert config.use_builtin_anchors and hydra_agent.anchors_source == "builtin"
    assert config.backbone.fusion.variant == "gmf"
    # NAVSIM's own groups are still there next to ours, and ablation rows resolve the same way.
    cfg = hydra_training_config(["agent=gmf_drive_fusion_style_sa", f"train_test_split={SPLIT}", "experiment_name=t"])
    assert cfg.agent._target_ == "navsim_gmf.agent.GMFDriveAgent"
    assert cfg.agent.config.backbone.fusion.variant == "sa"
    assert cfg.train_test_split.data_split == SPLIT and "max_epochs" in cfg.trainer.params


def test_navsim_scene_loader_input_gives_a_navsim_trajectory(split, hydra_agent):
    loader = scene_loader(split, hydra_agent.get_sensor_config())
    assert len(loader) == NUM_FRAMES - NUM_HISTORY - NUM_FUTURE + 1
    agent_input = loader.get_agent_input_from_token(loader.tokens[0])
    first = hydra_agent.compute_trajectory(agent_input)
    assert_navsim_trajectory(first)
    # Inference noise is seeded: NAVSIM scoring the same token twice gets the same plan.
    np.testing.assert_array_equal(hydra_agent.compute_trajectory(agent_input).poses, first.poses)


def test_full_resolution_hand_built_agent_input(hydra_agent, monkeypatch, caplog):
    from navsim_gmf.agent import PlanningError

    agent_input = full_resolution_agent_input()
    assert_navsim_trajectory(hydra_agent.compute_trajectory(agent_input))
    agent_input.cameras[-1].cam_f0 = navsim_dataclasses.Camera()  # image None: not loaded
    # The default policy (fallback) plans constant velocity and logs the missing camera by name ...
    with caplog.at_level("ERROR", logger="navsim_gmf.agent"):
        assert_navsim_trajectory(hydra_agent.compute_trajectory(agent_input))
    assert "cam_f0" in caplog.text
    # ... and "raise" raises, naming it.
    monkeypatch.setattr(hydra_agent.config, "plan_failure_policy", "raise")
    with pytest.raises(PlanningError, match="cam_f0"):
        hydra_agent.compute_trajectory(agent_input)


def test_lightning_module_fits_two_steps_on_navsim_dataset(split, hydra_agent, tmp_path):
    pl = pytest.importorskip("pytorch_lightning")
    loader = scene_loader(split, hydra_agent.get_sensor_config())
    dataset = Dataset(loader, hydra_agent.get_feature_builders(), hydra_agent.get_target_builders())
    features, targets = dataset[0]
    assert set(features) == {"camera_feature", "lidar_feature", "status_feature"}
    assert {"trajectory", "agent_states", "agent_labels", "bev_semantic_map"} <= set(targets)
    before = [p.detach().clone() for p in hydra_agent.parameters()]
    module = AgentLightningModule(agent=hydra_agent)
    trainer = pl.Trainer(
        max_steps=TRAIN_STEPS, accelerator="cpu", devices=1, precision="32-true", logger=False,
        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        num_sanity_val_steps=0, limit_val_batches=0, default_root_dir=str(tmp_path),
        callbacks=hydra_agent.get_training_callbacks(),
    )
    trainer.fit(module, train_dataloaders=torch.utils.data.DataLoader(dataset, batch_size=1, shuffle=False))
    assert trainer.global_step == TRAIN_STEPS
    losses = {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("train/loss")}
    assert losses and all(np.isfinite(v) for v in losses.values()), trainer.callback_metrics
    changed = [not torch.equal(b, p.detach()) for b, p in zip(before, hydra_agent.parameters())]
    assert any(changed)


def test_v2_trajectory_sampling_reaches_the_base_class(small_agent_config):
    if navsim_api.NAVSIM_VERSION != navsim_api.VERSION_V2:
        pytest.skip("AbstractAgent(trajectory_sampling) is NAVSIM v2 API; this NAVSIM is v1.1")
    sampling = navsim_api.TrajectorySampling(time_horizon=NUM_POSES * INTERVAL_S, interval_length=INTERVAL_S)
    agent = GMFDriveAgent(small_agent_config(), trajectory_sampling=sampling)
    assert agent._trajectory_sampling is sampling
    trajectory = agent.compute_trajectory(full_resolution_agent_input(seed=1))
    assert_navsim_trajectory(trajectory)
    assert trajectory.trajectory_sampling is sampling
    with pytest.raises(ValueError, match="planner.num_poses"):
        GMFDriveAgent(small_agent_config(), trajectory_sampling=navsim_api.TrajectorySampling(num_poses=10, interval_length=0.1))


def test_v1_trajectory_uses_navsim_default_sampling(small_agent_config):
    if navsim_api.NAVSIM_VERSION != navsim_api.VERSION_V1:
        pytest.skip("AbstractAgent() without trajectory_sampling is NAVSIM v1.1 API; this NAVSIM is v2")
    assert "trajectory_sampling" not in inspect.signature(AbstractAgent.__init__).parameters
    agent = GMFDriveAgent(small_agent_config())  # v1.1 scripts construct it without a sampling
    trajectory = agent.compute_trajectory(full_resolution_agent_input(seed=1))
    assert_navsim_trajectory(trajectory)
    default = navsim_dataclasses.Trajectory(np.zeros((NUM_POSES, POSE_DIMS), np.float32)).trajectory_sampling
    assert trajectory.trajectory_sampling.time_horizon == default.time_horizon


# NAVSIM script -> (its Hydra config module, config name), as each script's CONFIG_PATH / CONFIG_NAME say.
SCRIPT_CONFIGS = {
    "run_dataset_caching.py": ("training", "default_training"),
    "run_training.py": ("training", "default_training"),
    "run_metric_caching.py": ("metric_caching", "default_metric_caching"),
    "run_pdm_score.py": ("pdm_scoring", "default_run_pdm_score"),
    "run_pdm_score_one_stage.py": ("pdm_scoring", "default_run_pdm_score"),
    "run_create_submission_pickle.py": ("pdm_scoring", "default_run_create_submission_pickle"),
}
CONFIG_PACKAGE = "navsim.planning.script.config"


def test_smoke_command_lines_compose_in_navsim_hydra_configs(tmp_path, monkeypatch):
    smoke = pytest.importorskip("navsim_gmf.tools.smoke")
    monkeypatch.setenv("NAVSIM_EXP_ROOT", str(tmp_path))
    monkeypatch.setenv("OPENSCENE_DATA_ROOT", str(tmp_path))
    package = smoke.locate_navsim(None)
    version = smoke.navsim_version(package)
    assert version == navsim_api.NAVSIM_VERSION
    paths = smoke.SmokePaths(tmp_path)
    steps = smoke.build_steps(smoke.SmokeConfig(out=tmp_path), paths, package, version)
    assert [Path(step.argv[1]).name for step in steps][-1] == "run_create_submission_pickle.py"
    for step in steps:
        script = Path(step.argv[1])
        assert script.is_file(), script
        module, name = SCRIPT_CONFIGS[script.name]
        GlobalHydra.instance().clear()
        try:
            with initialize_config_module(config_module=f"{CONFIG_PACKAGE}.{module}", version_base=None):
                cfg = compose(name, overrides=step.argv[2:])
        finally:
            GlobalHydra.instance().clear()
        assert cfg.train_test_split.data_split == smoke.SPLIT
        assert cfg.worker._target_.endswith("Sequential")
        if "agent=gmf_drive" in step.argv:
            assert cfg.agent._target_ == "navsim_gmf.agent.GMFDriveAgent"
            assert cfg.agent.config.use_builtin_anchors is True
        if step.name.startswith("pdm_") or step.name in ("metric_caching", "submission"):
            assert cfg.train_test_split.scene_filter.frame_interval == smoke.SCORING_FRAME_INTERVAL
        if step.name == "training":
            assert cfg.trainer.params.accelerator == "cpu" and list(cfg.val_logs) == smoke.log_names(
                smoke.SmokeConfig(out=tmp_path))[-1:]


def test_anchors_from_a_split_through_navsim_scene_loader(split, tmp_path):
    from navsim_gmf.tools.cli import main
    from navsim_gmf.model.planner.anchors import load_anchors

    trajectories = navsim_api.split_future_trajectories("mini", split.logs_path)
    assert trajectories.ndim == 3 and trajectories.shape[1:] == (8, 3)
    assert np.all(trajectories[:, -1, 0] > trajectories[:, 0, 0] - 1e-3)  # the expert drives forward
    out = tmp_path / "anchors.npy"
    assert main(["anchors", "--split", "mini", "--data-path", str(split.logs_path), "--out", str(out),
                 "--modes", "1"]) == 0  # the mini filter cuts one scene from this log
    assert load_anchors(out).shape == (1, 8, 2)
