"""Named override sets for :func:`navsim_gmf.config.resolve_config`.

``small_cpu`` shrinks every size-like field so that a full GMF-Drive (same modules, same data
flow, every fusion variant) trains for minutes on a 2-core CPU: the demo and the test-suite use it.
It is not a configuration to report numbers with.
"""

from __future__ import annotations

import copy
from typing import Any, Dict

from navsim_gmf.config import RESNET_OUTPUT_STRIDE

# 1 m LiDAR cells over +-32 m -> 64 x 64 grid -> 2 x 2 tokens after the ResNet's stride 32.
SMALL_LIDAR_RESOLUTION_M = 1.0
SMALL_TOKEN_GRID = 2
SMALL_IMAGE_SIZE = (64, 256)  # (H, W): TransFuser's 4:1 stitched view at a quarter of the size
SMALL_D_MODEL = 64
SMALL_D_FFN = 128
SMALL_ARCHITECTURE = "resnet18"  # same stage widths as ResNet-34, half the blocks
# TransFuser's GPT pools every stage to the stride-32 grid of its inputs (8 x 32 camera, 8 x 8 LiDAR
# tokens at 256 x 1024 / 256 x 256); the same rule at the small inputs. Pooling a 2 x 8 map up to
# 8 x 32 tokens would only repeat cells and make `sa` 16x more tokens than its inputs hold.
SMALL_SA_IMAGE_TOKENS = (SMALL_IMAGE_SIZE[0] // RESNET_OUTPUT_STRIDE, SMALL_IMAGE_SIZE[1] // RESNET_OUTPUT_STRIDE)
SMALL_SA_LIDAR_TOKENS = (SMALL_TOKEN_GRID, SMALL_TOKEN_GRID)

SMALL_CPU: Dict[str, Any] = {
    "features": {
        "camera": {"output_height": SMALL_IMAGE_SIZE[0], "output_width": SMALL_IMAGE_SIZE[1]},
        "pillars": {"resolution": SMALL_LIDAR_RESOLUTION_M},
    },
    "backbone": {
        "image_architecture": SMALL_ARCHITECTURE, "lidar_architecture": SMALL_ARCHITECTURE, "pretrained": False,
        "fusion": {"self_attention": {
            "image_token_height": SMALL_SA_IMAGE_TOKENS[0], "image_token_width": SMALL_SA_IMAGE_TOKENS[1],
            "lidar_token_height": SMALL_SA_LIDAR_TOKENS[0], "lidar_token_width": SMALL_SA_LIDAR_TOKENS[1],
        }},
    },
    "neck": {
        "bev_token_height": SMALL_TOKEN_GRID, "bev_token_width": SMALL_TOKEN_GRID,
        "d_model": SMALL_D_MODEL, "d_ffn": SMALL_D_FFN, "num_heads": 4, "num_layers": 1,
    },
    "agent_head": {"d_model": SMALL_D_MODEL, "d_ffn": SMALL_D_FFN},
    "planner": {"d_model": SMALL_D_MODEL, "d_ffn": SMALL_D_FFN, "num_heads": 4},
}

PRESETS: Dict[str, Dict[str, Any]] = {"small_cpu": SMALL_CPU}


def preset(name: str) -> Dict[str, Any]:
    """A deep copy of a named override set."""
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    return copy.deepcopy(PRESETS[name])
