"""``GMFDriveConfig``: the agent's whole configuration, composed of one dataclass per component.

Each component's dataclass lives beside its code (``PillarConfig`` in ``features/pillars.py``,
``BackboneConfig`` in ``model/backbone.py``, ...). This module only composes them, checks that the
pieces agree with each other, and turns Hydra/OmegaConf input into typed objects, so that every field
is overridable from the command line, e.g.::

    run_training.py agent=gmf_drive agent.config.backbone.fusion.variant=sa \
        agent.config.features.pillars.kind=8d agent.config.anchors_path=/data/anchors.npy
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, List, Mapping, Optional, Union

from omegaconf import DictConfig, OmegaConf

from navsim_gmf.callback_config import VisualizationConfig
from navsim_gmf.features.builders import FeatureConfig
from navsim_gmf.features.targets import TargetConfig
from navsim_gmf.losses import LossConfig
from navsim_gmf.model.backbone import BackboneConfig
from navsim_gmf.model.heads import AgentHeadConfig, BEVSemanticHeadConfig, PerceptionNeckConfig
from navsim_gmf.model.planner.decoder import PlannerConfig
from navsim_gmf.optim import OptimizerConfig
from navsim_gmf.validation import reject_non_finite

# Channels of the ResNet-18/34 LiDAR branch's last stage, which the perception neck tokenises
# (unless backbone.stage_channels narrows it).
RESNET34_LAST_STAGE_CHANNELS = 512
# compute_trajectory's answers to an input or output it cannot plan with (GMFDriveConfig.plan_failure_policy).
PLAN_FAILURE_FALLBACK, PLAN_FAILURE_RAISE = "fallback", "raise"
PLAN_FAILURE_POLICIES = (PLAN_FAILURE_FALLBACK, PLAN_FAILURE_RAISE)
# Total downsampling of a ResNet's last stage: the LiDAR grid / 32 gives the neck's BEV tokens.
RESNET_OUTPUT_STRIDE = 32


@dataclass
class GMFDriveConfig:
    """Everything the GMF-Drive agent needs; nested fields are the components' own dataclasses."""

    # Sensors -> tensors: stitched camera, LiDAR pillars (kind 14d / 8d / histogram), status.
    features: FeatureConfig = field(default_factory=FeatureConfig)
    # Scene -> training targets: trajectory, agent boxes, BEV semantic map.
    targets: TargetConfig = field(default_factory=TargetConfig)
    # Two ResNet-34 branches with a fusion stage per scale (fusion.variant selects the ablation).
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    # TransFuser's perception neck: BEV tokens + status -> ego and agent queries.
    neck: PerceptionNeckConfig = field(default_factory=PerceptionNeckConfig)
    agent_head: AgentHeadConfig = field(default_factory=AgentHeadConfig)
    bev_head: BEVSemanticHeadConfig = field(default_factory=BEVSemanticHeadConfig)
    # DiffusionDrive-style truncated-diffusion planner.
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    # Validation pictures drawn by the agent's training callbacks.
    visualization: VisualizationConfig = field(default_factory=VisualizationConfig)
    # K-means trajectory anchors (.npy of shape (num_modes, num_poses, 2)) made by
    # ``navsim-gmf anchors``. Required to train; at inference the checkpoint carries them.
    anchors_path: Optional[str] = None
    # Use the small built-in kinematic anchor set instead of a file: for tests and the synthetic
    # demo only (it does not match NAVSIM's trajectory distribution).
    use_builtin_anchors: bool = False
    # What compute_trajectory does when it cannot give a finite plan (a sensor missing, a feature
    # or the network's output non-finite): "fallback" logs an ERROR naming the problem and returns
    # the constant-velocity plan of the ego status (standstill if that is unusable); "raise" raises
    # PlanningError. "fallback" is the default because NAVSIM's submission script silently drops a
    # token whose agent raised, which leaves the leaderboard submission incomplete.
    plan_failure_policy: str = "fallback"
    # Warm start: a checkpoint with our keys (e.g. DiffusionDrive's, converted by `navsim-gmf
    # import-checkpoint`) whose tensors are loaded wherever name and shape match, before training.
    # The loaded / skipped / new counts are logged; nothing matching is an error. Anchors from
    # anchors_path or use_builtin_anchors take precedence over the file's.
    init_from: Optional[str] = None
    # Allow checkpoints that hold pickled Python objects (runs their code on load: only for files
    # you trust). Lightning .ckpt files of this agent load without it.
    allow_unsafe_pickle: bool = False

    def __post_init__(self) -> None:
        reject_non_finite(self)
        problems: List[str] = []

        def agree(a_name: str, a: Any, b_name: str, b: Any) -> None:
            if a != b:
                problems.append(f"{a_name}={a} but {b_name}={b}")

        pillars = self.features.pillars
        if self.backbone.lidar_in_channels is None:
            # Derived, not duplicated: the LiDAR branch reads what the pillar builder writes.
            self.backbone.lidar_in_channels = pillars.num_channels
        agree("backbone.lidar_in_channels", self.backbone.lidar_in_channels,
              f"features.pillars.num_channels (kind {pillars.kind!r})", pillars.num_channels)
        stages = self.backbone.stage_channels
        last_stage = stages[-1] if stages else RESNET34_LAST_STAGE_CHANNELS
        agree("neck.bev_channels", self.neck.bev_channels, "the LiDAR branch's last stage width", last_stage)
        grid_h, grid_w = pillars.grid_shape
        agree("neck.bev_token_height", self.neck.bev_token_height,
              f"LiDAR grid rows / {RESNET_OUTPUT_STRIDE}", grid_h // RESNET_OUTPUT_STRIDE)
        agree("neck.bev_token_width", self.neck.bev_token_width,
              f"LiDAR grid columns / {RESNET_OUTPUT_STRIDE}", grid_w // RESNET_OUTPUT_STRIDE)
        agree("planner.bev_channels", self.planner.bev_channels, "backbone.bev_channels", self.backbone.bev_channels)
        agree("bev_head.in_channels", self.bev_head.in_channels, "backbone.bev_channels", self.backbone.bev_channels)
        agree("planner.d_model", self.planner.d_model, "neck.d_model", self.neck.d_model)
        agree("agent_head.d_model", self.agent_head.d_model, "neck.d_model", self.neck.d_model)
        agree("planner.num_poses", self.planner.num_poses, "targets.num_trajectory_poses", self.targets.num_trajectory_poses)
        agree("neck.num_agents", self.neck.num_agents, "targets.max_agents", self.targets.max_agents)
        agree("bev_head.output_height", self.bev_head.output_height, "targets.bev_height", self.targets.bev_height)
        agree("bev_head.output_width", self.bev_head.output_width, "targets.bev_width", self.targets.bev_width)
        if self.plan_failure_policy not in PLAN_FAILURE_POLICIES:
            problems.append(f"plan_failure_policy must be one of {PLAN_FAILURE_POLICIES}, got {self.plan_failure_policy!r}")
        if self.anchors_path is not None and self.use_builtin_anchors:
            problems.append("set either anchors_path or use_builtin_anchors, not both")
        if problems:
            raise ValueError("inconsistent GMFDriveConfig: " + "; ".join(problems))


def resolve_config(config: Union[None, GMFDriveConfig, Mapping[str, Any], DictConfig] = None) -> GMFDriveConfig:
    """Typed config from ``None`` (defaults), a ``GMFDriveConfig``, or (Hydra) overrides.

    Overrides are merged onto the structured defaults, so a misspelt field or a wrong type fails
    here with OmegaConf's message naming the key, instead of being silently ignored.
    """
    if config is None:
        return GMFDriveConfig()
    if isinstance(config, GMFDriveConfig):
        return config
    schema = OmegaConf.structured(GMFDriveConfig)
    merged = OmegaConf.merge(schema, OmegaConf.create(config) if not isinstance(config, DictConfig) else config)
    return OmegaConf.to_object(merged)
