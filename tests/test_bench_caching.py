"""benchmarks/bench_caching.py: its pure parts without NAVSIM, and one small real run with NAVSIM."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from navsim_gmf.tools import smoke

BENCH_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_caching.py"


def load_bench():
    spec = importlib.util.spec_from_file_location("bench_caching", BENCH_PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve the module's annotations through sys.modules
    spec.loader.exec_module(module)
    return module


bench = load_bench()


def test_defaults_and_flags_parse():
    args = bench.parse_args([])
    assert (args.logs, args.frames, args.frame_interval, args.repeats) == (2, 24, 1, 1)
    assert args.preset == smoke.DEFAULT_PRESET and args.worker == smoke.WORKER_SEQUENTIAL
    assert args.out is None and not args.keep
    args = bench.parse_args(["--logs", "3", "--frames", "16", "--repeats", "2", "--preset", "none", "--worker",
                             smoke.WORKER_RAY, "--worker-threads", "2", "--out", "/tmp/x", "--keep"])
    assert (args.logs, args.frames, args.repeats, args.preset, args.worker_threads) == (3, 16, 2, "none", 2)
    assert args.out == Path("/tmp/x") and args.keep
    assert bench.expected_samples(args) == 3 * 3
    assert smoke.thread_environment(None) == {}
    assert smoke.thread_environment(1) == {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    assert bench.parse_args(["--torch-threads", "1"]).torch_threads == 1
    for bad in (["--repeats", "0"], ["--frame-interval", "0"], ["--preset", "huge"], ["--torch-threads", "0"]):
        with pytest.raises(SystemExit):
            bench.parse_args(bad)


def test_smoke_config_validates_the_split():
    with pytest.raises(ValueError, match="num_logs"):
        bench.smoke_config(bench.parse_args(["--logs", "1"]), Path("/tmp/x"))
    with pytest.raises(ValueError, match="frames_per_log"):
        bench.smoke_config(bench.parse_args(["--frames", "13"]), Path("/tmp/x"))


def test_caching_step_replaces_agent_cache_and_experiment():
    template = smoke.Step("dataset_caching", ["py", "run_dataset_caching.py", "train_test_split=mini",
                                              "worker=sequential", "agent=gmf_drive", "agent.config.a=1",
                                              "experiment_name=smoke", "cache_path=/old"])
    step = bench.caching_step(template, bench.BASELINE, bench.agent_overrides(bench.BASELINE, "none", ["x=1"]),
                              Path("/new"), "caching_tf_0", 2)
    assert step.name == "caching_tf_0"
    assert step.argv == ["py", "run_dataset_caching.py", "train_test_split=mini", "worker=sequential",
                         "agent=transfuser_agent", "experiment_name=caching_tf_0", "cache_path=/new",
                         "train_test_split.scene_filter.frame_interval=2"]
    ours = bench.agent_overrides(bench.OURS, "none", ["agent.config.z=3"])
    assert ours == ["agent=gmf_drive", "agent.config.backbone.pretrained=false",
                    "agent.config.use_builtin_anchors=true", "agent.config.z=3"]
    assert bench.agent_overrides(bench.OURS, smoke.DEFAULT_PRESET, []) == [
        "agent=gmf_drive", *smoke.preset_overrides(smoke.DEFAULT_PRESET)]
    assert not any("storage" in item for item in smoke.preset_overrides(smoke.DEFAULT_PRESET))


LOG = """\
[2026-12-20 02:24:42,853][__main__][INFO] - Global Seed set to 0
[2026-12-20 02:24:42,864][__main__][INFO] - Extracted 22 scenarios for training/validation dataset
[2026-12-20 02:24:45,436][__main__][INFO] - Extracted 22 scenarios for thread_id=227603aa, node_id=0.
Caching Dataset: 100%|##########| 22/22
[2026-12-20 02:24:49,036][__main__][INFO] - Finished caching 22 scenarios for training/validation dataset
"""


def test_caching_seconds_from_navsim_log():
    seconds, marker = bench.caching_seconds(LOG)
    assert seconds == pytest.approx(3.6, abs=1e-9) and marker == bench.MARKER_THREAD
    without_thread = "\n".join(line for line in LOG.splitlines() if "thread_id" not in line)
    seconds, marker = bench.caching_seconds(without_thread)
    assert seconds == pytest.approx(6.172, abs=1e-9) and marker == bench.MARKER_MAIN
    with pytest.raises(ValueError):
        bench.caching_seconds(LOG.splitlines()[0])


def test_cache_contents_counts_token_folders(tmp_path):
    for token, sizes in (("t0", (10, 20)), ("t1", (5,))):
        folder = tmp_path / "log0" / token
        folder.mkdir(parents=True)
        for index, size in enumerate(sizes):
            (folder / f"builder{index}.gz").write_bytes(b"x" * size)
    (tmp_path / "log0" / "empty").mkdir()
    (tmp_path / "log0" / "stray.log").write_text("not a token")
    (tmp_path / "log0" / "t1" / "notes.txt").write_text("ignored")
    assert bench.cache_contents(tmp_path) == (2, 35)
    assert bench.cache_contents(tmp_path / "missing") == (0, 0)


def test_summary_ratios_and_table_on_hand_made_numbers():
    runs = [
        bench.Run(bench.OURS, samples=10, bytes=10_000_000, wall_s=25.0, caching_s=5.0, marker="per-thread"),
        bench.Run(bench.BASELINE, samples=10, bytes=30_000_000, wall_s=30.0, caching_s=10.0, marker="per-thread"),
        bench.Run(bench.BASELINE, samples=10, bytes=30_000_000, wall_s=40.0, caching_s=10.0, marker="per-thread"),
        bench.Run(bench.OURS, samples=10, bytes=10_000_000, wall_s=15.0, caching_s=5.0, marker="per-thread"),
    ]
    summaries = bench.summarize(runs)
    assert list(summaries) == [bench.OURS, bench.BASELINE]
    ours, theirs = summaries[bench.OURS], summaries[bench.BASELINE]
    assert (ours.wall_s, ours.caching_s, ours.fixed_s, ours.samples_per_s) == (20.0, 5.0, 15.0, 2.0)
    assert (theirs.wall_s, theirs.fixed_s, theirs.samples_per_s, theirs.wall_samples_per_s) == (35.0, 25.0, 1.0, 10 / 35)
    assert (ours.bytes_per_sample, theirs.bytes_per_sample, ours.repeats) == (1e6, 3e6, 2)
    ratio = bench.ratios(summaries)
    assert ratio["samples_per_s"] == 2.0
    assert ratio["wall_samples_per_s"] == pytest.approx(35 / 20)
    assert ratio["bytes_per_sample"] == pytest.approx(1 / 3)
    assert bench.format_table(summaries).splitlines() == [
        "| agent | samples | wall s | fixed s | caching s | samples/s | samples/s (wall) | MB/sample | timed from |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
        "| gmf_drive | 10 | 20.0 | 15.0 | 5.0 | 2.000 | 0.500 | 1.000 | per-thread |",
        "| transfuser_agent | 10 | 35.0 | 25.0 | 10.0 | 1.000 | 0.286 | 3.000 | per-thread |",
        "| gmf_drive / transfuser_agent |  |  |  |  | 2.00 | 1.75 | 0.33 |  |",
    ]


def test_summarize_rejects_inconsistent_repeats():
    runs = [bench.Run(bench.OURS, 10, 1, 1.0, 1.0, "main"), bench.Run(bench.OURS, 9, 1, 1.0, 1.0, "main")]
    with pytest.raises(ValueError, match="repeats cached"):
        bench.summarize(runs)
    with pytest.raises(ValueError, match="repeats cached"):
        bench.summarize([bench.Run(bench.OURS, 0, 0, 1.0, 1.0, "main")])


def test_run_order_alternates():
    assert bench.run_order(0) == (bench.OURS, bench.BASELINE)
    assert bench.run_order(1) == (bench.BASELINE, bench.OURS)


@pytest.mark.navsim
@pytest.mark.slow
def test_both_agents_cache_the_same_samples_through_navsim(tmp_path, capsys):
    pytest.importorskip("navsim")
    pytest.importorskip("nuplan")
    out = tmp_path / "bench"
    code = bench.main(["--logs", "2", "--frames", "15", "--height", "270", "--width", "480", "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == smoke.EXIT_OK, printed
    rows = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in printed.splitlines()
            if line.startswith("| ") and line.split("|")[2].strip().isdigit()}
    # 2 logs x (15 - 13) scenes starting at every frame, for both agents, counted on disk.
    assert rows == {bench.OURS: "4", bench.BASELINE: "4"}
    assert not list((out / bench.CACHES_SUBDIR).glob("*/*/*"))  # caches removed without --keep
