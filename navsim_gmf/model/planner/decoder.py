"""DiffusionDrive-style truncated-diffusion trajectory decoder.

Shapes: B batch, K modes (anchors), P waypoints, D ``d_model``, A agent queries, E ego tokens.

``TruncatedDiffusionPlanner.forward(ego_query (B, 1, D), agent_queries (B, A, D),
bev_map (B, C_bev, H, W), status (B, S) or None)`` returns

- ``"trajectory"`` (B, P, 3): x, y (m), heading (rad) of the highest-scoring mode of the last layer;
- ``"mode_trajectories"`` (B, L, K, P, 3): every layer's every mode;
- ``"mode_logits"`` (B, L, K): classification logits;
- ``"mode_anchors"`` (B, K, P, 2): the anchors (m), which the loss needs to pick the positive mode.

In training mode the anchors are noised at one t in [0, T_trunc) per sample and decoded once; in
eval mode they are noised at a small t and denoised by a few DDIM steps. Targets are never needed.

The BEV map's convention (docs/contributing.md): rows = x (row 0 behind, x = -R), columns = y
(column 0 right, y = -R), covering [-R, R] metres on both axes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from navsim_gmf.model.heads import Float32LayerNorm, Float32MultiheadAttention, float32_or_wider
from navsim_gmf.model.planner.diffusion import DiffusionConfig, TruncatedDiffusion

XY_DIMS = 2
POSE_DIMS = 3  # x, y, heading
# Sine embeddings: frequency base (as Transformer / DETR) and the phase scale applied to the
# normalised coordinates in [-1, 1], so the lowest frequency spans about one period over the range.
SINE_TEMPERATURE = 10000.0
SINE_SCALE = 2.0 * math.pi
# Half the channels of a sinusoidal embedding are sines, half cosines.
SIN_COS = 2
WAYPOINT_EMBED_SPACES = ("metric", "normalised")


@dataclass
class PlannerConfig:
    """Truncated-diffusion planner (decoder) configuration."""

    # Width of the trajectory queries; 256 as DiffusionDrive / TransFuser (must equal the neck's).
    d_model: int = 256
    # Heads of the agent / ego cross-attention.
    num_heads: int = 8
    # FFN width of each decoder layer and hidden width of the timestep MLP.
    d_ffn: int = 1024
    dropout: float = 0.1
    # Cascade depth; 2 as DiffusionDrive (every layer supervised).
    num_layers: int = 2
    # K anchors and P waypoints; checked against the anchors given to the planner.
    num_modes: int = 20
    num_poses: int = 8
    # Channels of the sine embedding of one waypoint (half for x, half for y); 64 as DiffusionDrive.
    waypoint_embed_dim: int = 64
    # Coordinates the waypoint sine embedding sees: "metric" (metres, as DiffusionDrive, whose finest
    # period is 1 m) or "normalised" (the [-1, 1] diffusion space, finest period about 28 m: too
    # coarse to tell waypoints a metre apart; kept for ablation, see docs/planner.md).
    waypoint_embed_space: str = "metric"
    # Channels of the FPN BEV map (lifted to d_model by a 1x1 conv) and its metric half-extent (m).
    bev_channels: int = 64
    bev_range_m: float = 32.0
    # Deformable BEV sampling: heads, sampled points around each waypoint, and the radius (m) of the
    # initial ring of offsets (points start spread around the waypoint rather than on it).
    sampling_heads: int = 8
    sampling_points: int = 4
    offset_init_radius_m: float = 1.0
    # False: no learned offsets, sample exactly at the waypoints (DiffusionDrive's point sampler when
    # also sampling_heads = 1 and sampling_points = 1), for ablation.
    learn_offsets: bool = True
    # Status vector added as a second ego token (driving command reaches the planner directly);
    # 0 disables it and the planner takes the ego query only.
    status_dim: int = 8
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)

    def __post_init__(self) -> None:
        for name in ("d_model", "num_heads", "d_ffn", "num_layers", "num_modes", "num_poses",
                     "waypoint_embed_dim", "bev_channels", "sampling_heads", "sampling_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.status_dim < 0:
            raise ValueError(f"status_dim must be >= 0, got {self.status_dim}")
        if self.d_model % self.num_heads != 0:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by num_heads ({self.num_heads})")
        if self.d_model % self.sampling_heads != 0:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by sampling_heads ({self.sampling_heads})")
        if self.d_model % SIN_COS != 0:
            raise ValueError(f"d_model must be even (sinusoidal timestep embedding), got {self.d_model}")
        if self.waypoint_embed_dim % (XY_DIMS * SIN_COS) != 0:
            raise ValueError(f"waypoint_embed_dim must be divisible by 4, got {self.waypoint_embed_dim}")
        if self.waypoint_embed_space not in WAYPOINT_EMBED_SPACES:
            raise ValueError(f"waypoint_embed_space must be one of {WAYPOINT_EMBED_SPACES}, got {self.waypoint_embed_space!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.bev_range_m <= 0:
            raise ValueError(f"bev_range_m must be > 0, got {self.bev_range_m}")
        if not self.learn_offsets and self.sampling_points != 1:
            raise ValueError(f"sampling_points must be 1 when learn_offsets is False, got {self.sampling_points}")
        if self.offset_init_radius_m < 0:
            raise ValueError(f"offset_init_radius_m must be >= 0, got {self.offset_init_radius_m}")
        if isinstance(self.diffusion, Mapping):  # Hydra/OmegaConf may hand a plain mapping
            self.diffusion = DiffusionConfig(**self.diffusion)


# ----------------------------------------------------------------------------------------------
# Embeddings
# ----------------------------------------------------------------------------------------------
def sine_embedding(coords: torch.Tensor, channels_per_coord: int) -> torch.Tensor:
    """(..., C) coordinates -> (..., C * channels_per_coord) float32 sine/cosine features (interleaved)."""
    coords = coords.float()
    index = torch.arange(channels_per_coord, device=coords.device, dtype=torch.float32)
    freqs = SINE_TEMPERATURE ** (SIN_COS * torch.div(index, SIN_COS, rounding_mode="floor") / channels_per_coord)
    phase = coords[..., None] * SINE_SCALE / freqs
    embed = torch.stack([phase[..., 0::2].sin(), phase[..., 1::2].cos()], dim=-1).flatten(-2)
    return embed.flatten(-2)


def timestep_embedding(timesteps: torch.Tensor, dim: int) -> torch.Tensor:
    """(B,) integer timesteps -> (B, dim) float32 sinusoidal embedding (DDPM's)."""
    half = dim // SIN_COS
    freqs = torch.exp(
        -math.log(SINE_TEMPERATURE) * torch.arange(half, device=timesteps.device, dtype=torch.float32) / half
    )
    args = timesteps.float()[:, None] * freqs[None]
    return torch.cat([args.sin(), args.cos()], dim=-1)


# ----------------------------------------------------------------------------------------------
# BEV sampling
# ----------------------------------------------------------------------------------------------
def metric_to_grid(points_m: torch.Tensor, range_m: float) -> torch.Tensor:
    """(..., 2) (x, y) metres -> (..., 2) grid_sample coordinates (column = y, row = x), float32.

    With ``align_corners=False`` -1/+1 are the outer edges of the map, i.e. -R/+R metres, and rows
    (grid's second coordinate) grow with x while columns (first coordinate) grow with y.
    """
    points_m = float32_or_wider(points_m)
    return torch.stack([points_m[..., 1] / range_m, points_m[..., 0] / range_m], dim=-1)


def bev_bilinear_sample(value: torch.Tensor, points_m: torch.Tensor, range_m: float) -> torch.Tensor:
    """Bilinear sample of a BEV map at metric points (zero outside the map), via ``grid_sample``.

    :param value: (N, C, H, W) map covering [-range_m, range_m] on x (rows) and y (columns).
    :param points_m: (N, Q, S, 2) points (x, y) in metres.
    :return: (N, C, Q, S) in float32 (float64 inputs stay float64).
    """
    value = float32_or_wider(value)
    grid = metric_to_grid(points_m, range_m).to(value.dtype)
    with torch.autocast(device_type=value.device.type, enabled=False):
        return F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def bev_bilinear_sample_ref(value: torch.Tensor, points_m: torch.Tensor, range_m: float) -> torch.Tensor:
    """Plain reference of :func:`bev_bilinear_sample`: explicit per-point bilinear interpolation.

    Cell (i, j) has its centre at x = -R + (i + 0.5) * 2R / H, y = -R + (j + 0.5) * 2R / W.
    """
    num, channels, height, width = value.shape
    out = torch.zeros((num, channels) + tuple(points_m.shape[1:3]), dtype=value.dtype)
    for n in range(num):
        for q in range(points_m.shape[1]):
            for s in range(points_m.shape[2]):
                x_m, y_m = float(points_m[n, q, s, 0]), float(points_m[n, q, s, 1])
                row = (x_m + range_m) / (2 * range_m) * height - 0.5
                col = (y_m + range_m) / (2 * range_m) * width - 0.5
                row0, col0 = math.floor(row), math.floor(col)
                for dr in (0, 1):
                    for dc in (0, 1):
                        r, c = row0 + dr, col0 + dc
                        if 0 <= r < height and 0 <= c < width:
                            weight = (1 - abs(row - r)) * (1 - abs(col - c))
                            out[n, :, q, s] += weight * value[n, :, r, c]
    return out


class TrajectoryBEVSampler(nn.Module):
    """Deformable sampling of the BEV map around each mode's waypoints.

    For every mode query, ``sampling_heads`` heads each look at ``sampling_points`` learned offsets
    (metres) around each of the P waypoints; the P * points samples of a head are mixed by softmax
    weights (float32) predicted from the query. DiffusionDrive samples only at the waypoints; that is
    ``learn_offsets=False, sampling_heads=1, sampling_points=1``.

    query (B, K, D), points_m (B, K, P, 2), value (B, D, H, W) -> (B, K, D).
    """

    def __init__(self, config: PlannerConfig) -> None:
        super().__init__()
        self.config = config
        heads, points, poses = config.sampling_heads, config.sampling_points, config.num_poses
        self.offsets = nn.Linear(config.d_model, poses * heads * points * XY_DIMS) if config.learn_offsets else None
        self.weights = nn.Linear(config.d_model, heads * poses * points)
        self.output_proj = nn.Linear(config.d_model, config.d_model)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        # Uniform mixing weights at the start: every sample contributes equally.
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        if self.offsets is None:
            return
        cfg = self.config
        nn.init.zeros_(self.offsets.weight)
        # Initial offsets: point 0 on the waypoint, the others on a ring, rotated per head so heads
        # start looking in different directions.
        angles = torch.arange(cfg.sampling_heads * cfg.sampling_points, dtype=torch.float32)
        angles = angles * (2 * math.pi / (cfg.sampling_heads * cfg.sampling_points))
        ring = torch.stack([angles.cos(), angles.sin()], -1).view(cfg.sampling_heads, cfg.sampling_points, XY_DIMS)
        ring = ring * cfg.offset_init_radius_m
        ring[:, 0] = 0.0
        bias = ring[None].expand(cfg.num_poses, -1, -1, -1)
        with torch.no_grad():
            self.offsets.bias.copy_(bias.reshape(-1))

    def sampling_locations(self, query: torch.Tensor, points_m: torch.Tensor) -> torch.Tensor:
        """(B, K, D), (B, K, P, 2) -> (B, K, heads, P * points, 2) metric sampling locations."""
        cfg = self.config
        batch, modes = query.shape[:2]
        shape = (batch, modes, cfg.num_poses, cfg.sampling_heads, cfg.sampling_points, XY_DIMS)
        points = float32_or_wider(points_m)[:, :, :, None, None, :]
        if self.offsets is None:
            locations = points.expand(shape)
        else:
            locations = points + self.offsets(query).float().view(shape)
        return locations.permute(0, 1, 3, 2, 4, 5).reshape(
            batch, modes, cfg.sampling_heads, cfg.num_poses * cfg.sampling_points, XY_DIMS
        )

    def forward(self, query: torch.Tensor, points_m: torch.Tensor, value: torch.Tensor) -> torch.Tensor:  # noqa: D102
        cfg = self.config
        batch, modes, d_model = query.shape
        heads = cfg.sampling_heads
        samples = cfg.num_poses * cfg.sampling_points
        locations = self.sampling_locations(query, points_m)  # (B, K, h, S, 2)
        weight_logits = self.weights(query).float().view(batch, modes, heads, samples)
        with torch.autocast(device_type=query.device.type, enabled=False):
            weights = torch.softmax(weight_logits, dim=-1)
        head_values = value.reshape(batch * heads, d_model // heads, value.shape[-2], value.shape[-1])
        head_points = locations.permute(0, 2, 1, 3, 4).reshape(batch * heads, modes, samples, XY_DIMS)
        sampled = bev_bilinear_sample(head_values, head_points, cfg.bev_range_m)  # (B*h, C/h, K, S)
        head_weights = weights.permute(0, 2, 1, 3).reshape(batch * heads, 1, modes, samples)
        mixed = (sampled * head_weights).sum(-1)  # (B*h, C/h, K)
        mixed = mixed.view(batch, d_model, modes).transpose(1, 2).to(query.dtype)
        return self.output_proj(mixed)


# ----------------------------------------------------------------------------------------------
# Decoder layer
# ----------------------------------------------------------------------------------------------
class TrajectoryDecoderLayer(nn.Module):
    """BEV sampling -> agent cross-attention -> ego cross-attention -> FFN -> timestep FiLM -> heads.

    forward(query (B, K, D), points_m (B, K, P, 2), bev_value (B, D, H, W), agent_memory (B, A, D),
    ego_memory (B, E, D), time_embed (B, D)) -> (query (B, K, D), trajectories (B, K, P, 3) metric,
    logits (B, K)). Predicted x, y = input points + predicted metric offsets; heading = tanh * pi.
    """

    def __init__(self, config: PlannerConfig) -> None:
        super().__init__()
        d_model, cfg = config.d_model, config
        self.config = config
        self.bev_sampler = TrajectoryBEVSampler(config)
        self.agent_attention = Float32MultiheadAttention(d_model, cfg.num_heads, cfg.dropout)
        self.ego_attention = Float32MultiheadAttention(d_model, cfg.num_heads, cfg.dropout)
        self.ffn = nn.Sequential(
            nn.Linear(d_model, cfg.d_ffn), nn.ReLU(), nn.Dropout(cfg.dropout), nn.Linear(cfg.d_ffn, d_model)
        )
        self.norms = nn.ModuleList(Float32LayerNorm(d_model) for _ in range(4))
        self.dropout = nn.Dropout(cfg.dropout)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(d_model, SIN_COS * d_model))
        self.cls_head = nn.Sequential(nn.Linear(d_model, d_model), nn.ReLU(), nn.Linear(d_model, 1))
        self.reg_head = nn.Sequential(
            nn.Linear(d_model, d_model), nn.ReLU(), nn.Linear(d_model, cfg.num_poses * POSE_DIMS)
        )
        # FiLM starts as the identity so the untrained timestep signal does not scramble the queries.
        nn.init.zeros_(self.film[-1].weight)
        nn.init.zeros_(self.film[-1].bias)

    def forward(
        self,
        query: torch.Tensor,
        points_m: torch.Tensor,
        bev_value: torch.Tensor,
        agent_memory: torch.Tensor,
        ego_memory: torch.Tensor,
        time_embed: torch.Tensor,
    ) -> "tuple[torch.Tensor, torch.Tensor, torch.Tensor]":
        """See the class docstring."""
        norm_bev, norm_agent, norm_ego, norm_ffn = self.norms
        query = norm_bev(query + self.dropout(self.bev_sampler(query, points_m, bev_value)))
        query = norm_agent(query + self.dropout(self.agent_attention(query, agent_memory, agent_memory)))
        query = norm_ego(query + self.dropout(self.ego_attention(query, ego_memory, ego_memory)))
        query = norm_ffn(query + self.dropout(self.ffn(query)))
        scale, shift = self.film(time_embed).chunk(SIN_COS, dim=-1)
        query = query * (1.0 + scale[:, None]) + shift[:, None]
        logits = self.cls_head(query).squeeze(-1).float()
        batch, modes = query.shape[:2]
        reg = self.reg_head(query).float().view(batch, modes, self.config.num_poses, POSE_DIMS)
        xy = points_m.float() + reg[..., :XY_DIMS]
        heading = reg[..., XY_DIMS:].tanh() * math.pi
        return query, torch.cat([xy, heading], dim=-1), logits


# ----------------------------------------------------------------------------------------------
# Planner
# ----------------------------------------------------------------------------------------------
class TruncatedDiffusionPlanner(nn.Module):
    """Anchored truncated-diffusion planner with a cascade of trajectory decoder layers.

    :param config: planner config.
    :param anchors: (K, P, 2) anchors in metres; registered as a persistent buffer ("anchors") so they
        travel in the checkpoint (a loaded checkpoint's anchors replace the constructor's).
    """

    def __init__(self, config: PlannerConfig, anchors: torch.Tensor) -> None:
        super().__init__()
        anchors = torch.as_tensor(np.asarray(anchors) if not torch.is_tensor(anchors) else anchors)
        expected = (config.num_modes, config.num_poses, XY_DIMS)
        if tuple(anchors.shape) != expected:
            raise ValueError(f"anchors must have shape (num_modes, num_poses, 2) = {expected}, got {tuple(anchors.shape)}")
        if not torch.isfinite(anchors).all():
            raise ValueError("anchors contain NaN or infinite values")
        self.config = config
        self.diffusion = TruncatedDiffusion(config.diffusion)
        self.register_buffer("anchors", anchors.detach().float().clone(), persistent=True)
        d_model = config.d_model
        self.bev_proj = nn.Conv2d(config.bev_channels, d_model, kernel_size=1)
        self.trajectory_embed = nn.Sequential(
            nn.Linear(config.num_poses * config.waypoint_embed_dim, d_model), nn.ReLU(), nn.Linear(d_model, d_model)
        )
        self.time_mlp = nn.Sequential(nn.Linear(d_model, config.d_ffn), nn.Mish(), nn.Linear(config.d_ffn, d_model))
        self.status_encoding = nn.Linear(config.status_dim, d_model) if config.status_dim > 0 else None
        self.layers = nn.ModuleList(TrajectoryDecoderLayer(config) for _ in range(config.num_layers))

    # -- pieces ------------------------------------------------------------------------------------
    def _ego_memory(self, ego_query: torch.Tensor, status: Optional[torch.Tensor]) -> torch.Tensor:
        if self.status_encoding is None:
            return ego_query
        if status is None:
            raise ValueError(f"status (B, {self.config.status_dim}) is required when status_dim > 0")
        if status.shape != (ego_query.shape[0], self.config.status_dim):
            raise ValueError(f"status must be (B={ego_query.shape[0]}, {self.config.status_dim}), got {tuple(status.shape)}")
        status_token = self.status_encoding(status)[:, None].to(ego_query.dtype)
        return torch.cat([ego_query, status_token], dim=1)

    def decode(
        self,
        noisy_norm: torch.Tensor,
        timesteps: torch.Tensor,
        bev_value: torch.Tensor,
        agent_memory: torch.Tensor,
        ego_memory: torch.Tensor,
    ) -> "tuple[torch.Tensor, torch.Tensor]":
        """One pass of the cascade.

        :param noisy_norm: (B, K, P, 2) clipped normalised noisy trajectories.
        :param timesteps: (B,) int64 diffusion timesteps.
        :return: mode_trajectories (B, L, K, P, 3) metric, mode_logits (B, L, K).
        """
        cfg = self.config
        batch, modes = noisy_norm.shape[:2]
        points_m = self.diffusion.denormalise(noisy_norm)
        embedded = points_m if cfg.waypoint_embed_space == "metric" else noisy_norm
        embed = sine_embedding(embedded, cfg.waypoint_embed_dim // XY_DIMS)  # (B, K, P, E)
        query = self.trajectory_embed(embed.reshape(batch, modes, -1))
        time_embed = self.time_mlp(timestep_embedding(timesteps, cfg.d_model))
        trajectories: List[torch.Tensor] = []
        logits: List[torch.Tensor] = []
        for layer in self.layers:
            query, layer_traj, layer_logits = layer(query, points_m, bev_value, agent_memory, ego_memory, time_embed)
            trajectories.append(layer_traj)
            logits.append(layer_logits)
            # The next layer refines this layer's prediction; no gradient through the sampling points
            # (as DiffusionDrive), so each layer's regression is supervised on its own.
            points_m = layer_traj[..., :XY_DIMS].detach()
        return torch.stack(trajectories, dim=1), torch.stack(logits, dim=1)

    def forward(
        self,
        ego_query: torch.Tensor,
        agent_queries: torch.Tensor,
        bev_map: torch.Tensor,
        status: Optional[torch.Tensor] = None,
        num_inference_steps: Optional[int] = None,
    ) -> Dict[str, torch.Tensor]:
        """Plan.

        :param ego_query: (B, 1, D) ego query of the perception neck.
        :param agent_queries: (B, A, D) agent queries of the perception neck.
        :param bev_map: (B, bev_channels, H, W) FPN BEV map over +-bev_range_m.
        :param status: (B, status_dim) status vector; required iff ``status_dim > 0``.
        :param num_inference_steps: DDIM steps in eval mode (default: the config's).
        :return: dict, see the module docstring.
        """
        cfg = self.config
        if ego_query.dim() != 3 or ego_query.shape[1:] != (1, cfg.d_model):
            raise ValueError(f"ego_query must be (B, 1, {cfg.d_model}), got {tuple(ego_query.shape)}")
        batch = ego_query.shape[0]
        if agent_queries.dim() != 3 or agent_queries.shape[0] != batch or agent_queries.shape[2] != cfg.d_model:
            raise ValueError(f"agent_queries must be (B={batch}, A, {cfg.d_model}), got {tuple(agent_queries.shape)}")
        if bev_map.dim() != 4 or bev_map.shape[:2] != (batch, cfg.bev_channels):
            raise ValueError(f"bev_map must be (B={batch}, {cfg.bev_channels}, H, W), got {tuple(bev_map.shape)}")
        ego_memory = self._ego_memory(ego_query, status)
        bev_value = self.bev_proj(bev_map)
        anchors_norm = self.diffusion.normalise(self.anchors)[None].expand(batch, -1, -1, -1)

        if self.training:
            noisy, timesteps = self.diffusion.add_truncated_noise(anchors_norm)
            mode_trajectories, mode_logits = self.decode(
                self.diffusion.clip(noisy), timesteps, bev_value, agent_queries, ego_memory
            )
        else:
            last: Dict[str, torch.Tensor] = {}

            def model_fn(sample_norm: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
                last["traj"], last["logits"] = self.decode(sample_norm, timesteps, bev_value, agent_queries, ego_memory)
                return self.diffusion.normalise(last["traj"][:, -1, ..., :XY_DIMS])

            self.diffusion.denoise(
                model_fn, anchors_norm, num_inference_steps, self.diffusion.inference_generator(ego_query.device)
            )
            mode_trajectories, mode_logits = last["traj"], last["logits"]

        best = mode_logits[:, -1].argmax(dim=-1)
        trajectory = mode_trajectories[torch.arange(batch, device=best.device), -1, best]
        return {
            "trajectory": trajectory,
            "mode_trajectories": mode_trajectories,
            "mode_logits": mode_logits,
            "mode_anchors": self.anchors[None].expand(batch, -1, -1, -1),
        }
