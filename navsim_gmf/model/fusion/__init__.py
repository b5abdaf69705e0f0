"""navsim_gmf.model.fusion: the fusion stages between the camera and LiDAR branches.

`build_fusion_stage(FusionConfig(variant=...), ...)` is the entry point; `PAPER_ABLATIONS` names
the configuration of every row of the paper's fusion ablation tables. Exports resolve lazily
(PEP 562) so that importing one component module (e.g. `fusion.hca`) does not import every other.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "FusionStage": "base",
    "CrossMambaFusionStage": "gm_fusion",
    "GMFusionConfig": "gm_fusion",
    "GMFusionStage": "gm_fusion",
    "ParallelBEVBlocks": "gm_fusion",
    "SelfAttentionStage": "gm_fusion",
    "FUSION_VARIANTS": "registry",
    "FusionConfig": "registry",
    "PAPER_ABLATIONS": "registry",
    "PAPER_SYSTEM_ROWS": "registry",
    "SWITCH_FIELDS": "registry",
    "build_fusion_stage": "registry",
    "paper_fusion_config": "registry",
    "register_fusion_variant": "registry",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)


def __dir__() -> list:
    return sorted(list(globals()) + __all__)
