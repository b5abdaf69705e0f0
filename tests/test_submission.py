"""Submission validation: metadata, per-trajectory checks, completeness, restricted unpickling."""

from __future__ import annotations

import dataclasses
import importlib.util
import pickle
import sys
import types

import numpy as np
import pytest

from navsim_gmf.tools.submission import (
    SubmissionError,
    load_submission,
    read_token_file,
    validate_submission,
)

METADATA = {
    "team_name": "team",
    "authors": ["a"],  # NAVSIM passes Hydra lists through; a list is not a string -> reported
    "email": "a@b.c",
    "institution": "inst",
    "country / region": "DE",
}


@pytest.fixture()
def trajectory_cls(monkeypatch):
    """NAVSIM's Trajectory when installed, else a look-alike registered under NAVSIM's module path."""
    if importlib.util.find_spec("navsim") is not None:
        from navsim.common.dataclasses import Trajectory

        return Trajectory

    @dataclasses.dataclass
    class Trajectory:
        poses: np.ndarray

    module = types.ModuleType("navsim.common.dataclasses")
    Trajectory.__module__ = module.__name__
    Trajectory.__qualname__ = "Trajectory"
    module.Trajectory = Trajectory
    monkeypatch.setitem(sys.modules, "navsim", types.ModuleType("navsim"))
    monkeypatch.setitem(sys.modules, "navsim.common", types.ModuleType("navsim.common"))
    monkeypatch.setitem(sys.modules, "navsim.common.dataclasses", module)
    return Trajectory


def _write(tmp_path, obj):
    path = tmp_path / "submission.pkl"
    path.write_bytes(pickle.dumps(obj))
    return path


def _bypassing_checks(trajectory_cls, poses):
    # NAVSIM's Trajectory asserts its shape; a patched agent or another tool may still write one.
    valid = trajectory_cls(_poses())
    broken = trajectory_cls.__new__(trajectory_cls)
    broken.__dict__.update({**valid.__dict__, "poses": poses})
    return broken


def _poses(value=0.0):
    return np.full((8, 3), value, dtype=np.float32)


def test_valid_v1_submission_round_trip(tmp_path, trajectory_cls):
    metadata = {**METADATA, "authors": "a, b"}
    predictions = {"t1": trajectory_cls(_poses(1.0)), "t2": trajectory_cls(_poses(2.0))}
    path = _write(tmp_path, {**metadata, "predictions": [predictions]})
    loaded = load_submission(path)
    report = validate_submission(loaded, expected_tokens=["t1", "t2"])
    assert report.ok, report.summary()
    assert report.version == "v1"
    assert report.num_predictions == {"predictions": 2}
    np.testing.assert_array_equal(loaded["predictions"][0]["t2"].poses, _poses(2.0))


def test_missing_tokens_and_bad_trajectories_are_named(tmp_path, trajectory_cls):
    predictions = {
        "good": trajectory_cls(_poses()),
        "nan": trajectory_cls(np.full((8, 3), np.nan, dtype=np.float32)),
        "f64": trajectory_cls(np.zeros((8, 3), dtype=np.float64)),
        "short": _bypassing_checks(trajectory_cls, np.zeros((6, 3), dtype=np.float32)),
    }
    path = _write(tmp_path, {**METADATA, "predictions": [predictions]})
    report = validate_submission(load_submission(path), expected_tokens=["good", "nan", "f64", "short", "lost"])
    text = "\n".join(report.problems)
    assert not report.ok
    assert report.missing_tokens == ["lost"]
    assert "predictions[nan]: poses contain NaN" in text
    assert "predictions[f64]: poses dtype float64" in text
    assert "predictions[short]: poses shape (6, 3), expected (8, 3)" in text
    assert "metadata 'authors'" in text  # a list, not a string
    assert "good" not in text
    assert "MISSING 1 tokens" in report.summary()


def test_v2_tables_are_each_checked(tmp_path, trajectory_cls):
    first = {"t1": trajectory_cls(_poses())}
    submission = {**METADATA, "authors": "a", "first_stage_predictions": [first], "second_stage_predictions": [{}]}
    report = validate_submission(load_submission(_write(tmp_path, submission)), expected_tokens=["t1"])
    assert report.version == "v2"
    assert report.problems == ["second_stage_predictions is empty"]


def test_no_prediction_table(tmp_path):
    report = validate_submission(load_submission(_write(tmp_path, dict(METADATA))))
    assert report.version == "unknown"
    assert any("no prediction table" in problem for problem in report.problems)


def test_restricted_unpickler_refuses_foreign_classes(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("this must never run",))

    path = _write(tmp_path, {**METADATA, "predictions": [{"t": Evil()}]})
    with pytest.raises(SubmissionError, match="refusing to unpickle 'builtins.print'"):
        load_submission(path)


def test_unreadable_files(tmp_path):
    with pytest.raises(SubmissionError, match="not found"):
        load_submission(tmp_path / "absent.pkl")
    broken = tmp_path / "broken.pkl"
    broken.write_bytes(pickle.dumps({"a": 1})[:-3])
    with pytest.raises(SubmissionError, match="not a readable pickle"):
        load_submission(broken)
    with pytest.raises(SubmissionError, match="holds a list"):
        load_submission(_write(tmp_path, [1, 2]))


def test_token_file(tmp_path):
    path = tmp_path / "tokens.txt"
    path.write_text("# navtest\nabc\n\n def \n")
    assert read_token_file(path) == ["abc", "def"]
