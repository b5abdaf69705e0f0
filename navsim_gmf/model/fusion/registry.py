"""Fusion variants of the paper's ablations, their configuration, and the stage factory.

`FusionConfig.variant` picks one factory function (timm-style: one registered function per
variant builds its stage); the Table "GM-Fusion internal components" switches (`use_hca`,
`use_channel_attention`, `use_bev_ssm`) apply to the `gmf` variant only and raise anywhere else.

Variants (paper table "Comparison of different fusion architectures"):
    sa             TransFuser's GPT over pooled camera + LiDAR tokens (the baseline)
    ca             gated cross-attention: BEV queries attend to pooled camera tokens
    c_effimamba    EfficientVMamba over a [LiDAR | camera-pooled-to-BEV] canvas (GPT replaced)
    ca_effimamba   gated cross-attention, then three parallel EfficientVMamba blocks
    hca_effimamba  gated cross-attention, three EfficientVMamba blocks, then HCA
    hca_bevssm     gated cross-attention, three BEV-SSM blocks, then HCA (gmf without channel attn.)
    gmf            channel attention, gated cross-attention, three BEV-SSM blocks, HCA
All but `sa` and `c_effimamba` are the GM-Fusion skeleton (gm_fusion.py) with components swapped,
so neighbouring rows differ in one component; docs/fusion.md explains the choice.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Optional, Sequence, Tuple

from torch import nn

from navsim_gmf.model.fusion.base import FusionStage
from navsim_gmf.model.fusion.bev_ssm import BEVSSMBlock, BEVSSMConfig
from navsim_gmf.model.fusion.channel_attention import ChannelAttentionAlign, ChannelAttentionConfig
from navsim_gmf.model.fusion.cross_attention import CrossAttentionConfig, GatedCrossAttention
from navsim_gmf.model.fusion.effimamba import EffiMambaConfig, EfficientMambaBlock
from navsim_gmf.model.fusion.gm_fusion import (
    CrossMambaFusionStage,
    GMFusionConfig,
    GMFusionStage,
    ParallelBEVBlocks,
    SelfAttentionStage,
)
from navsim_gmf.model.fusion.hca import HCAConfig, HierarchicalDeformableCrossAttention
from navsim_gmf.model.fusion.self_attention import SelfAttentionFusion, SelfAttentionFusionConfig
from navsim_gmf.common.validation import reject_non_finite

FUSION_VARIANTS: Tuple[str, ...] = (
    "sa",
    "ca",
    "c_effimamba",
    "ca_effimamba",
    "hca_effimamba",
    "hca_bevssm",
    "gmf",
)
# The variant whose components the Table-3 switches turn on and off.
SWITCHABLE_VARIANT = "gmf"
SWITCH_FIELDS: Tuple[str, ...] = ("use_hca", "use_channel_attention", "use_bev_ssm")
# HCA needs the channels of the camera levels of stages 1..k.
HCA_VARIANTS = ("hca_effimamba", "hca_bevssm", "gmf")


@dataclass
class FusionConfig:
    """Which fusion block runs after each encoder stage, and the configs of all its components."""

    # One of FUSION_VARIANTS; "gmf" is the paper's GM-Fusion.
    variant: str = "gmf"
    # Table-3 switches of the gmf variant; None = on. Setting any of them for another variant
    # raises (that variant's components are fixed by its name).
    use_hca: Optional[bool] = None
    use_channel_attention: Optional[bool] = None
    use_bev_ssm: Optional[bool] = None
    channel_attention: ChannelAttentionConfig = field(default_factory=ChannelAttentionConfig)
    cross_attention: CrossAttentionConfig = field(default_factory=CrossAttentionConfig)
    hca: HCAConfig = field(default_factory=HCAConfig)
    bev_ssm: BEVSSMConfig = field(default_factory=BEVSSMConfig)
    effimamba: EffiMambaConfig = field(default_factory=EffiMambaConfig)
    self_attention: SelfAttentionFusionConfig = field(default_factory=SelfAttentionFusionConfig)
    gm_fusion: GMFusionConfig = field(default_factory=GMFusionConfig)

    def __post_init__(self) -> None:
        reject_non_finite(self)
        if self.variant not in FUSION_VARIANTS:
            raise ValueError(f"variant must be one of {FUSION_VARIANTS}, got {self.variant!r}")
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


VariantFactory = Callable[[FusionConfig, int, int, int, Tuple[int, ...], bool], FusionStage]
_FACTORIES: Dict[str, VariantFactory] = {}


def register_fusion_variant(name: str) -> Callable[[VariantFactory], VariantFactory]:
    """Decorator registering the factory of one variant of FUSION_VARIANTS."""

    def decorate(factory: VariantFactory) -> VariantFactory:
        if name not in FUSION_VARIANTS:
            raise ValueError(f"unknown fusion variant {name!r}")
        if name in _FACTORIES:
            raise ValueError(f"fusion variant {name!r} is registered twice")
        _FACTORIES[name] = factory
        return factory

    return decorate


def build_fusion_stage(
    config: FusionConfig,
    image_channels: int,
    lidar_channels: int,
    stage_index: int,
    pyramid_channels: Optional[Sequence[int]] = None,
    image_output_used: bool = True,
) -> FusionStage:
    """The fusion stage of `config.variant` after encoder stage `stage_index` (0-based).

    :param pyramid_channels: channels of the camera features of stages 0..stage_index (the last one
        = image_channels); needed by the HCA variants beyond the first stage.
    :param image_output_used: False when nothing downstream reads this stage's camera output (the
        backbone's last stage by default): parameters that would only feed it are not created, so
        every parameter gets a gradient (DDP without find_unused_parameters).
    """
    if stage_index < 0:
        raise ValueError(f"stage_index must be >= 0, got {stage_index}")
    if pyramid_channels is None:
        if stage_index > 0 and config.variant in HCA_VARIANTS:
            raise ValueError(
                f"variant {config.variant!r} needs pyramid_channels (camera channels of stages "
                f"0..{stage_index}) beyond the first stage"
            )
        pyramid_channels = (image_channels,) * (stage_index + 1)
    pyramid = tuple(int(c) for c in pyramid_channels)
    if len(pyramid) != stage_index + 1 or pyramid[-1] != image_channels:
        raise ValueError(
            f"pyramid_channels must list stages 0..{stage_index} ending with image_channels "
            f"{image_channels}, got {pyramid}"
        )
    factory = _FACTORIES[config.variant]
    return factory(config, image_channels, lidar_channels, stage_index, pyramid, image_output_used)


def _gm_fusion_skeleton(
    config: FusionConfig,
    image_channels: int,
    lidar_channels: int,
    pyramid: Tuple[int, ...],
    image_output_used: bool,
    *,
    channel_attention: bool,
    ssm_block: Optional[Callable[[], nn.Module]],
    hca: bool,
) -> GMFusionStage:
    return GMFusionStage(
        config.gm_fusion,
        image_channels,
        lidar_channels,
        cross_attention=GatedCrossAttention(config.cross_attention, lidar_channels, image_channels),
        align=(
            ChannelAttentionAlign(config.channel_attention, image_channels, lidar_channels)
            if channel_attention
            else None
        ),
        bev_blocks=(
            ParallelBEVBlocks(ssm_block(), ssm_block(), ssm_block()) if ssm_block is not None else None
        ),
        hca=(
            HierarchicalDeformableCrossAttention(config.hca, lidar_channels, pyramid) if hca else None
        ),
        image_output_used=image_output_used,
    )


@register_fusion_variant("sa")
def _build_sa(
    config: FusionConfig,
    image_channels: int,
    lidar_channels: int,
    stage_index: int,
    pyramid: Tuple[int, ...],
    image_output_used: bool,
) -> FusionStage:
    module = SelfAttentionFusion(config.self_attention, image_channels, lidar_channels)
    # TransFuser's camera-side output conv is an identity when the token width is the camera width
    # (the default); otherwise it only feeds the camera output and would get no gradient.
    if not image_output_used and any(True for _ in module.image_out.parameters()):
        raise ValueError(
            "self_attention.embed_dim differs from the camera width, so the last stage's camera "
            "output conv would get no gradient: leave embed_dim unset or use the image feature "
            "(backbone use_image_feature=True)"
        )
    return SelfAttentionStage(image_channels, lidar_channels, module)


@register_fusion_variant("c_effimamba")
def _build_c_effimamba(
    config: FusionConfig,
    image_channels: int,
    lidar_channels: int,
    stage_index: int,
    pyramid: Tuple[int, ...],
    image_output_used: bool,
) -> FusionStage:
    return CrossMambaFusionStage(
        image_channels,
        lidar_channels,
        EfficientMambaBlock(config.effimamba, lidar_channels),
        image_output_used=image_output_used,
    )


# Variants that are the GM-Fusion skeleton with fixed parts (neighbouring rows of the fusion-style
# table differ in one component): name -> (channel attention, parallel SSM block kind, HCA).
SSM_BLOCK_EFFIMAMBA, SSM_BLOCK_BEV_SSM = "effimamba", "bev_ssm"
FIXED_SKELETON_VARIANTS: Dict[str, Tuple[bool, Optional[str], bool]] = {
    "ca": (False, None, False),
    "ca_effimamba": (False, SSM_BLOCK_EFFIMAMBA, False),
    "hca_effimamba": (False, SSM_BLOCK_EFFIMAMBA, True),
    "hca_bevssm": (False, SSM_BLOCK_BEV_SSM, True),
}


def _ssm_block_factory(config: FusionConfig, kind: Optional[str], channels: int) -> Optional[Callable[[], nn.Module]]:
    if kind is None:
        return None
    if kind == SSM_BLOCK_EFFIMAMBA:
        return lambda: EfficientMambaBlock(config.effimamba, channels)
    return lambda: BEVSSMBlock(config.bev_ssm, channels)


def _fixed_skeleton_factory(name: str) -> VariantFactory:
    channel_attention, ssm_kind, hca = FIXED_SKELETON_VARIANTS[name]

    def build(
        config: FusionConfig,
        image_channels: int,
        lidar_channels: int,
        stage_index: int,
        pyramid: Tuple[int, ...],
        image_output_used: bool,
    ) -> FusionStage:
        return _gm_fusion_skeleton(
            config, image_channels, lidar_channels, pyramid, image_output_used,
            channel_attention=channel_attention,
            ssm_block=_ssm_block_factory(config, ssm_kind, lidar_channels),
            hca=hca,
        )

    build.__name__ = f"_build_{name}"
    return build


for _name in FIXED_SKELETON_VARIANTS:
    register_fusion_variant(_name)(_fixed_skeleton_factory(_name))


@register_fusion_variant("gmf")
def _build_gmf(
    config: FusionConfig,
    image_channels: int,
    lidar_channels: int,
    stage_index: int,
    pyramid: Tuple[int, ...],
    image_output_used: bool,
) -> FusionStage:
    use_hca, use_channel_attention, use_bev_ssm = config.gmf_components()
    return _gm_fusion_skeleton(
        config, image_channels, lidar_channels, pyramid, image_output_used,
        channel_attention=use_channel_attention,
        ssm_block=_ssm_block_factory(config, SSM_BLOCK_BEV_SSM if use_bev_ssm else None, lidar_channels),
        hca=use_hca,
    )


# One named FusionConfig override set per row of the paper's two fusion ablation tables, so that
# the agent can write one Hydra yaml per row (agent.config.backbone.fusion.<key>=<value>).
# "fusion_style_*": table "Comparison of different fusion architectures" (tab:model_comparison);
# "gmf_components_*": table "Ablation study on GM-Fusion internal components"
# (tab:hierarchical_attention); its first row (no component) is the SA baseline.
PAPER_ABLATIONS: Dict[str, Dict[str, Any]] = {
    "fusion_style_sa": {"variant": "sa"},
    "fusion_style_ca": {"variant": "ca"},
    "fusion_style_c_effimamba": {"variant": "c_effimamba"},
    "fusion_style_ca_effimamba": {"variant": "ca_effimamba"},
    "fusion_style_hca_effimamba": {"variant": "hca_effimamba"},
    "fusion_style_hca_bevssm": {"variant": "hca_bevssm"},
    "gmf_components_none": {"variant": "sa"},
    "gmf_components_hca": {
        "variant": "gmf", "use_hca": True, "use_channel_attention": False, "use_bev_ssm": False,
    },
    "gmf_components_hca_channel_attention": {
        "variant": "gmf", "use_hca": True, "use_channel_attention": True, "use_bev_ssm": False,
    },
    "gmf_components_hca_bev_ssm": {
        "variant": "gmf", "use_hca": True, "use_channel_attention": False, "use_bev_ssm": True,
    },
    "gmf_components_all": {
        "variant": "gmf", "use_hca": True, "use_channel_attention": True, "use_bev_ssm": True,
    },
}

# The system table (tab:sys_comparison) varies the LiDAR input as well: each row names its pillar
# kind (a label for the agent's pillar config: "histogram" = TransFuser's, "8d", "14d") and the
# fusion overrides.
PAPER_SYSTEM_ROWS: Dict[str, Dict[str, Any]] = {
    "system_baseline": {"pillar": "histogram", "fusion": {"variant": "sa"}},
    "system_8d_pillar": {"pillar": "8d", "fusion": {"variant": "sa"}},
    "system_8d_pillar_gmf": {"pillar": "8d", "fusion": {"variant": "gmf"}},
    "system_14d_pillar_gmf": {"pillar": "14d", "fusion": {"variant": "gmf"}},
}


def paper_fusion_config(row: str, **component_overrides: Any) -> FusionConfig:
    """The FusionConfig of one PAPER_ABLATIONS row (extra keyword overrides allowed)."""
    if row not in PAPER_ABLATIONS:
        raise KeyError(f"unknown ablation row {row!r}; rows: {sorted(PAPER_ABLATIONS)}")
    return FusionConfig(**{**PAPER_ABLATIONS[row], **component_overrides})


__all__ = [
    "FUSION_VARIANTS",
    "FusionConfig",
    "PAPER_ABLATIONS",
    "PAPER_SYSTEM_ROWS",
    "SWITCH_FIELDS",
    "build_fusion_stage",
    "paper_fusion_config",
    "register_fusion_variant",
]
