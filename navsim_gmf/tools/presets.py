"""Named override sets for :func:`navsim_gmf.config.resolve_config`.

``small_cpu`` shrinks every size-like field so that a full GMF-Drive (same modules, same data
flow, every fusion variant) trains for minutes on a 2-core CPU: the demo and the test-suite use it.
It is not a configuration to report numbers with.
"""

from __future__ import annotations

import copy
from typing import Any, Dict

# 1 m LiDAR cells over +-32 m -> 64 x 64 grid -> 2 x 2 BEV tokens (derived from the grid).
SMALL_LIDAR_RESOLUTION_M = 1.0
SMALL_IMAGE_SIZE = (64, 256)  # (H, W): TransFuser's 4:1 stitched view at a quarter of the size
SMALL_D_MODEL = 64
SMALL_D_FFN = 128
SMALL_HEADS = 4
SMALL_ARCHITECTURE = "resnet18"  # same stage widths as ResNet-34, half the blocks

# Only the sizes: every width and grid that follows from them (the planner's and the agent head's
# d_model, the neck's and the `sa` fusion's token grids, the BEV target) is derived by GMFDriveConfig.
SMALL_CPU: Dict[str, Any] = {
    "features": {
        "camera": {"output_height": SMALL_IMAGE_SIZE[0], "output_width": SMALL_IMAGE_SIZE[1]},
        "pillars": {"resolution": SMALL_LIDAR_RESOLUTION_M},
    },
    "backbone": {"image_architecture": SMALL_ARCHITECTURE, "lidar_architecture": SMALL_ARCHITECTURE, "pretrained": False},
    "neck": {"d_model": SMALL_D_MODEL, "d_ffn": SMALL_D_FFN, "num_heads": SMALL_HEADS, "num_layers": 1},
    "agent_head": {"d_ffn": SMALL_D_FFN},
    "planner": {"d_ffn": SMALL_D_FFN, "num_heads": SMALL_HEADS},
}

PRESETS: Dict[str, Dict[str, Any]] = {"small_cpu": SMALL_CPU}


def preset(name: str) -> Dict[str, Any]:
    """A deep copy of a named override set."""
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    return copy.deepcopy(PRESETS[name])
