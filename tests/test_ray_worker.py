"""NAVSIM's default worker, ``ray_distributed_no_torch``, with our agent: caches and scores equal to
the sequential worker's.

Runs NAVSIM's own scripts (dataset caching, metric caching, PDM scoring) twice on a small synthetic
split, once per worker, a local ray with 2 workers, and compares what they wrote. Needs NAVSIM,
nuplan-devkit and ray (``pip install navsim-gmf[ray]``); skipped otherwise. Takes a few minutes:

    PYTHONPATH=$NAVSIM_DEVKIT_ROOT python -m pytest tests/test_ray_worker.py
"""

from __future__ import annotations

import csv
import gzip
import pickle
import sys
from pathlib import Path
from typing import Dict, List

import pytest
import torch

pytest.importorskip("navsim")
pytest.importorskip("ray")

from navsim_gmf.agent import GMFDriveAgent  # noqa: E402
from navsim_gmf.tools import smoke  # noqa: E402
from navsim_gmf.tools.presets import preset  # noqa: E402

pytestmark = [pytest.mark.navsim, pytest.mark.slow]

RAY_THREADS = 2
NUM_LOGS, FRAMES_PER_LOG = 2, 16
IMAGE_SIZE = (270, 480)
STEP_TIMEOUT_S = 1200
WORKERS = (smoke.WORKER_SEQUENTIAL, smoke.WORKER_RAY)


def set_override(argv: List[str], key: str, value: str) -> None:
    """Replace ``key=...`` in a Hydra command line (Hydra rejects a key given twice), or append it."""
    item = f"{key}={value}"
    for index, existing in enumerate(argv):
        if existing.split("=", 1)[0] == key:
            argv[index] = item
            return
    argv.append(item)


def read_scores(folder: Path) -> Dict[str, Dict[str, str]]:
    (path,) = sorted(folder.rglob("*.csv"))
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    return {row["token"]: {key: value for key, value in row.items() if key != ""} for row in rows}


def read_dataset_cache(folder: Path) -> Dict[str, Dict[str, torch.Tensor]]:
    """Every cached pickle under folder, keyed by its path relative to the folder."""
    found = {}
    for path in sorted(folder.rglob("*.gz")):
        with gzip.open(path, "rb") as handle:
            found[str(path.relative_to(folder))] = pickle.load(handle)
    return found


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Both workers' outputs: {worker: {"dataset_cache": dir, "metric_cache": dir, "scores": dir}}."""
    from navsim_gmf.tools.synth import generate_split

    out = tmp_path_factory.mktemp("ray_worker")
    paths = smoke.SmokePaths(out)
    generate_split(paths.data, split=smoke.SPLIT, num_logs=NUM_LOGS, frames_per_log=FRAMES_PER_LOG, seed=0,
                   image_size=IMAGE_SIZE)
    package = smoke.locate_navsim(None)
    version = smoke.navsim_version(package)
    env = smoke.smoke_environment(paths, package)
    # Ray starts its workers with OMP_NUM_THREADS=1; torch's matmuls and convolutions round
    # differently at another thread count (plans move by ~1e-7 m, ego progress by ~1e-8), so both
    # workers run at one thread and the comparison is about the worker, bit for bit.
    env.update(smoke.thread_environment(1))
    # One checkpoint for both scoring runs: ray builds the agent in every worker process, so an
    # untrained agent would differ per process unless its weights come from a file.
    overrides = {**preset(smoke.DEFAULT_PRESET), "use_builtin_anchors": True}
    torch.manual_seed(0)
    checkpoint = out / "agent.pt"
    torch.save(GMFDriveAgent(overrides).state_dict(), checkpoint)

    results = {}
    for worker in WORKERS:
        threads = RAY_THREADS if worker == smoke.WORKER_RAY else None
        config = smoke.SmokeConfig(out=out, python=sys.executable, num_logs=NUM_LOGS, frames_per_log=FRAMES_PER_LOG,
                                   worker=worker, worker_threads=threads, step_timeout_s=STEP_TIMEOUT_S)
        steps = {step.name: step for step in smoke.build_steps(config, paths, package, version)}
        folders = {"dataset_cache": paths.exp / f"dataset_cache_{worker}",
                   "metric_cache": paths.exp / f"metric_cache_{worker}",
                   "scores": paths.exp / f"scores_{worker}"}
        caching = steps["dataset_caching"]
        set_override(caching.argv, "cache_path", str(folders["dataset_cache"]))
        set_override(caching.argv, "experiment_name", f"dataset_caching_{worker}")
        metric = steps["metric_caching"]
        set_override(metric.argv, smoke.METRIC_CACHE_KEY[version], str(folders["metric_cache"]))
        scoring = steps[f"pdm_{smoke.AGENT}"]
        set_override(scoring.argv, "metric_cache_path", str(folders["metric_cache"]))
        set_override(scoring.argv, "experiment_name", f"scores_{worker}")
        set_override(scoring.argv, "agent.checkpoint_path", smoke.hydra_quoted(str(checkpoint)))
        for step in (caching, metric, scoring):
            step.name = f"{step.name}_{worker}"
            smoke.run_step(step, env, paths, STEP_TIMEOUT_S)
        folders["scores"] = paths.exp / f"scores_{worker}"
        results[worker] = folders
    return results


def test_dataset_caches_are_equal(runs):
    sequential = read_dataset_cache(runs[smoke.WORKER_SEQUENTIAL]["dataset_cache"])
    ray = read_dataset_cache(runs[smoke.WORKER_RAY]["dataset_cache"])
    assert sequential and set(ray) == set(sequential)
    for name, features in sequential.items():
        assert set(ray[name]) == set(features), name
        for key, tensor in features.items():
            assert torch.equal(ray[name][key], tensor), f"{name}: {key}"


def test_metric_caches_cover_the_same_scenes(runs):
    def scene_files(folder: Path) -> List[str]:
        return sorted(str(path.relative_to(folder)) for path in folder.rglob("*") if path.is_file()
                      and path.suffix in (".xz", ".pkl", ".gz"))

    sequential = scene_files(runs[smoke.WORKER_SEQUENTIAL]["metric_cache"])
    assert sequential and scene_files(runs[smoke.WORKER_RAY]["metric_cache"]) == sequential


def test_pdm_scores_are_equal(runs):
    sequential = read_scores(runs[smoke.WORKER_SEQUENTIAL]["scores"])
    ray = read_scores(runs[smoke.WORKER_RAY]["scores"])
    assert len(sequential) > 1 and set(ray) == set(sequential)
    scenes = [token for token in sequential if not token.startswith(smoke.AVERAGE_TOKEN_PREFIX)]
    assert {token: ray[token] for token in scenes} == {token: sequential[token] for token in scenes}
    # The average rows: NAVSIM v2 averages in the order the workers return the scenes, so they
    # agree to float summation order (seen: 0.85052637140128 vs 0.8505263714012798), not bit for bit.
    for token in set(sequential) - set(scenes):
        for key, value in sequential[token].items():
            try:
                assert float(ray[token][key]) == pytest.approx(float(value), rel=1e-12, abs=1e-12, nan_ok=True), key
            except ValueError:  # token and valid columns
                assert ray[token][key] == value, key
