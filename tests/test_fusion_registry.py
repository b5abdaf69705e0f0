"""The open fusion registry: a variant registered from outside the package trains through the agent."""

from __future__ import annotations

from typing import Sequence, Tuple

import pytest
import torch
from torch import nn

from navsim_gmf.agent import GMFDriveAgent
from navsim_gmf.config import resolve_config
from navsim_gmf.model.fusion import registry
from navsim_gmf.model.fusion.base import FusionStage, StageSpec
from navsim_gmf.model.fusion.registry import (
    FUSION_VARIANTS,
    FusionConfig,
    build_fusion_stage,
    register_fusion_variant,
    registered_variants,
)

pytestmark = pytest.mark.usefixtures("single_thread")

TOY_VARIANT = "toy_pooled_camera"


class PooledCameraStage(FusionStage):
    """A research variant written the way docs/contributing.md describes: the LiDAR map gets a
    per-channel offset from the pooled camera map; the camera map is left as it is."""

    def __init__(self, image_channels: int, lidar_channels: int) -> None:
        super().__init__(image_channels, lidar_channels)
        self.project = nn.Linear(image_channels, lidar_channels)

    def fuse(
        self, image: torch.Tensor, lidar: torch.Tensor, image_pyramid: Sequence[torch.Tensor]
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        offset = self.project(image.mean(dim=(2, 3)))
        return image, lidar + offset[:, :, None, None]


@register_fusion_variant(TOY_VARIANT)
def build_toy(spec: StageSpec) -> FusionStage:
    return PooledCameraStage(spec.image_channels, spec.lidar_channels)


def test_registered_names_are_the_builtins_then_the_new_one():
    names = registered_variants()
    assert names[: len(FUSION_VARIANTS)] == FUSION_VARIANTS
    assert TOY_VARIANT in names[len(FUSION_VARIANTS):]


def test_config_accepts_registered_names_only():
    assert FusionConfig(variant=TOY_VARIANT).variant == TOY_VARIANT
    with pytest.raises(ValueError, match=r"registered fusion variant .*'no_such_variant'"):
        FusionConfig(variant="no_such_variant")
    # The component-table switches belong to gmf only, also for a registered variant.
    with pytest.raises(ValueError, match="use_hca only applies to variant 'gmf'"):
        FusionConfig(variant=TOY_VARIANT, use_hca=False)


def test_registering_a_name_twice_or_a_bad_name_raises():
    with pytest.raises(ValueError, match="registered twice"):
        register_fusion_variant("gmf")(build_toy)
    register_fusion_variant(TOY_VARIANT)(build_toy)  # the same factory again is harmless
    with pytest.raises(ValueError, match="plain identifier"):
        register_fusion_variant("my-variant")


def test_a_factory_must_build_a_fusion_stage():
    register_fusion_variant("toy_not_a_stage")(lambda spec: nn.Identity())
    with pytest.raises(TypeError, match="built a Identity, not a FusionStage"):
        build_fusion_stage(FusionConfig(variant="toy_not_a_stage"), 8, 8, 0)


def test_factory_gets_the_stage_spec():
    seen = []

    @register_fusion_variant("toy_spy")
    def build_spy(spec: StageSpec) -> FusionStage:
        seen.append(spec)
        return PooledCameraStage(spec.image_channels, spec.lidar_channels)

    build_fusion_stage(FusionConfig(variant="toy_spy"), 32, 16, 1, pyramid_channels=(8, 32), image_output_used=False)
    (spec,) = seen
    assert (spec.image_channels, spec.lidar_channels, spec.stage_index) == (32, 16, 1)
    assert spec.pyramid_channels == (8, 32) and spec.image_output_used is False
    assert spec.config.variant == "toy_spy"
    with pytest.raises(ValueError, match="pyramid_channels"):
        build_fusion_stage(FusionConfig(variant="toy_spy"), 32, 16, 1)


def test_toy_variant_trains_one_step_through_the_agent(small_agent_config, random_agent_batch):
    config = small_agent_config(**{"backbone.fusion.variant": TOY_VARIANT, "optimizer.lr": 1e-3})
    assert resolve_config(config).backbone.fusion.variant == TOY_VARIANT
    torch.manual_seed(0)
    agent = GMFDriveAgent(config)
    stages = [m for m in agent.modules() if isinstance(m, PooledCameraStage)]
    assert len(stages) == 4  # one after each encoder stage
    before = [stage.project.weight.detach().clone() for stage in stages]

    features, targets = random_agent_batch(agent)
    agent.train()
    optimizer = agent.get_optimizers()["optimizer"]
    loss = agent.compute_loss(features, targets, agent(features))
    loss.backward()
    # The toy stages are on the gradient path and the optimiser owns their parameters.
    for stage in stages:
        assert stage.project.weight.grad is not None and stage.project.weight.grad.abs().sum() > 0
    optimizer.step()
    for stage, weight in zip(stages, before):
        assert not torch.equal(stage.project.weight, weight)


def test_an_installed_package_registers_through_its_entry_point(tmp_path, monkeypatch):
    # A package installed with `[project.entry-points."navsim_gmf.fusion_variants"]` is found
    # without importing it by hand: a dist-info folder on sys.path is what pip leaves behind.
    module = tmp_path / "toy_entry_point_variant.py"
    module.write_text(
        "from navsim_gmf.model.fusion.registry import register_fusion_variant\n"
        "from navsim_gmf.model.fusion.variants.ca import build\n"
        "register_fusion_variant('toy_from_entry_point')(build)\n"
    )
    dist = tmp_path / "toy_variant-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-variant\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{registry.ENTRY_POINT_GROUP}]\ntoy = toy_entry_point_variant\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "_ENTRY_POINTS_LOADED", False)
    assert "toy_from_entry_point" in registered_variants()
    assert FusionConfig(variant="toy_from_entry_point").variant == "toy_from_entry_point"

    # A broken entry point names itself instead of failing later with "unknown variant".
    (dist / "entry_points.txt").write_text(f"[{registry.ENTRY_POINT_GROUP}]\nbroken = no_such_module_here\n")
    monkeypatch.setattr(registry, "_ENTRY_POINTS_LOADED", False)
    with pytest.raises(ImportError, match="'broken' = 'no_such_module_here'"):
        registered_variants()
    monkeypatch.setattr(registry, "_ENTRY_POINTS_LOADED", True)
