"""EfficientVMamba-style block, the paper's "C-EffiMamba" / "+EffiMamba" fusion baseline.

    n   = LN(x)                                                     shared input norm (per cell)
    ssm = scatter(SSM(gather_atrous(n)))      the four stride-2 sub-lattices, one scan call
    cnv = SiLU(pointwise(depthwise3x3(n)))
    out = x + SE_ssm(ssm) + SE_conv(cnv)                            squeeze-excite channel gates

The SSM is AwareSSM with direction awareness and distance decay off: a plain selective first-order
recurrence ``h_t = sigmoid(A + Delta_t) h_{t-1} + B_t C_t`` with no PE, no decay and one A for all
four sub-lattices. With ``cross_directions`` each sub-lattice is walked in one of VMamba's four
cross-scan directions (atrous_orders). Odd map sizes are zero-padded to even so the four sequences
have one length and stack on the batch; the padding is cropped away afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from navsim_gmf.model.fusion.aware_ssm import PATTERN_RASTER, AwareSSM, AwareSSMConfig
from navsim_gmf.model.fusion.bev_ssm import depthwise_conv
from navsim_gmf.ops.numerics import ChannelLayerNorm, PointwiseConv2d
from navsim_gmf.model.fusion.scan_orders import (
    ATROUS_STRIDE,
    LINE_AXES,
    LINE_AXIS_X,
    atrous_orders,
    concatenated_order,
    grid_to_sequences,
    inverse_order,
    sequences_to_grid,
)
from navsim_gmf.common.validation import reject_non_finite


def _plain_ssm_config() -> AwareSSMConfig:
    return AwareSSMConfig(direction_aware=False, distance_decay=False)


@dataclass
class EffiMambaConfig:
    """EfficientVMamba baseline block (facts: docs/attention.md)."""

    # The selective scan; must keep direction_aware and distance_decay off (a general-purpose SSM).
    ssm: AwareSSMConfig = field(default_factory=_plain_ssm_config)
    # Line axis of the sub-lattice scans when cross_directions is off ("x" = forward, as BEV-SSM).
    scan_line_axis: str = LINE_AXIS_X
    # Walk each sub-lattice in a different cross-scan direction (EfficientVMamba) or all in raster.
    cross_directions: bool = True
    # Depthwise kernel of the conv branch: 3 as EfficientVMamba.
    kernel_size: int = 3
    # Squeeze-excite hidden width = max(channels // se_reduction, se_min_hidden).
    se_reduction: int = 4
    se_min_hidden: int = 8

    def __post_init__(self) -> None:
        reject_non_finite(self)
        if self.ssm.direction_aware:
            raise ValueError(
                "EffiMambaConfig.ssm.direction_aware must be False: the baseline scan is direction-agnostic"
            )
        if self.ssm.distance_decay:
            raise ValueError("EffiMambaConfig.ssm.distance_decay must be False: the baseline has no distance prior")
        if self.scan_line_axis not in LINE_AXES:
            raise ValueError(f"EffiMambaConfig.scan_line_axis must be one of {LINE_AXES}, got {self.scan_line_axis!r}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"EffiMambaConfig.kernel_size must be odd and >= 1, got {self.kernel_size}")
        if self.se_reduction < 1:
            raise ValueError(f"EffiMambaConfig.se_reduction must be >= 1, got {self.se_reduction}")
        if self.se_min_hidden < 1:
            raise ValueError(f"EffiMambaConfig.se_min_hidden must be >= 1, got {self.se_min_hidden}")


class SqueezeExcite(nn.Module):
    """``x * sigmoid(MLP(GAP(x)))`` per channel; the sigmoid in float32."""

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.reduce = nn.Linear(channels, hidden)
        self.expand = nn.Linear(hidden, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = torch.sigmoid(self.expand(F.relu(self.reduce(x.mean(dim=(2, 3))))).float())
        return (x.float() * scale[:, :, None, None]).to(x.dtype)


class EfficientMambaBlock(nn.Module):
    """EfficientVMamba-style block, ``(B, C, H, W) -> (B, C, H, W)``; see the module docstring."""

    def __init__(self, config: EffiMambaConfig, channels: int) -> None:
        super().__init__()
        self.config = config
        self.channels = channels
        self.norm = ChannelLayerNorm(channels)
        self.ssm = AwareSSM(config.ssm, channels)
        self.conv_depthwise = depthwise_conv(channels, config.kernel_size)
        self.conv_pointwise = PointwiseConv2d(channels, channels)
        hidden = max(channels // config.se_reduction, config.se_min_hidden)
        self.se_ssm = SqueezeExcite(channels, hidden)
        self.se_conv = SqueezeExcite(channels, hidden)
        self._scan_cache: Dict[Tuple[int, int, torch.device], Tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    def atrous_geometry(self, height: int, width: int, device: torch.device) -> Tuple[torch.Tensor, ...]:
        """For an even ``(H, W)``: orders ``(4, H*W/4)``, their concatenation and its inverse ``(H*W,)``."""
        key = (height, width, device)
        if key not in self._scan_cache:
            orders = atrous_orders(height, width, self.config.scan_line_axis, self.config.cross_directions)
            joined = concatenated_order(orders)
            inverse = inverse_order(joined)
            self._scan_cache[key] = (torch.stack(orders).to(device), joined.to(device), inverse.to(device))
        return self._scan_cache[key]

    def atrous_scan(self, n: torch.Tensor) -> torch.Tensor:
        """Four sub-lattice scans in one AwareSSM (one scan) call: ``(B, C, H, W) -> (B, C, H, W)``."""
        batch, channels, height, width = n.shape
        pad_h, pad_w = height % ATROUS_STRIDE, width % ATROUS_STRIDE
        if pad_h or pad_w:
            n = F.pad(n, (0, pad_w, 0, pad_h))
        padded_h, padded_w = height + pad_h, width + pad_w
        orders, joined, joined_inverse = self.atrous_geometry(padded_h, padded_w, n.device)
        sequences = grid_to_sequences(n, orders)  # (4, B, L/4, C)
        scanned = self.ssm.forward_patterns(sequences, None, (PATTERN_RASTER,) * orders.shape[0])
        # Sub-lattice k's outputs, in joined order, are positions k*L/4 .. (k+1)*L/4 of one sequence.
        joined_sequence = scanned.transpose(0, 1).reshape(batch, padded_h * padded_w, channels)
        grid = sequences_to_grid(joined_sequence[None], joined[None], padded_h, padded_w, joined_inverse[None])[0]
        return grid[:, :, :height, :width]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.channels:
            raise ValueError(f"expected (B, {self.channels}, H, W), got {tuple(x.shape)}")
        n = self.norm(x)
        ssm = self.atrous_scan(n)
        conv = F.silu(self.conv_pointwise(self.conv_depthwise(n)))
        return x + (self.se_ssm(ssm) + self.se_conv(conv)).to(x.dtype)
