"""TransFuser's perception neck and auxiliary heads (agents, BEV semantics).

Shapes (B = batch, D = ``d_model``, A = ``num_agents``):

- :class:`PerceptionNeck`: ``bev_feature (B, 512, 8, 8)``, ``status (B, 8)`` ->
  :class:`NeckOutput` ``ego_query (B, 1, D)``, ``agent_queries (B, A, D)``, ``bev_tokens (B, D, 8, 8)``.
- :class:`AgentHead`: ``agent_queries (B, A, D)`` -> agent states (B, A, 5) and labels (B, A).
- :class:`BEVSemanticHead`: ``bev_feature_upscale (B, 64, 64, 64)`` -> BEV logits (B, 7, 128, 256).
(Keys and shapes: ``navsim_gmf.model.outputs``.)

Attention softmaxes and layer norms run in float32 under autocast (:class:`Float32MultiheadAttention`,
``ops.numerics.Float32LayerNorm``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Dict, NamedTuple, Optional

import torch
import torch.nn.functional as F
from torch import nn

from navsim_gmf.geometry import NAVSIM_GEOMETRY, fill_unset
from navsim_gmf.model.outputs import AGENT_LABELS_KEY, AGENT_STATES_KEY, BEV_SEMANTIC_MAP_KEY
from navsim_gmf.ops.numerics import Float32LayerNorm, attention_float32
from navsim_gmf.common.validation import (
    reject_non_finite,
    require_at_least,
    require_divisible,
    require_fraction,
    require_one_of,
    require_positive,
    set_fields,
)

# Agent state layout, as NAVSIM's BoundingBox2DIndex: x, y, heading, length, width.
AGENT_STATE_DIM = 5
AGENT_XY = slice(0, 2)
AGENT_HEADING = 2
AGENT_SIZE = slice(3, 5)
BEV_HEAD_MODES = ("front_crop", "transfuser")
# TransFuser's / DiffusionDrive's query width (tf_d_model), its agent slots and its FPN BEV width.
TRANSFUSER_D_MODEL = 256
NAVSIM_NUM_AGENTS = 30
FPN_BEV_CHANNELS = 64
# Channels of a ResNet-18/34's last stage, which the perception neck tokenises.
RESNET34_LAST_STAGE_CHANNELS = 512
# nn.MultiheadAttention stacks the q, k and v input projections into one (3D, D) matrix.
MHA_STACKED_PROJECTIONS = 3
CONV3_PADDING = 1


class Float32MultiheadAttention(nn.Module):
    """Multi-head attention whose scores and softmax run in float32 (batch_first).

    Projections run in the autocast dtype; the score matrix, softmax and weighted sum are float32, so
    fp16 training cannot overflow the logits. Equivalent to ``nn.MultiheadAttention(batch_first=True)``
    (tested in float64), initialised as it is, and with its dropout on the attention weights as an
    ``nn.Dropout`` module (``attention_dropout``), so every random draw of the model is a module's.
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if d_model % num_heads != 0:
            raise ValueError(f"d_model={d_model} must be divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.head_dim = d_model // num_heads
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.out_proj = nn.Linear(d_model, d_model)
        self.attention_dropout = nn.Dropout(dropout)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        # nn.MultiheadAttention's init: one Xavier-uniform draw over the stacked (3D, D) input
        # projection, i.e. each of q, k, v uniform in +-sqrt(6 / (D + 3D)); zero biases; the output
        # projection keeps nn.Linear's weight init with a zero bias.
        d_model = self.q_proj.in_features
        bound = math.sqrt(6.0 / (d_model + MHA_STACKED_PROJECTIONS * d_model))
        for proj in (self.q_proj, self.k_proj, self.v_proj):
            nn.init.uniform_(proj.weight, -bound, bound)
            nn.init.zeros_(proj.bias)
        nn.init.zeros_(self.out_proj.bias)

    def forward(
        self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, key_padding_mask: Optional[torch.Tensor] = None
    ) -> torch.Tensor:
        """query (B, Lq, D), key/value (B, Lk, D), key_padding_mask (B, Lk) True = ignore -> (B, Lq, D)."""
        batch, len_q, d_model = query.shape
        len_k = key.shape[1]
        q = self.q_proj(query).view(batch, len_q, self.num_heads, self.head_dim).transpose(1, 2)
        k = self.k_proj(key).view(batch, len_k, self.num_heads, self.head_dim).transpose(1, 2)
        v = self.v_proj(value).view(batch, len_k, self.num_heads, self.head_dim).transpose(1, 2)
        # The explicit path: nn.MultiheadAttention's arithmetic (DiffusionDrive parity).
        mixed, _ = attention_float32(q, k, v, self.attention_dropout, key_padding_mask, fused=False)
        # nn.MultiheadAttention(batch_first=True) computes the output sequence-first and returns a
        # (B, Lq, D) view of (Lq, B, D) memory. The same layout here makes a following nn.Dropout draw
        # its mask in the same memory order, so seeded training matches DiffusionDrive's mask for mask.
        mixed = mixed.to(v.dtype).permute(2, 0, 1, 3).reshape(len_q, batch, d_model)
        return self.out_proj(mixed).transpose(0, 1)


def clones(module: nn.Module, count: int) -> nn.ModuleList:
    """``count`` deep copies of ``module``: identical initial weights, as ``nn.TransformerDecoder`` and
    DiffusionDrive's cascade build their layers."""
    return nn.ModuleList(copy.deepcopy(module) for _ in range(count))


class TransformerDecoderLayer(nn.Module):
    """Post-norm decoder layer (self-attention, cross-attention, ReLU FFN), as ``nn.TransformerDecoderLayer``
    with ``batch_first=True`` but with float32 softmax and norms."""

    def __init__(self, d_model: int, num_heads: int, d_ffn: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = Float32MultiheadAttention(d_model, num_heads, dropout)
        self.cross_attn = Float32MultiheadAttention(d_model, num_heads, dropout)
        self.linear1 = nn.Linear(d_model, d_ffn)
        self.linear2 = nn.Linear(d_ffn, d_model)
        self.norm1 = Float32LayerNorm(d_model)
        self.norm2 = Float32LayerNorm(d_model)
        self.norm3 = Float32LayerNorm(d_model)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """x (B, L, D), memory (B, M, D) -> (B, L, D)."""
        x = self.norm1(x + self.dropout(self.self_attn(x, x, x)))
        x = self.norm2(x + self.dropout(self.cross_attn(x, memory, memory)))
        ffn = self.linear2(self.dropout(F.relu(self.linear1(x))))
        return self.norm3(x + self.dropout(ffn))


@dataclass
class PerceptionNeckConfig:
    """TransFuser's query decoder over the fused 8x8 BEV tokens and the status token.

    ``bev_channels``, ``bev_token_height`` / ``bev_token_width`` and ``num_agents`` are derived by
    ``GMFDriveConfig`` (the LiDAR branch's last stage, the LiDAR grid / 32, the agent targets); unset
    in a config built on its own, they take NAVSIM's values (:meth:`resolved`).
    """

    # Channels of the backbone's fused LiDAR-branch map (ResNet-34 stage 4: 512). Derived.
    bev_channels: Optional[int] = None
    # Spatial size of that map (tokens): 8x8 for a 256x256 LiDAR grid at stride 32. Derived.
    bev_token_height: Optional[int] = None
    bev_token_width: Optional[int] = None
    # Status vector: driving command (4) + velocity (2) + acceleration (2).
    status_dim: int = 8
    # Transformer width, heads, FFN width, depth and dropout: TransFuser's values (tf_dropout = 0).
    # d_model is the width of every query: the agent head and the planner take it from here.
    d_model: int = TRANSFUSER_D_MODEL
    num_heads: int = 8
    d_ffn: int = 1024
    num_layers: int = 3
    dropout: float = 0.0
    # Agent queries (NAVSIM's 30 bounding-box targets); one ego query is added. Derived.
    num_agents: Optional[int] = None

    def __post_init__(self) -> None:
        reject_non_finite(self)
        require_at_least(self, 1, "status_dim", "d_model", "num_heads", "d_ffn", "num_layers",
                         *set_fields(self, "bev_channels", "bev_token_height", "bev_token_width", "num_agents"))
        require_divisible(self, "d_model", "num_heads")
        require_fraction(self, "dropout")

    def resolved(self) -> "PerceptionNeckConfig":  # noqa: D102
        token_rows, token_columns = NAVSIM_GEOMETRY.token_grid
        return fill_unset(self, {"bev_channels": RESNET34_LAST_STAGE_CHANNELS, "bev_token_height": token_rows,
                                 "bev_token_width": token_columns, "num_agents": NAVSIM_NUM_AGENTS})


class NeckOutput(NamedTuple):
    """Outputs of :class:`PerceptionNeck`."""

    # (B, 1, D): the ego query, the planner's conditioning.
    ego_query: torch.Tensor
    # (B, A, D): one query per agent slot.
    agent_queries: torch.Tensor
    # (B, D, h, w): the BEV key/value tokens (downscaled map + positional embedding) as a map;
    # DiffusionDrive's planner upsamples them into its BEV value map.
    bev_tokens: torch.Tensor


class PerceptionNeck(nn.Module):
    """64 BEV tokens + 1 status token (learned positional embedding) decoded by 1 + A learned queries.

    TransFuser's / DiffusionDrive's: the embeddings start N(0, 1) (``nn.Embedding``'s init) and the
    decoder layers are copies of one layer (``nn.TransformerDecoder``'s init).
    """

    def __init__(self, config: PerceptionNeckConfig) -> None:
        super().__init__()
        config = config.resolved()
        self.config = config
        num_tokens = config.bev_token_height * config.bev_token_width + 1
        self.bev_downscale = nn.Conv2d(config.bev_channels, config.d_model, kernel_size=1)
        self.status_encoding = nn.Linear(config.status_dim, config.d_model)
        self.keyval_embedding = nn.Parameter(torch.randn(num_tokens, config.d_model))
        self.query_embedding = nn.Parameter(torch.randn(1 + config.num_agents, config.d_model))
        layer = TransformerDecoderLayer(config.d_model, config.num_heads, config.d_ffn, config.dropout)
        self.layers = clones(layer, config.num_layers)

    def forward(self, bev_feature: torch.Tensor, status: torch.Tensor) -> NeckOutput:
        """bev_feature (B, C, h, w), status (B, S) -> :class:`NeckOutput`."""
        cfg = self.config
        expected = (cfg.bev_channels, cfg.bev_token_height, cfg.bev_token_width)
        if bev_feature.dim() != 4 or tuple(bev_feature.shape[1:]) != expected:
            raise ValueError(f"bev_feature must be (B, {expected[0]}, {expected[1]}, {expected[2]}), got {tuple(bev_feature.shape)}")
        if status.dim() != 2 or status.shape != (bev_feature.shape[0], cfg.status_dim):
            raise ValueError(f"status must be (B={bev_feature.shape[0]}, {cfg.status_dim}), got {tuple(status.shape)}")
        batch = bev_feature.shape[0]
        bev_tokens = self.bev_downscale(bev_feature).flatten(2).transpose(1, 2)
        status_token = self.status_encoding(status)[:, None]
        keyval = torch.cat([bev_tokens, status_token], dim=1) + self.keyval_embedding[None]
        queries = self.query_embedding[None].expand(batch, -1, -1)
        for layer in self.layers:
            queries = layer(queries, keyval)
        token_map = keyval[:, :-1].transpose(1, 2).reshape(batch, cfg.d_model, cfg.bev_token_height, cfg.bev_token_width)
        return NeckOutput(ego_query=queries[:, :1], agent_queries=queries[:, 1:], bev_tokens=token_map)


@dataclass
class AgentHeadConfig:
    """TransFuser's per-query box regression and existence logit (``d_model`` and ``xy_range_m``
    derived by ``GMFDriveConfig`` from the neck and the LiDAR grid; NAVSIM's when unset)."""

    d_model: Optional[int] = None
    # Hidden width of the state MLP.
    d_ffn: int = 1024
    # Agent centres are squashed to +-this many metres: the LiDAR half extent (the agent targets').
    xy_range_m: Optional[float] = None

    def __post_init__(self) -> None:
        reject_non_finite(self)
        require_at_least(self, 1, "d_ffn", *set_fields(self, "d_model"))
        require_positive(self, *set_fields(self, "xy_range_m"))

    def resolved(self) -> "AgentHeadConfig":  # noqa: D102
        return fill_unset(self, {"d_model": TRANSFUSER_D_MODEL, "xy_range_m": NAVSIM_GEOMETRY.half_extent})


class AgentHead(nn.Module):
    """agent_queries (B, A, D) -> agent_states (B, A, 5) [x, y, heading, length, width], agent_labels (B, A)."""

    def __init__(self, config: AgentHeadConfig) -> None:
        super().__init__()
        config = config.resolved()
        self.config = config
        self.mlp_states = nn.Sequential(
            nn.Linear(config.d_model, config.d_ffn), nn.ReLU(), nn.Linear(config.d_ffn, AGENT_STATE_DIM)
        )
        self.mlp_label = nn.Linear(config.d_model, 1)

    def forward(self, agent_queries: torch.Tensor) -> Dict[str, torch.Tensor]:  # noqa: D102
        raw = self.mlp_states(agent_queries).float()
        xy = raw[..., AGENT_XY].tanh() * self.config.xy_range_m
        heading = raw[..., AGENT_HEADING : AGENT_HEADING + 1].tanh() * math.pi
        states = torch.cat([xy, heading, raw[..., AGENT_SIZE]], dim=-1)
        labels = self.mlp_label(agent_queries).squeeze(-1).float()
        return {AGENT_STATES_KEY: states, AGENT_LABELS_KEY: labels}


@dataclass
class BEVSemanticHeadConfig:
    """BEV semantic segmentation head on the FPN BEV map.

    ``in_channels`` (the FPN width), the output grid and the metric extent are derived by
    ``GMFDriveConfig`` from the backbone, the targets and the LiDAR grid; NAVSIM's when unset.
    """

    # Channels of the FPN BEV map. Derived.
    in_channels: Optional[int] = None
    # NAVSIM/TransFuser's 7 classes (background, road, walkway, centerline, static, vehicle, pedestrian).
    num_classes: int = 7
    # Target grid (pixels): 128 rows (x from 0 to 32 m) x 256 columns (y from -32 to 32 m). Derived.
    output_height: Optional[int] = None
    output_width: Optional[int] = None
    # Metric extent: the map covers x, y in [-map_range_m, map_range_m]; a target pixel is
    # target_pixel_size_m wide with row 0 at x = 0 (front half only) and column 0 at y = -map_range_m.
    # Derived.
    map_range_m: Optional[float] = None
    target_pixel_size_m: Optional[float] = None
    # "transfuser" (TransFuser's and DiffusionDrive's): upsample the full +-32 m map onto the
    # front-half target, a spatial mismatch the original has. "front_crop" (ours, an ablation): crop
    # the map's front half (x >= 0) before upsampling, so each target pixel sees the map cell at
    # its own place.
    mode: str = "transfuser"

    def __post_init__(self) -> None:
        reject_non_finite(self)
        require_at_least(self, 1, "num_classes", *set_fields(self, "in_channels", "output_height", "output_width"))
        require_one_of(self, "mode", BEV_HEAD_MODES)
        require_positive(self, *set_fields(self, "map_range_m", "target_pixel_size_m"))
        if self.mode == "front_crop" and None not in (self.output_height, self.output_width, self.map_range_m,
                                                     self.target_pixel_size_m):
            height_m = self.output_height * self.target_pixel_size_m
            width_m = self.output_width * self.target_pixel_size_m
            if not math.isclose(height_m, self.map_range_m) or not math.isclose(width_m, 2 * self.map_range_m):
                raise ValueError(
                    f"mode 'front_crop' needs the target to span exactly the map's front half: "
                    f"output_height*target_pixel_size_m={height_m} m must equal map_range_m={self.map_range_m} "
                    f"and output_width*target_pixel_size_m={width_m} m must equal 2*map_range_m"
                )

    def resolved(self) -> "BEVSemanticHeadConfig":  # noqa: D102
        radius, pixel = NAVSIM_GEOMETRY.half_extent, NAVSIM_GEOMETRY.resolution
        return fill_unset(self, {"in_channels": FPN_BEV_CHANNELS, "output_height": int(round(radius / pixel)),
                                 "output_width": int(round(2 * radius / pixel)), "map_range_m": radius,
                                 "target_pixel_size_m": pixel})


class BEVSemanticHead(nn.Module):
    """bev_feature_upscale (B, C, H, W) -> {"bev_semantic_map": (B, num_classes, out_h, out_w)} logits."""

    def __init__(self, config: BEVSemanticHeadConfig) -> None:
        super().__init__()
        config = config.resolved()
        self.config = config
        self.conv = nn.Conv2d(config.in_channels, config.in_channels, kernel_size=3, padding=CONV3_PADDING)
        self.classifier = nn.Conv2d(config.in_channels, config.num_classes, kernel_size=1)

    def align_to_target(self, logits: torch.Tensor) -> torch.Tensor:
        """Map-resolution (B, C, H, W) over +-map_range_m -> target grid (B, C, out_h, out_w).

        In "front_crop" mode the rows with x >= 0 (the upper half: row 0 is behind) are kept, so the
        crop spans x in [0, R), y in [-R, R) exactly like the target, and a bilinear upsample with
        align_corners=False maps pixel centres onto cell centres.
        """
        size = (self.config.output_height, self.config.output_width)
        if self.config.mode == "front_crop":
            height = logits.shape[-2]
            if height % 2 != 0:
                raise ValueError(f"front_crop needs an even BEV map height, got {height}")
            logits = logits[..., height // 2 :, :]
        return F.interpolate(logits, size=size, mode="bilinear", align_corners=False)

    def forward(self, bev_feature_upscale: torch.Tensor) -> Dict[str, torch.Tensor]:  # noqa: D102
        if bev_feature_upscale.dim() != 4 or bev_feature_upscale.shape[1] != self.config.in_channels:
            raise ValueError(
                f"bev_feature_upscale must be (B, {self.config.in_channels}, H, W), got {tuple(bev_feature_upscale.shape)}"
            )
        logits = self.classifier(F.relu(self.conv(bev_feature_upscale)))
        return {BEV_SEMANTIC_MAP_KEY: self.align_to_target(logits)}
