"""GMF-Drive against TransFuser where users wait: the batch-1 CPU forward and the training step.

Both agents are built in this process and timed interleaved (ours, baseline, ours, ...), so load
drift on a shared machine hits both alike; the ratios are the numbers to read:

  forward   eval, no_grad, batch 1: what ``run_pdm_score.py`` runs per token (target <= 1.0)
  train     forward + compute_loss + backward, batch 2, train mode (target <= 1.2)

Baseline: NAVSIM's own ``TransfuserAgent`` (its default ``TransfuserConfig``) when NAVSIM is
importable; otherwise our ``gmf_drive_diffusiondrive`` config (DiffusionDrive: TransFuser's
histogram and GPT fusion under the same planner), labelled as such. Ours: ``gmf_drive`` with every
default (ResNet-34, 256 x 1024 camera, 256 x 256 14-D pillars), no weight download.

    PYTHONPATH=. python benchmarks/bench_agent.py [--repeats 7] [--threads 1] [--only forward]
    PYTHONPATH=$NAVSIM_DEVKIT_ROOT:. python benchmarks/bench_agent.py      # against TransfuserAgent
    PYTHONPATH=. python benchmarks/bench_agent.py --profile                # where our forward's time goes
    PYTHONPATH=$NAVSIM_DEVKIT_ROOT:. python benchmarks/bench_agent.py --kernel-split --repeats 4
                                           # compute kernels vs the rest, both agents (profiler self time)
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any, Callable, Dict, List, Mapping, Sequence, Tuple

import torch

from navsim_gmf.agent import GMFDriveAgent
from navsim_gmf.features.targets import NUM_BEV_CLASSES
from navsim_gmf.tools.ablations import ABLATION_ROWS, DIFFUSIONDRIVE_ROW

FORWARD_BATCH, TRAIN_BATCH = 1, 2
NUM_STATUS = 8
DEFAULT_REPEATS = 7
DEFAULT_WARMUP = 1
SEED = 0
MS_PER_S = 1000.0
US_PER_MS = 1000.0
PROFILE_ROWS = 25


def ours() -> GMFDriveAgent:
    return GMFDriveAgent({"backbone": {"pretrained": False}, "use_builtin_anchors": True})


def baseline() -> Tuple[str, Any]:
    """(label, agent): NAVSIM's TransfuserAgent if NAVSIM imports, else gmf_drive_diffusiondrive."""
    try:
        from navsim.agents.transfuser.transfuser_agent import TransfuserAgent
        from navsim.agents.transfuser.transfuser_config import TransfuserConfig
    except ImportError:
        overrides = dict(ABLATION_ROWS[DIFFUSIONDRIVE_ROW])
        overrides["backbone"] = {**overrides.get("backbone", {}), "pretrained": False}
        return "gmf_drive_diffusiondrive", GMFDriveAgent({**overrides, "use_builtin_anchors": True})
    import inspect

    kwargs: Dict[str, Any] = {"config": TransfuserConfig(), "lr": 1e-4}
    if "trajectory_sampling" in inspect.signature(TransfuserAgent.__init__).parameters:  # NAVSIM v2
        from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

        kwargs["trajectory_sampling"] = TrajectorySampling(time_horizon=4, interval_length=0.5)
    # TransFuser's backbone asks the timm hub for ImageNet weights unconditionally; weights do not
    # change the timing, so build it offline with random ones.
    import timm

    create_model = timm.create_model
    timm.create_model = lambda *args, **options: create_model(*args, **{**options, "pretrained": False})
    try:
        return "navsim_transfuser", TransfuserAgent(**kwargs)
    finally:
        timm.create_model = create_model


def lidar_shape(agent: Any) -> Tuple[int, int, int]:
    if isinstance(agent, GMFDriveAgent):
        pillars = agent.config.features.pillars
        return (pillars.num_channels, *pillars.grid_shape)
    config = agent._config
    channels = 2 if config.use_ground_plane else 1
    return channels, config.lidar_resolution_height, config.lidar_resolution_width


def batch(agent: Any, size: int) -> Tuple[Dict[str, torch.Tensor], Dict[str, torch.Tensor]]:
    """Random features and targets of the shapes both agents take (TransFuser's keys and sizes)."""
    generator = torch.Generator().manual_seed(SEED)
    features = {
        "camera_feature": torch.rand(size, 3, 256, 1024, generator=generator),
        "lidar_feature": torch.rand(size, *lidar_shape(agent), generator=generator),
        "status_feature": torch.rand(size, NUM_STATUS, generator=generator),
    }
    targets = {
        "trajectory": torch.randn(size, 8, 3, generator=generator),
        "agent_states": torch.randn(size, 30, 5, generator=generator),
        "agent_labels": torch.rand(size, 30, generator=generator) > 0.7,
        "bev_semantic_map": torch.randint(0, NUM_BEV_CLASSES, (size, 128, 256), generator=generator),
    }
    return features, targets


def forward_step(agent: Any, features: Mapping[str, torch.Tensor], targets: Mapping[str, torch.Tensor]) -> None:
    agent.eval()
    with torch.no_grad():
        agent.forward(dict(features))


def train_step(agent: Any, features: Mapping[str, torch.Tensor], targets: Mapping[str, torch.Tensor]) -> None:
    agent.train()
    predictions = agent.forward(dict(features))
    loss = agent.compute_loss(dict(features), dict(targets), predictions)
    loss = loss["loss"] if isinstance(loss, Mapping) else loss
    loss.backward()
    for parameter in agent.parameters():
        parameter.grad = None


STEPS: Dict[str, Tuple[Callable[..., None], int]] = {"forward": (forward_step, FORWARD_BATCH), "train": (train_step, TRAIN_BATCH)}


def timed(step: Callable[..., None], agent: Any, data: Tuple[Dict[str, torch.Tensor], Dict[str, torch.Tensor]]) -> float:
    start = time.perf_counter()
    step(agent, *data)
    return time.perf_counter() - start


def profile_forward(agent: GMFDriveAgent) -> None:
    """torch.profiler table of one batch-1 eval forward, by module-level op."""
    from torch.profiler import ProfilerActivity, profile

    features, targets = batch(agent, FORWARD_BATCH)
    forward_step(agent, features, targets)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
        forward_step(agent, features, targets)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=PROFILE_ROWS))


# Op names (substrings) of the compute kernels: what stays even if every elementwise, copy and
# normalisation op were free. Everything else counts as "other".
KERNEL_OPS = ("convolution", "addmm", "aten::mm", "bmm", "scaled_dot_product", "grid_sampler", "DropoutAttention")


def kernel_split(agents: Dict[str, Any], label: str, step_names: Sequence[str], repeats: int) -> None:
    """Per step kind, torch.profiler self time of both agents (alternating), split into kernels and
    the rest; prints our kernel time against the baseline's whole step."""
    from torch.profiler import ProfilerActivity, profile

    wide = len(label) + len(" kernels") + 2
    ratio_name = f"ours kernels / {label} total"
    print(f"{'step':<9}{'run':>4}{'ours kernels':>14}{'ours other':>12}"
          f"{label + ' kernels':>{wide}}{label + ' other':>{wide}}{ratio_name:>{len(ratio_name) + 2}}")
    for step_name in step_names:
        step, size = STEPS[step_name]
        data = {name: batch(agent, size) for name, agent in agents.items()}
        for name, agent in agents.items():
            step(agent, *data[name])
        for run in range(repeats):
            split = {}
            for name, agent in agents.items():
                with profile(activities=[ProfilerActivity.CPU]) as prof:
                    step(agent, *data[name])
                kernels = other = 0.0
                for event in prof.key_averages():
                    ms = event.self_cpu_time_total / US_PER_MS
                    if any(op in event.key for op in KERNEL_OPS):
                        kernels += ms
                    else:
                        other += ms
                split[name] = (kernels, other)
            ours_kernels, ours_other = split["gmf_drive"]
            base_kernels, base_other = split[label]
            print(f"{step_name:<9}{run:>4}{ours_kernels:>14.0f}{ours_other:>12.0f}{base_kernels:>{wide}.0f}"
                  f"{base_other:>{wide}.0f}{ours_kernels / (base_kernels + base_other):>{len(ratio_name) + 2}.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, help="timed steps per agent (median)")
    parser.add_argument("--warmup", type=int, default=DEFAULT_WARMUP, help="untimed steps per agent first")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    parser.add_argument("--only", choices=sorted(STEPS), help="time one step kind only")
    parser.add_argument("--profile", action="store_true", help="print where our batch-1 forward spends its time")
    parser.add_argument("--kernel-split", action="store_true",
                        help="profile both agents: compute kernels vs the rest (self time, one row per repeat)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(SEED)
    agents = {"gmf_drive": ours()}
    if args.profile:
        profile_forward(agents["gmf_drive"])
        return
    label, agents[label] = baseline()
    if args.kernel_split:
        kernel_split(agents, label, [args.only] if args.only else list(STEPS), args.repeats)
        return
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, load average {load[0]:.2f}; "
          f"median (min) of {args.repeats}; baseline {label}")
    params = {name: sum(p.numel() for p in agent.parameters()) for name, agent in agents.items()}
    print("parameters: " + ", ".join(f"{name} {count / 1e6:.2f} M" for name, count in params.items()))
    print(f"{'step':<9}{'batch':>6}{'gmf_drive ms':>15}{label + ' ms':>28}{'ratio':>8}{'min ratio':>11}")
    for step_name, (step, size) in STEPS.items():
        if args.only and step_name != args.only:
            continue
        data = {name: batch(agent, size) for name, agent in agents.items()}
        times: Dict[str, List[float]] = {name: [] for name in agents}
        for _ in range(args.warmup):
            for name, agent in agents.items():
                timed(step, agent, data[name])
        for _ in range(args.repeats):
            for name, agent in agents.items():
                times[name].append(timed(step, agent, data[name]))
        median = {name: statistics.median(values) for name, values in times.items()}
        minimum = {name: min(values) for name, values in times.items()}
        ratio = median["gmf_drive"] / median[label]
        min_ratio = minimum["gmf_drive"] / minimum[label]
        print(f"{step_name:<9}{size:>6}{median['gmf_drive'] * MS_PER_S:>9.0f} ({minimum['gmf_drive'] * MS_PER_S:.0f})"
              f"{median[label] * MS_PER_S:>20.0f} ({minimum[label] * MS_PER_S:.0f}){ratio:>8.2f}{min_ratio:>11.2f}")


if __name__ == "__main__":
    main()
