"""Hostile inputs: every class of bad input gets a clear error naming it, or a documented, logged
safe answer, never a silent wrong one (NaN plans, half-loaded checkpoints, code run from a cache,
stale outputs read as complete)."""

from __future__ import annotations

import gzip
import logging
import math
import os
import pickle
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from navsim_gmf.agent import GMFDriveAgent, PlanningError
from navsim_gmf.common.atomic import OutputExistsError
from navsim_gmf.checkpoint import CheckpointError, load_checkpoint, read_state_dict, warm_start
from navsim_gmf.tools.cli import main as cli_main
from navsim_gmf.config import resolve_config
from navsim_gmf.features.builders import future_poses_of_scene
from navsim_gmf.features.camera import CameraConfig, stitch_front_cameras
from navsim_gmf.features.pillars import PillarConfig, compute_pillar_features, compute_pillar_features_ref
from navsim_gmf.features.targets import TargetConfig, agent_targets
from navsim_gmf.model.planner.anchors import load_anchors, save_anchors, trajectories_from_cache
from navsim_gmf.common.safe_pickle import UnsafePickleError
from navsim_gmf.tools.submission import (
    DEFAULT_NUM_POSES,
    PickledRecord,
    SAMPLING_CLASS_PATH,
    TRAJECTORY_CLASS_PATH,
    validate_submission,
)
from navsim_gmf.tools.synth import IncompleteSplitError, generate_split, manifest_path
from navsim_gmf.tools.synth.reader import SynthSceneLoader

CAMERAS = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")


# --- helpers -------------------------------------------------------------------------------------
@pytest.fixture
def small_agent(small_agent_config):
    """Factory: an evaluation-mode agent of the small config, with dotted overrides."""
    return lambda **overrides: GMFDriveAgent(small_agent_config(**overrides)).eval()


def cloud(num_points=2000, seed=0):
    rng = np.random.default_rng(seed)
    points = np.zeros((6, num_points), np.float32)
    points[:2] = rng.uniform(-30, 30, (2, num_points))
    points[2] = rng.uniform(-1.0, 3.0, num_points)
    points[3] = rng.uniform(0, 255, num_points)
    points[4] = rng.integers(0, 32, num_points)
    return points


def agent_input(points=None, velocity=(5.0, 0.0), image_size=(90, 160)):
    rng = np.random.default_rng(1)
    images = {name: SimpleNamespace(image=None) for name in CAMERAS}
    for name in ("cam_l0", "cam_f0", "cam_r0"):
        images[name] = SimpleNamespace(image=rng.integers(0, 256, (*image_size, 3), dtype=np.uint8))
    status = SimpleNamespace(ego_pose=np.zeros(3), ego_velocity=np.asarray(velocity, np.float32),
                             ego_acceleration=np.zeros(2, np.float32), driving_command=np.array([0, 1, 0, 0]))
    return SimpleNamespace(ego_statuses=[status] * 4, cameras=[SimpleNamespace(**images)] * 4,
                           lidars=[SimpleNamespace(lidar_pc=cloud() if points is None else points)] * 4)


def small_features(agent, batch=1):
    cfg = agent.config
    return {"camera_feature": torch.rand(batch, *cfg.features.camera.output_shape),
            "lidar_feature": torch.rand(batch, cfg.features.pillars.num_channels, *cfg.features.pillars.grid_shape),
            "status_feature": torch.rand(batch, 8)}


# --- 1. the finite-plan contract -----------------------------------------------------------------
@pytest.mark.parametrize("row,value", [(2, -1e30), (3, 1e30), (4, 1e30), (3, -5.0)])
def test_absurd_lidar_values_are_dropped_or_clipped_and_counted(row, value, caplog):
    config = PillarConfig(resolution=1.0)
    points = cloud().T.copy()
    bad = points.copy()
    bad[0, row] = value
    with caplog.at_level(logging.WARNING, logger="navsim_gmf.features.pillars"):
        features = compute_pillar_features(bad, config)
    assert np.isfinite(features).all()
    assert "physically impossible" in caplog.text
    reference = compute_pillar_features_ref(bad, config)
    np.testing.assert_allclose(features, reference, rtol=1e-5, atol=1e-5)
    if row == 2:  # the point below z = -100 m is dropped: the same as without it
        np.testing.assert_allclose(features, compute_pillar_features(points[1:], config), rtol=1e-6, atol=1e-6)


def test_non_finite_features_are_refused_by_name(small_agent):
    agent = small_agent()
    features = small_features(agent)
    features["lidar_feature"][0, 3, 5, 5] = math.nan
    with pytest.raises(ValueError, match=r"lidar_feature holds 1 non-finite values"):
        agent(features)
    with pytest.raises(ValueError, match=r"empty \(B = 0\)"):
        agent({key: value[:0] for key, value in small_features(agent).items()})
    with pytest.raises(TypeError, match=r"status_feature must be a floating-point tensor, got torch.int64"):
        agent(dict(small_features(agent), status_feature=torch.zeros(1, 8, dtype=torch.long)))
    # Half and double features run in the model's dtype.
    out = agent({key: value.double() for key, value in small_features(agent).items()})
    assert out["trajectory"].dtype == torch.float32 and torch.isfinite(out["trajectory"]).all()


def test_compute_trajectory_falls_back_or_raises_but_never_returns_nan(caplog, monkeypatch, small_agent):
    agent = small_agent()
    broken = agent_input(velocity=(4.0, 0.0))
    broken.cameras = [SimpleNamespace(**{name: SimpleNamespace(image=None) for name in CAMERAS})] * 4
    with caplog.at_level(logging.ERROR, logger="navsim_gmf.agent"):
        plan = agent.compute_trajectory(broken)
    np.testing.assert_allclose(plan.poses[:, 0], 4.0 * 0.5 * np.arange(1, 9), rtol=1e-6)  # constant velocity
    assert np.all(plan.poses[:, 1:] == 0) and "cam_l0" in caplog.text and agent.fallback_count == 1
    # A network that returns NaN from finite features is caught the same way.
    monkeypatch.setattr(agent.model, "forward", lambda features: {"trajectory": torch.full((1, 8, 3), math.nan)})
    assert np.isfinite(agent.compute_trajectory(agent_input()).poses).all() and agent.fallback_count == 2
    strict = small_agent(plan_failure_policy="raise")
    with pytest.raises(PlanningError, match="cam_l0"):
        strict.compute_trajectory(broken)
    with pytest.raises(ValueError, match="plan_failure_policy"):
        resolve_config({"plan_failure_policy": "ignore"})


# --- 2. checkpoint contents ----------------------------------------------------------------------
def _linear():
    torch.manual_seed(0)
    return torch.nn.Linear(3, 2)


@pytest.mark.parametrize("poison,match", [
    (lambda s: s.update(weight=torch.full((2, 3), math.nan)), r"weight: 6 non-finite values"),
    (lambda s: s.update(bias=torch.ones(2, dtype=torch.int8)), r"bias: torch.int8 cannot become the model's torch.float32"),
    (lambda s: s.update(bias=torch.ones(2, dtype=torch.bool)), r"bias: torch.bool cannot"),
    (lambda s: s.update(bias=torch.ones(2, dtype=torch.complex64)), r"bias: torch.complex64 cannot"),
])
def test_checkpoint_contents_are_checked(tmp_path, poison, match):
    state = dict(_linear().state_dict())
    poison(state)
    path = tmp_path / "bad.pt"
    torch.save(state, path)
    with pytest.raises(CheckpointError, match=match):
        load_checkpoint(_linear(), path)
    with pytest.raises(CheckpointError, match=match):
        warm_start(_linear(), path)


def test_checkpoint_files_that_are_not_checkpoints(tmp_path):
    upper = tmp_path / "weights.SAFETENSORS"
    save_file(_linear().state_dict(), str(upper))
    assert set(read_state_dict(upper)) == {"weight", "bias"}  # the suffix matches in any case
    empty = tmp_path / "empty.ckpt"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"empty \(0 bytes\)"):
        read_state_dict(empty)
    text = tmp_path / "notes.ckpt"
    text.write_text("these are not weights\n")
    with pytest.raises(CheckpointError, match="notes.ckpt is not a PyTorch checkpoint"):
        read_state_dict(text)


def test_anchors_in_a_checkpoint_must_be_finite(tmp_path, small_agent):
    agent = small_agent()
    state = agent.state_dict()
    state["model.planner.anchors"] = torch.full_like(state["model.planner.anchors"], math.nan)
    path = tmp_path / "nan_anchors.pt"
    torch.save(state, path)
    with pytest.raises(CheckpointError, match="model.planner.anchors"):
        load_checkpoint(small_agent(), path)


# --- 3. no pickled code --------------------------------------------------------------------------
class _Payload:
    def __reduce__(self):
        return (os.system, ("echo pickled code ran",))


def _cache_file(root: Path, payload) -> Path:
    path = root / "log" / "token" / "gmf_drive_target.gz"
    path.parent.mkdir(parents=True)
    with gzip.open(path, "wb") as handle:
        pickle.dump(payload, handle)
    return path


def test_cache_reader_refuses_pickled_code_and_reads_navsims_tensors(tmp_path):
    _cache_file(tmp_path / "evil", {"trajectory": torch.zeros(8, 3), "x": _Payload()})
    with pytest.raises(UnsafePickleError, match="posix.system|nt.system"):
        trajectories_from_cache(tmp_path / "evil")
    _cache_file(tmp_path / "good", {"trajectory": torch.arange(24.0).view(8, 3), "agent_labels": torch.zeros(30, dtype=torch.bool)})
    np.testing.assert_array_equal(trajectories_from_cache(tmp_path / "good")[0], np.arange(24.0).reshape(8, 3))
    truncated = _cache_file(tmp_path / "cut", {"trajectory": torch.zeros(8, 3)})
    truncated.write_bytes(truncated.read_bytes()[:20])
    with pytest.raises(ValueError, match=r"gmf_drive_target.gz is unreadable"):
        trajectories_from_cache(tmp_path / "cut")


# --- 4. targets ----------------------------------------------------------------------------------
@pytest.mark.parametrize("column", [3, 4, 6])  # length, width, heading
def test_boxes_with_non_finite_fields_are_dropped_not_labelled(column, caplog):
    boxes = np.array([[5.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.1], [9.0, -2.0, 0.0, 4.5, 2.0, 1.5, 0.2]])
    boxes[0, column] = math.nan
    with caplog.at_level(logging.WARNING, logger="navsim_gmf.features.targets"):
        states, labels = agent_targets(boxes, ["vehicle", "vehicle"], TargetConfig())
    assert labels.tolist()[:2] == [True, False] and np.isfinite(states).all()
    np.testing.assert_allclose(states[0], [9.0, -2.0, 0.2, 4.5, 2.0])
    assert "dropped 1 of 2 annotation boxes" in caplog.text


def test_scene_without_history_is_named():
    scene = SimpleNamespace(scene_metadata=SimpleNamespace(num_history_frames=0), frames=[])
    with pytest.raises(ValueError, match="num_history_frames = 0"):
        future_poses_of_scene(scene, 8)


# --- 5. config ------------------------------------------------------------------------------------
def test_nan_config_values_are_refused_through_hydra_style_overrides():
    with pytest.raises(ValueError, match=r"DiffusionConfig\.x_max_m must be a finite number, got nan"):
        resolve_config({"planner": {"diffusion": {"x_max_m": float("nan")}}})


# --- 6. atomic, self-describing outputs ----------------------------------------------------------
def _split(root, logs, **kwargs):
    return generate_split(root, "mini", logs, 14, seed=2, write_cameras=False, write_lidar=False,
                          write_maps=False, **kwargs)


def test_synth_refuses_to_mix_runs_and_the_reader_refuses_incomplete_splits(tmp_path):
    info = _split(tmp_path, 2)
    assert len(SynthSceneLoader(tmp_path, "mini", maps_root=tmp_path / "maps").tokens) > 0
    with pytest.raises(OutputExistsError, match="--overwrite"):
        _split(tmp_path, 1)
    _split(tmp_path, 1, overwrite=True)  # fewer logs: the old second log must be gone
    assert sorted(p.name for p in info.logs_path.glob("*.pkl")) == ["synth-mini-0000.pkl"]
    (info.logs_path / "synth-mini-0009.pkl").write_bytes(b"stray")
    with pytest.raises(IncompleteSplitError, match="mixed in"):
        SynthSceneLoader(tmp_path, "mini", maps_root=tmp_path / "maps")
    (info.logs_path / "synth-mini-0009.pkl").unlink()
    manifest_path(info.logs_path).unlink()  # as after a Ctrl-C before the last write
    with pytest.raises(IncompleteSplitError, match="has no manifest"):
        SynthSceneLoader(tmp_path, "mini", maps_root=tmp_path / "maps")


def test_anchor_files_get_normal_permissions_and_empty_files_a_clear_message(tmp_path):
    path = tmp_path / "anchors.npy"
    save_anchors(path, np.ones((3, 8, 2), np.float32))
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert not list(tmp_path.glob(".partial-*"))
    path.write_bytes(b"")
    with pytest.raises(ValueError, match="anchors.npy is not a readable .npy array"):
        load_anchors(path)


def test_demo_refuses_a_non_empty_folder(tmp_path):
    from navsim_gmf.tools.demo import DemoConfig, run_demo

    (tmp_path / "earlier.txt").write_text("an earlier run")
    with pytest.raises(OutputExistsError, match="--overwrite"):
        run_demo(DemoConfig(out=str(tmp_path)))


# --- 7. validate-submission ----------------------------------------------------------------------
def _trajectory(num_poses):
    record = type("Trajectory", (PickledRecord,), {"class_path": TRAJECTORY_CLASS_PATH})()
    sampling = type("TrajectorySampling", (PickledRecord,), {"class_path": SAMPLING_CLASS_PATH})()
    sampling.__dict__.update(num_poses=num_poses, time_horizon=num_poses * 0.5, interval_length=0.5)
    record.__dict__.update(poses=np.zeros((num_poses, 3), np.float32), trajectory_sampling=sampling)
    return record


def _submission(counts):
    meta = {"team_name": "t", "authors": "a", "email": "e", "institution": "i", "country / region": "c"}
    return dict(meta, predictions=[{f"token{i}": _trajectory(n) for i, n in enumerate(counts)}])


def test_submission_pose_counts():
    assert validate_submission(_submission([8, 8])).ok
    six = validate_submission(_submission([6, 6]))
    assert not six.ok and any("expected (8, 3)" in p for p in six.problems)
    mixed = validate_submission(_submission([6, 8, 8]))
    assert "mixed lengths (1 with 6 poses, 2 with 8 poses)" in mixed.problems[0]
    assert validate_submission(_submission([6, 6]), num_poses=6).ok
    with pytest.raises(ValueError, match="num_poses"):
        validate_submission(_submission([8]), num_poses=0)
    assert DEFAULT_NUM_POSES == 8


# --- 8. the command line -------------------------------------------------------------------------
def test_cli_input_errors_are_one_line_and_exit_2(tmp_path, capsys):
    assert cli_main(["anchors", "--cache", str(tmp_path / "none"), "--out", str(tmp_path / "a.npy")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("navsim-gmf anchors: error: cache directory not found") and "Traceback" not in err
    assert err.count("\n") == 1
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["validate-submission", str(tmp_path / "s.pkl"), "--num-poses", "0"])
    assert exit_info.value.code == 2
    assert "expected an integer >= 1" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError):
        cli_main(["--debug", "validate-submission", str(tmp_path / "missing.pkl")])
    assert cli_main(["--version"]) == 0 and capsys.readouterr().out.startswith("navsim-gmf ")


def test_cli_shows_no_traceback_in_a_real_process(tmp_path):
    result = subprocess.run([sys.executable, "-m", "navsim_gmf.tools.cli", "import-checkpoint", "--from", "diffusiondrive",
                             str(tmp_path / "absent.ckpt"), "--out", str(tmp_path / "x.safetensors")],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "checkpoint not found" in result.stderr


# --- 9. messages that used to be unclear ---------------------------------------------------------
def test_tiny_camera_images_are_named():
    image = np.zeros((0, 0, 3), np.uint8)
    with pytest.raises(ValueError, match=r"cam_l0' is 0 x 0 pixels"):
        stitch_front_cameras(image, image, image, CameraConfig())
