"""The memorisation guard: can a configuration fit a handful of fixed samples?

A planner that cannot memorise eight samples cannot learn navtrain, and the check takes minutes on a
CPU, so it guards every change to the planner, the fusion or the losses. The samples are built so
that the expert path follows from the ego status alone: sample i drives at a speed between 2 and
12 m/s on an arc whose curvature follows its driving command (left +0.015 1/m, right -0.015 1/m,
straight or unknown: straight), while the camera and LiDAR tensors are fixed random noise. Every
sample is in every batch; plans are taken in eval mode on the same samples.

The anchors are 20 arcs (5 speeds x 4 curvatures) none of which is an expert path, so low errors need
the regression, not just the choice of the nearest anchor.

``memorise(config, steps=...)`` trains a fresh agent and returns :class:`MemorisationResult`. The CI
test (tests/test_memorise.py) and the DiffusionDrive calibration (docs/planner.md) use it. torch and
the network are imported inside the functions, so ``navsim-gmf memorise --help`` answers at once.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from navsim_gmf.features.keys import (
    AGENT_LABELS_KEY,
    AGENT_STATES_KEY,
    BEV_SEMANTIC_KEY,
    CAMERA_FEATURE_KEY,
    LIDAR_FEATURE_KEY,
    STATUS_FEATURE_KEY,
    TRAJECTORY_KEY,
)
from navsim_gmf.features.status import DRIVING_COMMAND_SIZE
from navsim_gmf.tools.cli import positive_int, subcommand_parser
from navsim_gmf.tools.threads import set_threads

if TYPE_CHECKING:
    import torch

NUM_SAMPLES = 8
NUM_POSES = 8
POSE_INTERVAL_S = 0.5
MIN_SPEED_MPS, MAX_SPEED_MPS = 2.0, 12.0
# Driving command index -> path curvature (1/m): left, straight, right, unknown (straight).
COMMAND_CURVATURE_PER_M = (0.015, 0.0, -0.015, 0.0)
# The anchor arcs: none equals an expert path (speeds and curvatures fall between the experts').
ANCHOR_SPEEDS_MPS = (1.5, 4.5, 7.5, 10.5, 13.5)
ANCHOR_CURVATURES_PER_M = (-0.03, -0.01, 0.01, 0.03)
# Below this |curvature * arc length| the straight-line limit is used (avoids 0/0).
STRAIGHT_LIMIT = 1e-9
# AdamW as in the issue that set up the guard: lr 1e-3, weight decay 1e-4, full batch.
DEFAULT_STEPS = 400
DEFAULT_LR = 1e-3
DEFAULT_WEIGHT_DECAY = 1e-4
# "constant" (the guard's original setting) or "cosine": decay to 0 over the steps, so the result is
# the end of a settled run rather than a snapshot of a noisy walk (the CI test's choice).
LR_SCHEDULES = ("constant", "cosine")
# Eval noise seeds the plans are averaged over (the planner's inference noise).
DEFAULT_EVAL_SEEDS = tuple(range(10))
# The CI-sized setting on top of the small_cpu preset: narrow ResNet-18 stages (the demo's), a
# 32 x 128 camera (1 x 4 tokens at stride 32), 2 m LiDAR cells (32 x 32 inputs, 1 x 1 BEV tokens, an
# 8 x 8 FPN map) and a 32 x 64 BEV target at 1 m (the grids follow from these sizes). A step then takes ~0.13 s (DiffusionDrive's
# network) and ~0.33 s (GMF-Drive) on one core, against ~2 s at small_cpu's own sizes.
CI_STAGE_CHANNELS = (16, 32, 64, 128)
CI_CAMERA_SIZE = (32, 128)
CI_LIDAR_RESOLUTION_M = 2.0
CI_BEV_TARGET = (32, 64)
CI_BEV_PIXEL_M = 1.0
CI_NUM_SAMPLES = 4
CI_STEPS = 300
# The two networks the CI guard trains: DiffusionDrive's (agent=gmf_drive_diffusiondrive) and ours.
CI_REFERENCES: Dict[str, Dict[str, Any]] = {
    "diffusiondrive": {"features": {"pillars": {"kind": "histogram"}}, "backbone": {"fusion": {"variant": "sa"}}},
    "gmf_drive": {},
}


# Ways to break the planner on purpose (the guard's own test): None, or see :func:`memorise`.
BREAKS = (None, "no_regression", "shuffled_anchors")


def arc(speed: float, curvature: float, num_poses: int = NUM_POSES, dt: float = POSE_INTERVAL_S) -> np.ndarray:
    """(P, 3) x, y, heading of a constant-speed, constant-curvature path from the origin."""
    distance = speed * dt * np.arange(1, num_poses + 1, dtype=np.float64)
    poses = np.zeros((num_poses, 3))
    if abs(curvature) * distance[-1] < STRAIGHT_LIMIT:
        poses[:, 0] = distance
    else:
        poses[:, 0] = np.sin(curvature * distance) / curvature
        poses[:, 1] = (1.0 - np.cos(curvature * distance)) / curvature
        poses[:, 2] = curvature * distance
    return poses


def arc_anchor_set() -> np.ndarray:
    """(20, P, 2) float32 anchors: every speed x curvature of the anchor grid."""
    return np.stack([arc(v, c)[:, :2] for v in ANCHOR_SPEEDS_MPS for c in ANCHOR_CURVATURES_PER_M]).astype(np.float32)


def memorisation_batch(
    camera_shape: Sequence[int], lidar_shape: Sequence[int], target_bev_shape: Sequence[int],
    num_agents: int, num_samples: int = NUM_SAMPLES, seed: int = 0,
) -> Tuple[Dict[str, torch.Tensor], Dict[str, torch.Tensor]]:
    """The fixed samples as one batch: (features, targets), shapes as the agent's builders give them.

    :param camera_shape: (3, H, W); :param lidar_shape: (C, H, W); :param target_bev_shape: (H, W).
    """
    import torch

    generator = torch.Generator().manual_seed(seed)
    speeds = np.linspace(MIN_SPEED_MPS, MAX_SPEED_MPS, num_samples)
    commands = np.arange(num_samples) % DRIVING_COMMAND_SIZE
    status = torch.zeros(num_samples, 8)
    status[torch.arange(num_samples), torch.as_tensor(commands)] = 1.0
    status[:, DRIVING_COMMAND_SIZE] = torch.as_tensor(speeds, dtype=torch.float32)
    trajectory = np.stack([arc(v, COMMAND_CURVATURE_PER_M[c]) for v, c in zip(speeds, commands)])
    features = {
        CAMERA_FEATURE_KEY: torch.rand(num_samples, *camera_shape, generator=generator),
        LIDAR_FEATURE_KEY: torch.rand(num_samples, *lidar_shape, generator=generator),
        STATUS_FEATURE_KEY: status,
    }
    targets = {
        TRAJECTORY_KEY: torch.as_tensor(trajectory, dtype=torch.float32),
        AGENT_STATES_KEY: torch.zeros(num_samples, num_agents, 5),
        AGENT_LABELS_KEY: torch.zeros(num_samples, num_agents, dtype=torch.bool),
        BEV_SEMANTIC_KEY: torch.zeros(num_samples, *target_bev_shape, dtype=torch.long),
    }
    return features, targets


def plan_errors(
    plans: torch.Tensor, modes: Optional[torch.Tensor], expert: torch.Tensor, anchors: Optional[torch.Tensor] = None
) -> Dict[str, float]:
    """L2 (m) of the chosen plans (B, P, 3) and of the best of the modes (B, K, P, 3) to the expert.

    ``l2`` is the mean over samples and poses, ``l2_final`` the mean over samples at the last pose;
    ``best_*`` the same for the mode with the smallest mean L2, per sample. With ``anchors`` (K, P, 2),
    ``winner_match`` is the fraction of samples whose best mode is the mode of the anchor nearest to
    the expert: the one mode the winner-takes-all loss regresses, so it must be the one that lands.
    """
    import torch

    distance = torch.linalg.norm(plans[..., :2] - expert[..., :2], dim=-1)
    errors = {"l2": float(distance.mean()), "l2_final": float(distance[:, -1].mean())}
    if modes is not None:
        mode_distance = torch.linalg.norm(modes[..., :2] - expert[:, None, :, :2], dim=-1)  # (B, K, P)
        best = mode_distance.mean(-1).argmin(-1)
        chosen = mode_distance[torch.arange(len(best)), best]
        errors.update(best_l2=float(chosen.mean()), best_l2_final=float(chosen[:, -1].mean()))
        if anchors is not None:
            nearest = torch.linalg.norm(anchors[None] - expert[:, None, :, :2], dim=-1).mean(-1).argmin(-1)
            errors["winner_match"] = float((best == nearest).float().mean())
    return errors


def nearest_anchor_errors(anchors: torch.Tensor, expert: torch.Tensor) -> Dict[str, float]:
    """The errors of picking the nearest anchor without any regression (the bar to beat)."""
    return plan_errors(expert, anchors[None].expand(len(expert), -1, -1, -1), expert)


@dataclass
class MemorisationResult:
    """Plan errors (m) and the winner match (a fraction) averaged over the eval noise seeds, and the
    training record (see :func:`plan_errors`)."""

    l2: float
    l2_final: float
    best_l2: float
    best_l2_final: float
    winner_match: float
    nearest_anchor_l2: float
    losses: List[float]
    steps: int


def ci_overrides(reference: str) -> Dict[str, Any]:
    """The small_cpu preset at the CI guard's sizes, for "diffusiondrive" or "gmf_drive"."""
    from omegaconf import OmegaConf

    from navsim_gmf.tools.presets import preset

    if reference not in CI_REFERENCES:
        raise KeyError(f"unknown reference {reference!r}; known: {sorted(CI_REFERENCES)}")
    sizes = {
        "features": {"camera": {"output_height": CI_CAMERA_SIZE[0], "output_width": CI_CAMERA_SIZE[1]},
                     "pillars": {"resolution": CI_LIDAR_RESOLUTION_M}},
        "backbone": {"stage_channels": list(CI_STAGE_CHANNELS)},
        "targets": {"bev_pixel_size": CI_BEV_PIXEL_M},
    }
    merged = OmegaConf.merge(OmegaConf.create(preset("small_cpu")), OmegaConf.create(sizes),
                             OmegaConf.create(CI_REFERENCES[reference]))
    return OmegaConf.to_container(merged)


def memorise(
    overrides: Mapping[str, Any],
    steps: int = DEFAULT_STEPS,
    lr: float = DEFAULT_LR,
    weight_decay: float = DEFAULT_WEIGHT_DECAY,
    seed: int = 0,
    eval_seeds: Sequence[int] = DEFAULT_EVAL_SEEDS,
    break_planner: Optional[str] = None,
    lr_schedule: str = "constant",
    num_samples: int = NUM_SAMPLES,
    threads: Optional[int] = None,
) -> MemorisationResult:
    """Train a fresh agent of ``overrides`` (a GMFDriveConfig mapping) on the fixed samples and plan.

    :param threads: torch and numba threads (None: leave them); 1 when runs go side by side.
    :param break_planner: for the guard's own test: "no_regression" (regression loss weight 0) or
        "shuffled_anchors" (the loss picks its positive mode among permuted anchors, so the mode it
        supervises is not the one that started nearest to the expert).
    """
    import torch

    from navsim_gmf.agent import GMFDriveAgent  # the tool imports the agent, never the reverse
    from navsim_gmf.model.outputs import MODE_ANCHORS_KEY, PlannerOutput

    if lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {lr_schedule!r}")
    if break_planner not in BREAKS:
        raise ValueError(f"break_planner must be one of {BREAKS}, got {break_planner!r}")
    if threads is not None:
        set_threads(threads)
    overrides = dict(overrides)
    if break_planner == "no_regression":
        overrides["loss"] = {**dict(overrides.get("loss", {})), "trajectory_reg_weight": 0.0}
    # Built with the built-in set so that no file is needed; the guard's arcs replace it below.
    overrides.update(use_builtin_anchors=True, anchors_path=None)
    torch.manual_seed(seed)
    agent = GMFDriveAgent(overrides)
    anchors = torch.as_tensor(arc_anchor_set())
    with torch.no_grad():
        agent.model.planner.anchors.copy_(anchors)
    config = agent.config
    features, targets = memorisation_batch(
        config.features.camera.output_shape,
        (config.features.pillars.num_channels, *config.features.pillars.grid_shape),
        (config.targets.bev_height, config.targets.bev_width),
        config.targets.max_agents,
        num_samples=num_samples,
        seed=seed,
    )
    permutation = torch.randperm(len(anchors), generator=torch.Generator().manual_seed(seed))
    optimiser = torch.optim.AdamW(agent.parameters(), lr=lr, weight_decay=weight_decay)
    factor = (lambda step: 0.5 * (1.0 + math.cos(math.pi * step / steps))) if lr_schedule == "cosine" else (lambda step: 1.0)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimiser, factor)
    losses: List[float] = []
    agent.train()
    for _ in range(steps):
        predictions = agent(features)
        if break_planner == "shuffled_anchors":
            predictions = {**predictions, MODE_ANCHORS_KEY: predictions[MODE_ANCHORS_KEY][:, permutation]}
        loss = agent.compute_loss(features, targets, predictions)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        scheduler.step()
        losses.append(float(loss.detach()))
    agent.eval()
    per_seed = []
    diffusion = agent.model.planner.diffusion
    original_seed = diffusion.config.inference_noise_seed
    try:
        with torch.no_grad():
            for eval_seed in eval_seeds:
                diffusion.config.inference_noise_seed = int(eval_seed)
                plan = PlannerOutput.from_predictions(agent(features))
                per_seed.append(plan_errors(plan.trajectory, plan.last_layer_modes, targets[TRAJECTORY_KEY], anchors))
    finally:
        diffusion.config.inference_noise_seed = original_seed
    mean = {key: float(np.mean([errors[key] for errors in per_seed])) for key in per_seed[0]}
    nearest = nearest_anchor_errors(anchors, targets[TRAJECTORY_KEY])["best_l2"]
    return MemorisationResult(nearest_anchor_l2=nearest, losses=losses, steps=steps, **mean)


def memorise_parser() -> argparse.ArgumentParser:
    """``navsim-gmf memorise [--ci REFERENCE | --preset small_cpu] [--set key=value ...]``."""
    from navsim_gmf.tools.presets import PRESETS

    parser = subcommand_parser("memorise", epilog=__doc__.split("\n\n")[1].replace("``", "").replace(":class:", ""))
    parser.add_argument("--preset", default="small_cpu", choices=sorted(PRESETS), help="named override set")
    parser.add_argument("--ci", choices=sorted(CI_REFERENCES), default=None,
                        help="the CI guard's setting instead (tests/test_memorise.py): this reference at the CI "
                             f"sizes, {CI_NUM_SAMPLES} samples, {CI_STEPS} steps, cosine lr (default: none, --preset)")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                        help="a GMFDriveConfig override, e.g. backbone.fusion.variant=sa (repeatable) (default: none)")
    parser.add_argument("--steps", metavar="N", type=positive_int, default=None,
                        help=f"training steps (default: {DEFAULT_STEPS}; with --ci {CI_STEPS})")
    parser.add_argument("--lr", metavar="LR", type=float, default=DEFAULT_LR, help="AdamW learning rate")
    parser.add_argument("--seed", metavar="S", type=int, default=0, help="initialisation and data seed")
    return parser


def memorise_main(argv: Optional[Sequence[str]] = None) -> int:
    """``navsim-gmf memorise``: see :func:`memorise_parser`."""
    args = memorise_parser().parse_args(argv)
    from omegaconf import OmegaConf

    from navsim_gmf.tools.presets import preset

    base = ci_overrides(args.ci) if args.ci else preset(args.preset)
    overrides = OmegaConf.to_container(OmegaConf.merge(OmegaConf.create(base), OmegaConf.from_dotlist(args.sets)))
    ci = args.ci is not None
    result = memorise(
        overrides,
        steps=args.steps or (CI_STEPS if ci else DEFAULT_STEPS),
        lr=args.lr,
        seed=args.seed,
        lr_schedule="cosine" if ci else "constant",
        num_samples=CI_NUM_SAMPLES if ci else NUM_SAMPLES,
        threads=1,
    )
    summary = {key: value for key, value in asdict(result).items() if key != "losses"}
    summary["loss_first"], summary["loss_last"] = result.losses[0], result.losses[-1]
    print(json.dumps(summary, indent=2))
    return 0 if math.isfinite(result.l2) else 1
