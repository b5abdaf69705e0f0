"""Fusion variant ``hca_bevssm``: gated cross-attention, three BEV-SSM blocks, then HCA (GM-Fusion without its channel attention).

The gated-fusion skeleton (gated_fusion.py) with fixed parts: neighbouring rows of the paper's
fusion-style table differ in one component.
"""

from __future__ import annotations

from navsim_gmf.model.fusion.base import FusionStage, StageSpec
from navsim_gmf.model.fusion.gated_fusion import SSM_BLOCK_BEV_SSM, build_gated_fusion
from navsim_gmf.model.fusion.registry import register_fusion_variant


@register_fusion_variant("hca_bevssm")
def build(spec: StageSpec) -> FusionStage:  # noqa: D103
    return build_gated_fusion(spec, channel_attention=False, ssm_block=SSM_BLOCK_BEV_SSM, hca=True)
