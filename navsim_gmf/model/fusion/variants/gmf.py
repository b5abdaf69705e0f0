"""Fusion variant ``gmf``: GM-Fusion (channel attention, gated cross-attention, three BEV-SSM blocks,
HCA), with the switches of the paper's component table (``use_hca``, ``use_channel_attention``,
``use_bev_ssm``; GM-Fusion proper when all are on)."""

from __future__ import annotations

from navsim_gmf.model.fusion.base import FusionStage, StageSpec
from navsim_gmf.model.fusion.gated_fusion import SSM_BLOCK_BEV_SSM, build_gated_fusion
from navsim_gmf.model.fusion.registry import register_fusion_variant


@register_fusion_variant("gmf")
def build(spec: StageSpec) -> FusionStage:  # noqa: D103
    use_hca, use_channel_attention, use_bev_ssm = spec.config.gmf_components()
    return build_gated_fusion(spec, channel_attention=use_channel_attention,
                              ssm_block=SSM_BLOCK_BEV_SSM if use_bev_ssm else None, hca=use_hca)
