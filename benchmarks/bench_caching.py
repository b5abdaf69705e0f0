"""Caching throughput through NAVSIM's own ``run_dataset_caching.py``: our builders against TransFuser's.

Writes a synthetic split (``navsim_gmf.tools.synth``, as ``navsim-gmf smoke`` does), then runs NAVSIM's
unmodified ``run_dataset_caching.py`` on it for ``agent=gmf_drive`` and ``agent=transfuser_agent``,
interleaved in one invocation (ours first on even repeats, TransFuser first on odd ones), same scenes,
same worker, same environment. The command lines are the smoke run's ``dataset_caching`` step
(``navsim_gmf.tools.smoke.build_steps``) with the agent, the cache folder and the experiment name
replaced, and the scene filter's ``frame_interval`` set (default 1: a scene starts at every frame,
so a short split gives enough samples).

Per run: the subprocess wall time; the caching part, read from the timestamps of NAVSIM's own log
lines, from ``Extracted N scenarios for thread_id=...`` (written by ``cache_features`` after it built
the agent and the per-log SceneLoader) to ``Finished caching`` (after the last sample was dumped);
the fixed cost is the difference (interpreter and NAVSIM/torch imports, Hydra composition, the
first SceneLoader, building the agent). Under the ray worker the per-thread line is logged in the
worker processes and does not reach the log, so the caching part starts at the main process's
``Extracted N scenarios for training/validation dataset`` line (and then also holds the agent
construction and the ray scheduling); the table says which. Samples and bytes are counted on the
cache written (``<cache>/<log>/<token>/*.gz``), not taken from the log.

Printed: agent, samples, wall s, fixed s, caching s, samples/s (caching part and wall), MB per sample
on disk (medians over ``--repeats``), and the ratios ours / TransFuser. Exit 1 when the two agents
cached different numbers of samples.

TransFuser's backbone calls ``timm.create_model(..., pretrained=True)`` when it is built (which
``run_dataset_caching.py`` does, in ``cache_features``) and there is no override for it. Caching
never uses the weights, so the benchmark writes *random* ResNet-34 weights in the Hugging Face hub
cache layout under ``<out>/hf_hub`` and runs NAVSIM with ``HF_HUB_CACHE=<out>/hf_hub
HF_HUB_OFFLINE=1``: timm finds "its" weights there and nothing is downloaded; NAVSIM's code and
configs are untouched. Our agent runs with ``backbone.pretrained=false`` (the ``small_cpu`` preset,
as the smoke run) and every ``features.storage`` default.

    cd /tmp && PYTHONPATH=$NAVSIM_V11 $NAVSIM_PY /path/to/navsim-gmf/benchmarks/bench_caching.py
    cd /tmp && PYTHONPATH=$NAVSIM_MAIN $NAVSIM_PY /path/to/navsim-gmf/benchmarks/bench_caching.py \\
        [--logs 2 --frames 24 --repeats 1 --preset small_cpu|none --worker sequential --out DIR --keep]

``--preset none`` caches our paper-size features (256 x 1024 camera, 256 x 256 pillars, TransFuser's
sizes) instead of the small preset's 64 x 256 camera and 64 x 64 pillars.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

from navsim_gmf.tools import smoke
from navsim_gmf.tools.presets import PRESETS
from navsim_gmf.tools.tables import markdown_table

OURS, BASELINE = smoke.AGENT, "transfuser_agent"
AGENTS = (OURS, BASELINE)
# No preset: our default (paper-size) features; the backbone still builds without a download.
NO_PRESET = "none"
OFFLINE_AGENT_CONFIG = {"backbone": {"pretrained": False}, "use_builtin_anchors": True}
DEFAULT_LOGS, DEFAULT_FRAMES = 2, 24
# A scene starts at every frame: (frames - 13) samples per log with NAVSIM's 4 + 10 frame scenes.
DEFAULT_FRAME_INTERVAL = 1
DEFAULT_REPEATS = 1
SCENE_FRAMES = 14  # NAVSIM's default scene filter: 4 history + 10 future frames
# TransfuserConfig.image_architecture in NAVSIM v1.1 and v2 (the one it asks timm's hub for).
TRANSFUSER_IMAGE_ARCHITECTURE = "resnet34"
HUB_REVISION = "0" * 40  # any commit hash: the offline hub cache only has to be self-consistent
HUB_WEIGHTS_FILE = "model.safetensors"
BYTES_PER_MB = 1e6
CACHE_SUFFIX = ".gz"
CACHES_SUBDIR = "caches"

# Hydra's default job log line: [2026-12-20 02:20:00,123][__main__][INFO] - message
LOG_LINE = re.compile(r"^\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})\]\[[^\]]*\]\[\w+\] - (.*)$")
LOG_TIME_FORMAT = "%Y-%m-%d %H:%M:%S,%f"
START_THREAD = "Extracted "  # + "N scenarios for thread_id=..." (cache_features, per chunk)
THREAD_MARKER = "for thread_id="
START_MAIN = "scenarios for training/validation dataset"  # "Extracted N scenarios for ..." (main)
END = "Finished caching "
MARKER_THREAD, MARKER_MAIN = "per-thread", "main"


@dataclass
class Run:
    """One run of run_dataset_caching.py for one agent."""

    agent: str
    samples: int
    bytes: int
    wall_s: float
    caching_s: float
    marker: str  # where the caching part was timed from (MARKER_THREAD / MARKER_MAIN)


@dataclass
class Summary:
    """Medians over the repeats of one agent."""

    agent: str
    samples: int
    bytes_per_sample: float
    wall_s: float
    caching_s: float
    marker: str
    repeats: int

    @property
    def fixed_s(self) -> float:
        return self.wall_s - self.caching_s

    @property
    def samples_per_s(self) -> float:
        return self.samples / self.caching_s

    @property
    def wall_samples_per_s(self) -> float:
        return self.samples / self.wall_s


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--navsim-root", type=Path, default=None,
                        help="NAVSIM checkout holding navsim/ (default: $NAVSIM_DEVKIT_ROOT, else the importable one)")
    parser.add_argument("--python", default=sys.executable, help="interpreter with NAVSIM installed")
    parser.add_argument("--logs", type=int, default=DEFAULT_LOGS, help="synthetic logs (>= 2, as the smoke run)")
    parser.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="2 Hz frames per log (>= 14)")
    parser.add_argument("--frame-interval", type=int, default=DEFAULT_FRAME_INTERVAL,
                        help="frames between scene starts (NAVSIM's scene_filter.frame_interval)")
    parser.add_argument("--seed", type=int, default=smoke.DEFAULT_SEED, help="seed of the synthetic split")
    parser.add_argument("--height", type=int, default=smoke.DEFAULT_IMAGE_SIZE[0], help="camera image height")
    parser.add_argument("--width", type=int, default=smoke.DEFAULT_IMAGE_SIZE[1], help="camera image width")
    parser.add_argument("--preset", default=smoke.DEFAULT_PRESET, choices=[*sorted(PRESETS), NO_PRESET],
                        help=f"our agent's size preset; {NO_PRESET!r} = the default (paper-size) features")
    parser.add_argument("--agent-override", action="append", default=[],
                        help="extra Hydra override for gmf_drive, repeatable (default: none)")
    parser.add_argument("--worker", choices=smoke.WORKERS, default=smoke.WORKER_SEQUENTIAL, help="NAVSIM worker")
    parser.add_argument("--worker-threads", type=int, default=None, help="threads of a parallel worker")
    parser.add_argument("--torch-threads", type=int, default=None,
                        help="OMP_NUM_THREADS / MKL_NUM_THREADS of the NAVSIM processes (default: unset, torch's choice)")
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, help="runs per agent (medians)")
    parser.add_argument("--step-timeout", type=int, default=smoke.DEFAULT_STEP_TIMEOUT_S, help="seconds per run")
    parser.add_argument("--out", type=Path, default=None,
                        help="working folder (kept); default: a temporary folder, removed unless --keep")
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder and every cache written")
    parser.add_argument("--reuse-split", action="store_true", help="keep an existing <out>/data split")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.frame_interval < 1:
        parser.error(f"--frame-interval must be >= 1, got {args.frame_interval}")
    if args.torch_threads is not None and args.torch_threads < 1:
        parser.error(f"--torch-threads must be >= 1, got {args.torch_threads}")
    return args


def navsim_root(args: argparse.Namespace) -> Optional[Path]:
    """--navsim-root, else $NAVSIM_DEVKIT_ROOT, else None (smoke.locate_navsim finds the importable one)."""
    if args.navsim_root is not None:
        return args.navsim_root
    devkit = os.environ.get("NAVSIM_DEVKIT_ROOT")
    return Path(devkit) if devkit else None


def smoke_config(args: argparse.Namespace, out: Path) -> smoke.SmokeConfig:
    """The smoke run's configuration for this split and worker (validates the sizes)."""
    return smoke.SmokeConfig(
        out=out, navsim_root=navsim_root(args), python=args.python, num_logs=args.logs, frames_per_log=args.frames,
        seed=args.seed, image_height=args.height, image_width=args.width, step_timeout_s=args.step_timeout,
        reuse_split=args.reuse_split, worker=args.worker, worker_threads=args.worker_threads,
        preset=args.preset if args.preset in PRESETS else smoke.DEFAULT_PRESET,
        extra_agent_overrides=list(args.agent_override),
    )


def expected_samples(args: argparse.Namespace) -> int:
    """Scenes NAVSIM's filter cuts from the split (for the header only; the table counts files)."""
    return args.logs * (1 + (args.frames - SCENE_FRAMES) // args.frame_interval)


def agent_overrides(agent: str, preset_name: str, extra: Sequence[str]) -> List[str]:
    if agent == BASELINE:
        return [f"agent={BASELINE}"]
    config = smoke.preset_overrides(preset_name) if preset_name in PRESETS else smoke.flat_overrides(
        dict(OFFLINE_AGENT_CONFIG), "agent.config")
    return [f"agent={OURS}", *config, *extra]


def override_key(item: str) -> str:
    return item.split("=", 1)[0].lstrip("+~")


def caching_step(template: smoke.Step, agent: str, agent_args: Sequence[str], cache: Path, experiment: str,
                 frame_interval: int) -> smoke.Step:
    """The smoke run's dataset_caching command for another agent, cache folder and experiment name:
    every ``agent*``, ``cache_path`` and ``experiment_name`` override of the template is replaced (Hydra
    rejects a key given twice)."""
    replaced = ("cache_path", "experiment_name", "train_test_split.scene_filter.frame_interval")
    kept = [item for item in template.argv
            if not (override_key(item) == "agent" or override_key(item).startswith("agent.")
                    or override_key(item) in replaced)]
    return smoke.Step(experiment, [*kept, *agent_args, f"experiment_name={experiment}", f"cache_path={cache}",
                                   f"train_test_split.scene_filter.frame_interval={frame_interval}"])


def offline_timm_hub(folder: Path, architecture: str = TRANSFUSER_IMAGE_ARCHITECTURE) -> Dict[str, str]:
    """Random weights of ``architecture`` where timm's hub download looks for its pretrained ones;
    returns the environment that points huggingface_hub at them, offline."""
    import safetensors.torch
    import timm
    from timm.models import get_pretrained_cfg

    hub_id = get_pretrained_cfg(architecture).hf_hub_id
    repo = folder / ("models--" + hub_id.replace("/", "--"))
    snapshot = repo / "snapshots" / HUB_REVISION
    if not (snapshot / HUB_WEIGHTS_FILE).is_file():
        snapshot.mkdir(parents=True, exist_ok=True)
        (repo / "refs").mkdir(parents=True, exist_ok=True)
        (repo / "refs" / "main").write_text(HUB_REVISION)
        state = timm.create_model(architecture, pretrained=False).state_dict()
        safetensors.torch.save_file({name: tensor.contiguous() for name, tensor in state.items()},
                                    str(snapshot / HUB_WEIGHTS_FILE))
    return {"HF_HUB_CACHE": str(folder), "HF_HUB_OFFLINE": "1"}


def caching_seconds(log_text: str) -> Tuple[float, str]:
    """Seconds between NAVSIM's first ``Extracted N scenarios for thread_id`` line (else the main
    ``Extracted N scenarios for training/validation dataset`` line) and ``Finished caching``, and
    which start line was found."""
    thread_start = main_start = end = None
    for line in log_text.splitlines():
        match = LOG_LINE.match(line.strip())
        if not match:
            continue
        stamp, message = datetime.strptime(match.group(1), LOG_TIME_FORMAT), match.group(2)
        if message.startswith(START_THREAD) and THREAD_MARKER in message and thread_start is None:
            thread_start = stamp
        elif START_MAIN in message and main_start is None:
            main_start = stamp
        elif message.startswith(END):
            end = stamp
    start, marker = (thread_start, MARKER_THREAD) if thread_start is not None else (main_start, MARKER_MAIN)
    if start is None or end is None:
        raise ValueError("NAVSIM's log has no 'Extracted ... scenarios' / 'Finished caching' lines")
    return (end - start).total_seconds(), marker


def cache_contents(cache: Path) -> Tuple[int, int]:
    """(samples, bytes): token folders ``<cache>/<log>/<token>/`` holding cached pickles, and their size."""
    samples = size = 0
    for token in cache.glob("*/*"):
        if not token.is_dir():
            continue
        files = [path for path in token.iterdir() if path.is_file() and path.name.endswith(CACHE_SUFFIX)]
        if files:
            samples += 1
            size += sum(path.stat().st_size for path in files)
    return samples, size


def summarize(runs: Sequence[Run]) -> Dict[str, Summary]:
    """Per agent (first-seen order): median wall and caching seconds, bytes per sample.

    :raises ValueError: when an agent's repeats cached different numbers of samples, or none.
    """
    by_agent: Dict[str, List[Run]] = {}
    for run in runs:
        by_agent.setdefault(run.agent, []).append(run)
    summaries = {}
    for agent, items in by_agent.items():
        counts = {run.samples for run in items}
        if len(counts) != 1 or 0 in counts:
            raise ValueError(f"{agent}: repeats cached {sorted(counts)} samples")
        samples = counts.pop()
        summaries[agent] = Summary(
            agent=agent, samples=samples, repeats=len(items),
            bytes_per_sample=statistics.median(run.bytes / samples for run in items),
            wall_s=statistics.median(run.wall_s for run in items),
            caching_s=statistics.median(run.caching_s for run in items),
            marker="/".join(sorted({run.marker for run in items})),
        )
    return summaries


def ratios(summaries: Mapping[str, Summary], ours: str = OURS, baseline: str = BASELINE) -> Dict[str, float]:
    """ours / baseline: samples/s of the caching part, samples/s over the wall time, bytes per sample."""
    mine, theirs = summaries[ours], summaries[baseline]
    return {
        "samples_per_s": mine.samples_per_s / theirs.samples_per_s,
        "wall_samples_per_s": mine.wall_samples_per_s / theirs.wall_samples_per_s,
        "bytes_per_sample": mine.bytes_per_sample / theirs.bytes_per_sample,
    }


def format_table(summaries: Mapping[str, Summary], ours: str = OURS, baseline: str = BASELINE) -> str:
    """Markdown table, one row per agent and a ratio row ours / baseline."""
    header = ["agent", "samples", "wall s", "fixed s", "caching s", "samples/s", "samples/s (wall)",
              "MB/sample", "timed from"]
    rows = [[s.agent, s.samples, f"{s.wall_s:.1f}", f"{s.fixed_s:.1f}", f"{s.caching_s:.1f}",
             f"{s.samples_per_s:.3f}", f"{s.wall_samples_per_s:.3f}", f"{s.bytes_per_sample / BYTES_PER_MB:.3f}",
             s.marker] for s in summaries.values()]
    ratio = ratios(summaries, ours, baseline)
    rows.append([f"{ours} / {baseline}", "", "", "", "", f"{ratio['samples_per_s']:.2f}",
                 f"{ratio['wall_samples_per_s']:.2f}", f"{ratio['bytes_per_sample']:.2f}", ""])
    return markdown_table(header, rows, right_aligned=[False] + [True] * (len(header) - 2) + [False])


def run_order(repeat: int) -> Tuple[str, ...]:
    """Ours first on even repeats, TransFuser first on odd ones (drift hits both alike)."""
    return AGENTS if repeat % 2 == 0 else AGENTS[::-1]


def run_benchmark(args: argparse.Namespace, out: Path) -> Dict[str, Summary]:
    config = smoke_config(args, out)
    paths = smoke.SmokePaths(out.resolve())
    paths.out.mkdir(parents=True, exist_ok=True)
    package = smoke.locate_navsim(config.navsim_root)
    version = smoke.navsim_version(package)
    if not (config.reuse_split and (paths.data / "navsim_logs" / smoke.SPLIT).is_dir()):
        from navsim_gmf.tools.synth import generate_split

        start = time.monotonic()
        generate_split(paths.data, split=smoke.SPLIT, num_logs=config.num_logs, frames_per_log=config.frames_per_log,
                       seed=config.seed, image_size=(config.image_height, config.image_width), overwrite=True)
        print(f"[bench] synthetic split: {config.num_logs} logs x {config.frames_per_log} frames "
              f"({config.image_height}x{config.image_width}) in {time.monotonic() - start:.0f} s", flush=True)
    env = smoke.smoke_environment(paths, package)
    env.update(offline_timm_hub(paths.out / "hf_hub"))
    env.update(smoke.thread_environment(args.torch_threads))
    (template,) = [step for step in smoke.build_steps(config, paths, package, version) if step.name == "dataset_caching"]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"[bench] NAVSIM {version} at {package}; worker {config.worker}; preset {args.preset}; OMP_NUM_THREADS "
          f"{env.get(smoke.THREAD_VARIABLES[0], 'unset')} ({os.cpu_count()} cores); "
          f"~{expected_samples(args)} scenes; load average {load:.2f}", flush=True)

    runs: List[Run] = []
    for repeat in range(args.repeats):
        for agent in run_order(repeat):
            name = f"caching_{agent}_{repeat}"
            cache = paths.out / CACHES_SUBDIR / name  # not under NAVSIM_EXP_ROOT/<experiment>: Hydra's run dir
            step = caching_step(template, agent, agent_overrides(agent, args.preset, args.agent_override), cache,
                                name, args.frame_interval)
            wall_s = smoke.run_step(step, env, paths, config.step_timeout_s)
            seconds, marker = caching_seconds((paths.logs / f"{name}.log").read_text(errors="replace"))
            samples, size = cache_contents(cache)
            runs.append(Run(agent, samples, size, wall_s, seconds, marker))
            if not args.keep:
                shutil.rmtree(cache, ignore_errors=True)
    return summarize(runs)


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parse_args(argv)
    temporary = args.out is None
    out = Path(tempfile.mkdtemp(prefix="bench_caching_")) if temporary else args.out
    try:
        summaries = run_benchmark(args, out)
    except (smoke.SmokeError, ValueError, KeyError) as error:
        print(f"[bench] FAILED: {error}", file=sys.stderr)
        return smoke.EXIT_FAILED
    finally:
        if temporary and not args.keep:
            shutil.rmtree(out, ignore_errors=True)
        elif temporary:
            print(f"[bench] kept {out}")
    print(f"\nrun_dataset_caching.py, medians of {args.repeats}; samples/s = samples / caching part "
          f"(NAVSIM's log, '{MARKER_THREAD}' or '{MARKER_MAIN}' start line), fixed s = wall - caching part:")
    print(format_table(summaries))
    counts = {agent: summary.samples for agent, summary in summaries.items()}
    if len(set(counts.values())) != 1:
        print(f"[bench] FAILED: the agents cached different numbers of samples: {counts}", file=sys.stderr)
        return smoke.EXIT_FAILED
    return smoke.EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
