"""The open registry of fusion variants, their configuration, and the stage factory.

A variant is a name and a factory ``(spec: StageSpec) -> FusionStage``, registered with
:func:`register_fusion_variant` (a decorator). The built-in variants live one per file in
``fusion/variants/``; a research variant registers itself the same way from any module imported
before the config is built, or that an installed package names under the entry-point group
``navsim_gmf.fusion_variants`` (so that ``agent.config.backbone.fusion.variant=<name>`` works from
NAVSIM's Hydra scripts with no code change; docs/contributing.md, "Adding a fusion variant").
``FusionConfig`` accepts exactly the registered names.

Built-in variants (the paper's table "Comparison of different fusion architectures"):
    sa             TransFuser's GPT over pooled camera + LiDAR tokens (the baseline)
    ca             gated cross-attention: BEV queries attend to pooled camera tokens
    c_effimamba    EfficientVMamba over a [LiDAR | camera-pooled-to-BEV] canvas (GPT replaced)
    ca_effimamba   gated cross-attention, then three parallel EfficientVMamba blocks
    hca_effimamba  gated cross-attention, three EfficientVMamba blocks, then HCA
    hca_bevssm     gated cross-attention, three BEV-SSM blocks, then HCA (gmf without channel attn.)
    gmf            GM-Fusion: channel attention, gated cross-attention, three BEV-SSM blocks, HCA
The switches of the table "GM-Fusion internal components" (``use_hca``, ``use_channel_attention``,
``use_bev_ssm``) apply to ``gmf`` only; the other variants' parts are fixed by their names.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from dataclasses import dataclass, field
from typing import Callable, Dict, Optional, Sequence, Tuple

from navsim_gmf.common.validation import reject_non_finite
from navsim_gmf.model.fusion.base import FusionStage, StageSpec
from navsim_gmf.model.fusion.channel_attention import ChannelAttentionConfig
from navsim_gmf.model.fusion.cross_attention import CrossAttentionConfig
from navsim_gmf.model.fusion.effimamba import EffiMambaConfig
from navsim_gmf.model.fusion.bev_ssm import BEVSSMConfig
from navsim_gmf.model.fusion.gated_fusion import GatedFusionConfig
from navsim_gmf.model.fusion.hca import HCAConfig
from navsim_gmf.model.fusion.self_attention import SelfAttentionFusionConfig

# The built-in variants in the paper's table order (each registers itself from variants/<name>.py).
FUSION_VARIANTS: Tuple[str, ...] = ("sa", "ca", "c_effimamba", "ca_effimamba", "hca_effimamba", "hca_bevssm", "gmf")
BUILTIN_VARIANTS_PACKAGE = "navsim_gmf.model.fusion.variants"
# Installed packages list the modules that register their variants under this entry-point group.
ENTRY_POINT_GROUP = "navsim_gmf.fusion_variants"
# The variant whose components the component-table switches turn on and off.
SWITCHABLE_VARIANT = "gmf"
SWITCH_FIELDS: Tuple[str, ...] = ("use_hca", "use_channel_attention", "use_bev_ssm")

VariantFactory = Callable[[StageSpec], FusionStage]
_FACTORIES: Dict[str, VariantFactory] = {}
_ENTRY_POINTS_LOADED = False


def register_fusion_variant(name: str) -> Callable[[VariantFactory], VariantFactory]:
    """Decorator: register ``factory(spec: StageSpec) -> FusionStage`` under ``name``."""
    if not name or not name.replace("_", "").isalnum():
        raise ValueError(f"a fusion variant name is a plain identifier, got {name!r}")

    def decorate(factory: VariantFactory) -> VariantFactory:
        if name in _FACTORIES and _FACTORIES[name] is not factory:
            raise ValueError(f"fusion variant {name!r} is registered twice")
        _FACTORIES[name] = factory
        return factory

    return decorate


def _entry_points(group: str) -> Sequence[importlib.metadata.EntryPoint]:
    found = importlib.metadata.entry_points()
    if hasattr(found, "select"):  # Python >= 3.10
        return tuple(found.select(group=group))
    return tuple(found.get(group, ()))  # Python 3.9: a dict of groups


def load_entry_point_variants() -> None:
    """Import, once, every module an installed package names under ENTRY_POINT_GROUP (importing
    registers its variants). A module that fails to import raises, naming the package's entry."""
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    for entry in _entry_points(ENTRY_POINT_GROUP):
        try:
            entry.load()
        except Exception as error:  # noqa: BLE001 - re-raised with the entry named
            raise ImportError(
                f"the fusion-variant entry point {entry.name!r} = {entry.value!r} (group {ENTRY_POINT_GROUP}) "
                f"failed to import: {error}"
            ) from error
    _ENTRY_POINTS_LOADED = True


def registered_variants() -> Tuple[str, ...]:
    """Every registered variant name: the built-ins first, then any registered from outside."""
    importlib.import_module(BUILTIN_VARIANTS_PACKAGE)  # registers the built-ins (once)
    load_entry_point_variants()
    return FUSION_VARIANTS + tuple(sorted(set(_FACTORIES) - set(FUSION_VARIANTS)))


@dataclass
class FusionConfig:
    """Which fusion block runs after each encoder stage, and the configs of all its components."""

    # A registered variant name (FUSION_VARIANTS, or one registered by your code); "gmf" is the
    # paper's GM-Fusion.
    variant: str = "gmf"
    # Component-table switches of the gmf variant; None = on. Setting any of them for another
    # variant raises (that variant's components are fixed by its name).
    use_hca: Optional[bool] = None
    use_channel_attention: Optional[bool] = None
    use_bev_ssm: Optional[bool] = None
    channel_attention: ChannelAttentionConfig = field(default_factory=ChannelAttentionConfig)
    cross_attention: CrossAttentionConfig = field(default_factory=CrossAttentionConfig)
    hca: HCAConfig = field(default_factory=HCAConfig)
    bev_ssm: BEVSSMConfig = field(default_factory=BEVSSMConfig)
    effimamba: EffiMambaConfig = field(default_factory=EffiMambaConfig)
    self_attention: SelfAttentionFusionConfig = field(default_factory=SelfAttentionFusionConfig)
    # Settings of the gated-fusion skeleton every variant but sa and c_effimamba is built on (the
    # field keeps its first name so Hydra overrides stay stable).
    gm_fusion: GatedFusionConfig = field(default_factory=GatedFusionConfig)

    def __post_init__(self) -> None:
        reject_non_finite(self)
        known = registered_variants()
        if self.variant not in known:
            raise ValueError(f"FusionConfig.variant must be a registered fusion variant {known}, got {self.variant!r}")
        for name in SWITCH_FIELDS:
            value = getattr(self, name)
            if value is not None and not isinstance(value, bool):
                raise ValueError(f"{name} must be a bool or None, got {value!r}")
            if value is not None and self.variant != SWITCHABLE_VARIANT:
                raise ValueError(
                    f"{name} only applies to variant {SWITCHABLE_VARIANT!r}; variant {self.variant!r} "
                    f"has fixed components (leave {name} unset, or pick the variant of that row)"
                )
        if self.variant == SWITCHABLE_VARIANT and not any(self.gmf_components()):
            raise ValueError(
                "use_hca, use_channel_attention and use_bev_ssm are all False: that is the gated "
                "cross-attention alone, use variant 'ca'"
            )

    def gmf_components(self) -> Tuple[bool, bool, bool]:
        """(use_hca, use_channel_attention, use_bev_ssm) of the gmf variant, unset = True."""
        return tuple(True if getattr(self, name) is None else getattr(self, name) for name in SWITCH_FIELDS)


def build_fusion_stage(
    config: FusionConfig,
    image_channels: int,
    lidar_channels: int,
    stage_index: int,
    pyramid_channels: Optional[Sequence[int]] = None,
    image_output_used: bool = True,
) -> FusionStage:
    """The fusion stage of ``config.variant`` after encoder stage ``stage_index`` (0-based).

    :param pyramid_channels: channels of the camera features of stages 0..stage_index (the last one
        = image_channels); may be omitted at stage 0 only.
    :param image_output_used: see :class:`StageSpec`.
    """
    if stage_index < 0:
        raise ValueError(f"stage_index must be >= 0, got {stage_index}")
    if pyramid_channels is None:
        if stage_index > 0:
            raise ValueError(f"pyramid_channels (camera channels of stages 0..{stage_index}) are needed beyond stage 0")
        pyramid_channels = (image_channels,)
    pyramid = tuple(int(c) for c in pyramid_channels)
    if len(pyramid) != stage_index + 1 or pyramid[-1] != image_channels:
        raise ValueError(
            f"pyramid_channels must list stages 0..{stage_index} ending with image_channels "
            f"{image_channels}, got {pyramid}"
        )
    if config.variant not in registered_variants():
        raise ValueError(f"fusion variant {config.variant!r} is not registered")
    spec = StageSpec(config, int(image_channels), int(lidar_channels), int(stage_index), pyramid, bool(image_output_used))
    stage = _FACTORIES[config.variant](spec)
    if not isinstance(stage, FusionStage):
        raise TypeError(f"fusion variant {config.variant!r} built a {type(stage).__name__}, not a FusionStage")
    return stage


__all__ = [
    "ENTRY_POINT_GROUP",
    "FUSION_VARIANTS",
    "FusionConfig",
    "StageSpec",
    "SWITCH_FIELDS",
    "build_fusion_stage",
    "load_entry_point_variants",
    "register_fusion_variant",
    "registered_variants",
]
