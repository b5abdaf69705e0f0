"""Tests of navsim_gmf.model.planner.anchors."""

from __future__ import annotations

import gzip
import os
import pickle

import numpy as np
import pytest
import torch

from navsim_gmf.model.planner import anchors as anchors_module
from navsim_gmf.model.planner.anchors import (
    _squared_distances,
    _squared_distances_ref,
    compute_anchors,
    kinematic_anchor_set,
    load_anchors,
    save_anchors,
    trajectories_from_cache,
)


def _clustered(num_per_cluster: int = 25, noise: float = 0.05, seed: int = 1):
    rng = np.random.default_rng(seed)
    times = np.arange(1, 9)[:, None]
    centres = np.stack([
        np.concatenate([times * 1.0, np.zeros((8, 1))], 1),
        np.concatenate([times * 5.0, np.zeros((8, 1))], 1),
        np.concatenate([times * 3.0, times * 1.5], 1),
        np.concatenate([times * 3.0, -times * 1.5], 1),
    ])
    labels = np.repeat(np.arange(4), num_per_cluster)
    points = centres[labels] + rng.normal(0.0, noise, size=(labels.size, 8, 2))
    return points, labels, centres


def test_kmeans_recovers_separated_clusters_exactly():
    points, labels, centres = _clustered()
    result = compute_anchors(points, num_modes=4, seed=0)
    assert result.shape == (4, 8, 2) and result.dtype == np.float32
    means = np.stack([points[labels == k].mean(0) for k in range(4)])
    # Each recovered anchor is exactly one cluster's mean (Lloyd's fixed point).
    for anchor in result:
        errors = np.abs(means - anchor).reshape(4, -1).max(1)
        assert errors.min() < 1e-5
    matched = {int(np.abs(means - a).reshape(4, -1).max(1).argmin()) for a in result}
    assert matched == {0, 1, 2, 3}


def test_kmeans_is_deterministic_by_seed_and_ignores_heading():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(60, 8, 3))
    first = compute_anchors(points, num_modes=5, seed=7)
    again = compute_anchors(points, num_modes=5, seed=7)
    np.testing.assert_array_equal(first, again)
    xy_only = compute_anchors(points[..., :2], num_modes=5, seed=7)
    np.testing.assert_array_equal(first, xy_only)


def test_kmeans_too_few_trajectories():
    points = np.zeros((3, 8, 2))
    points[1] += 1.0
    with pytest.raises(ValueError, match="at least num_modes=4 distinct"):
        compute_anchors(points, num_modes=4)
    with pytest.raises(ValueError, match="shape"):
        compute_anchors(np.zeros((5, 8)), num_modes=2)
    bad = np.ones((10, 8, 2))
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        compute_anchors(bad, num_modes=2)


def test_squared_distances_matches_reference():
    rng = np.random.default_rng(0)
    points, centres = rng.normal(size=(7, 16)), rng.normal(size=(3, 16))
    np.testing.assert_allclose(_squared_distances(points, centres), _squared_distances_ref(points, centres), rtol=1e-12, atol=1e-12)


def test_save_load_round_trip(tmp_path):
    arr = kinematic_anchor_set(6)
    path = tmp_path / "sub" / "anchors.npy"
    save_anchors(path, arr)
    np.testing.assert_array_equal(load_anchors(path, num_poses=8), arr)
    assert sorted(os.listdir(path.parent)) == ["anchors.npy"]


def test_save_is_atomic_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "anchors.npy"
    original = kinematic_anchor_set(4)
    save_anchors(path, original)

    def failing_save(handle, arr, allow_pickle=False):
        handle.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(anchors_module.np, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        save_anchors(path, kinematic_anchor_set(6))
    monkeypatch.undo()
    assert os.listdir(tmp_path) == ["anchors.npy"]
    np.testing.assert_array_equal(load_anchors(path), original)


def test_load_validation_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_anchors(tmp_path / "missing.npy")
    np.save(tmp_path / "wrong.npy", np.zeros((4, 8, 3)))
    with pytest.raises(ValueError, match=r"shape \(K, P, 2\)"):
        load_anchors(tmp_path / "wrong.npy")
    bad = np.zeros((4, 8, 2))
    bad[1, 2, 0] = np.inf
    np.save(tmp_path / "inf.npy", bad)
    with pytest.raises(ValueError, match="NaN or infinite"):
        load_anchors(tmp_path / "inf.npy")
    np.save(tmp_path / "six.npy", np.zeros((4, 6, 2)))
    with pytest.raises(ValueError, match="expected num_poses=8"):
        load_anchors(tmp_path / "six.npy", num_poses=8)
    (tmp_path / "garbage.npy").write_bytes(b"not an array")
    with pytest.raises(ValueError, match="not a readable"):
        load_anchors(tmp_path / "garbage.npy")


def test_kinematic_anchor_set_values():
    arr = kinematic_anchor_set(13, num_poses=8, dt=0.5)
    assert arr.shape == (13, 8, 2)
    np.testing.assert_array_equal(arr[0], 0.0)  # standstill
    np.testing.assert_allclose(arr[1, :, 0], 2.0 * 0.5 * np.arange(1, 9), rtol=1e-6)  # 2 m/s straight
    np.testing.assert_array_equal(arr[1, :, 1], 0.0)
    # 2 m/s on curvature 0.02 /m (a left turn: y > 0): after 4 s, arc 8 m.
    np.testing.assert_allclose(arr[2, -1], [np.sin(0.16) / 0.02, (1 - np.cos(0.16)) / 0.02], rtol=1e-6)
    assert arr[3, -1, 1] < 0  # the mirrored right turn
    assert len({a.tobytes() for a in arr}) == 13
    with pytest.raises(ValueError, match="num_modes"):
        kinematic_anchor_set(1000)


def _write_cache_file(path, payload):
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wb", compresslevel=1) as handle:
        pickle.dump(payload, handle)


def test_trajectories_from_cache(tmp_path):
    expected = []
    for log, token, value in [("log_a", "t1", 1.0), ("log_a", "t2", 2.0), ("log_b", "t0", 3.0)]:
        traj = torch.full((8, 3), value)
        expected.append(traj.numpy())
        _write_cache_file(tmp_path / log / token / "gmf_drive_target.gz",
                          {"trajectory": traj, "agent_labels": torch.zeros(30, dtype=torch.bool)})
    # A token cached by another builder only is skipped.
    _write_cache_file(tmp_path / "log_b" / "t9" / "transfuser_feature.gz", {"status_feature": torch.zeros(8)})
    result = trajectories_from_cache(tmp_path)
    assert result.shape == (3, 8, 3) and result.dtype == np.float32
    np.testing.assert_array_equal(result, np.stack(expected))
    with pytest.raises(FileNotFoundError, match="no 'other_target.gz'"):
        trajectories_from_cache(tmp_path, target_name="other_target")
    with pytest.raises(FileNotFoundError):
        trajectories_from_cache(tmp_path / "nope")
    _write_cache_file(tmp_path / "log_c" / "t5" / "gmf_drive_target.gz", {"agent_states": torch.zeros(30, 5)})
    with pytest.raises(ValueError, match="no 'trajectory'"):
        trajectories_from_cache(tmp_path)
