"""Validation of NAVSIM leaderboard submission pickles.

NAVSIM's ``run_create_submission_pickle.py`` logs and skips every token whose ``compute_trajectory``
raised, so a buggy agent silently produces an incomplete file that the server later rejects or
scores low. :func:`validate_submission` is the guard: it checks the metadata, every prediction and
(given the split's tokens) completeness, and reports each problem by name.

The pickle is read with a restricted unpickler that only materialises numpy arrays, plain Python
containers and the two NAVSIM/nuPlan dataclasses a submission may hold. Any other class is refused,
so validating a file from an untrusted source never runs its code, and NAVSIM need not be installed:
the dataclasses are rebuilt as plain records that keep their original class path.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from navsim_gmf.common.errors import UserInputError
from navsim_gmf.common.safe_pickle import UnsafePickleError, safe_load

# Keys written by NAVSIM's run_create_submission_pickle.py (v1.1 and v2.x alike).
METADATA_KEYS: Tuple[str, ...] = ("team_name", "authors", "email", "institution", "country / region")
# v1.1 writes one prediction table, v2.x one per stage of its two-stage evaluation.
PREDICTION_KEYS_V1: Tuple[str, ...] = ("predictions",)
PREDICTION_KEYS_V2: Tuple[str, ...] = ("first_stage_predictions", "second_stage_predictions")

TRAJECTORY_CLASS_PATH = "navsim.common.dataclasses.Trajectory"
SAMPLING_CLASS_PATH = "nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling"
# NAVSIM's leaderboard: 4 s at 0.5 s -> 8 poses of (x, y, heading).
DEFAULT_NUM_POSES = 8
POSE_DIM = 3
EXPECTED_POSE_DTYPE = np.float32

# How many individual problems to list before summarising (a broken agent fails every token).
MAX_LISTED_PROBLEMS = 20

_RECORD_CLASS_PATHS = (TRAJECTORY_CLASS_PATH, SAMPLING_CLASS_PATH)


class SubmissionError(UserInputError, ValueError):
    """The file is not a readable submission (not a pickle, or a refused class inside)."""


class PickledRecord:
    """Stand-in for a dataclass instance read from the pickle; ``class_path`` names the original."""

    class_path: str = ""

    def __setstate__(self, state: Any) -> None:
        # Dataclasses pickle their ``__dict__``; slots-style state comes as (dict, slots).
        if isinstance(state, tuple) and len(state) == 2:
            state = {**(state[0] or {}), **(state[1] or {})}
        self.__dict__.update(state)

    def __repr__(self) -> str:
        return f"<{self.class_path} {sorted(self.__dict__)}>"


def _record_class(class_path: str) -> type:
    return type(class_path.rsplit(".", 1)[1], (PickledRecord,), {"class_path": class_path})


_RECORD_CLASSES = {path: _record_class(path) for path in _RECORD_CLASS_PATHS}


def load_submission(path: Path) -> Dict[str, Any]:
    """Read a submission pickle without executing foreign code; raise SubmissionError if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise SubmissionError(f"submission file not found: {path}")
    try:
        with path.open("rb") as handle:
            submission = safe_load(handle, _RECORD_CLASSES, what=str(path))
    except UnsafePickleError as error:
        raise SubmissionError(
            f"{error} A NAVSIM submission holds only NAVSIM Trajectory objects with numpy arrays "
            "(was it written by another tool or a patched NAVSIM?)"
        ) from error
    except Exception as error:  # truncated file, not a pickle, ...
        raise SubmissionError(f"{path} is not a readable pickle: {error}") from error
    if not isinstance(submission, dict):
        raise SubmissionError(f"{path} holds a {type(submission).__name__}, expected a dict")
    return submission


@dataclass
class SubmissionReport:
    """Outcome of :func:`validate_submission`."""

    version: str  # "v1" (predictions) or "v2" (first/second stage predictions), "unknown" if neither
    num_predictions: Dict[str, int] = field(default_factory=dict)
    problems: List[str] = field(default_factory=list)
    missing_tokens: List[str] = field(default_factory=list)
    unexpected_tokens: List[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems and not self.missing_tokens

    def summary(self) -> str:
        lines = [f"submission format: {self.version}"]
        for key, count in self.num_predictions.items():
            lines.append(f"{key}: {count} predictions")
        shown = self.problems[:MAX_LISTED_PROBLEMS]
        lines += [f"PROBLEM: {problem}" for problem in shown]
        if len(self.problems) > len(shown):
            lines.append(f"... and {len(self.problems) - len(shown)} more problems")
        if self.missing_tokens:
            lines.append(f"MISSING {len(self.missing_tokens)} tokens of the split, e.g.:")
            lines += [f"  {token}" for token in self.missing_tokens[:MAX_LISTED_PROBLEMS]]
        if self.unexpected_tokens:
            lines.append(f"note: {len(self.unexpected_tokens)} tokens are not in the split")
        lines.append("OK" if self.ok else "INVALID")
        return "\n".join(lines)


def _class_path(obj: Any) -> str:
    if isinstance(obj, PickledRecord):
        return obj.class_path
    return f"{type(obj).__module__}.{type(obj).__qualname__}"


def _num_poses(trajectory: Any) -> int:
    sampling = getattr(trajectory, "trajectory_sampling", None)
    num_poses = getattr(sampling, "num_poses", None) if sampling is not None else None
    if num_poses is None and sampling is not None:
        # nuPlan's TrajectorySampling stores num_poses as a field; a bare record may hold only
        # time_horizon / interval_length.
        state = getattr(sampling, "__dict__", {})
        if state.get("time_horizon") and state.get("interval_length"):
            num_poses = int(round(state["time_horizon"] / state["interval_length"]))
    return int(num_poses) if num_poses else DEFAULT_NUM_POSES


def check_trajectory(token: str, trajectory: Any, num_poses: int = DEFAULT_NUM_POSES) -> List[str]:
    """Problems with one prediction (empty if it is a valid NAVSIM Trajectory of ``num_poses`` poses)."""
    if _class_path(trajectory) != TRAJECTORY_CLASS_PATH:
        return [f"{token}: value is {_class_path(trajectory)}, expected {TRAJECTORY_CLASS_PATH}"]
    poses = getattr(trajectory, "poses", None)
    if not isinstance(poses, np.ndarray):
        return [f"{token}: poses is {type(poses).__name__}, expected a numpy array"]
    expected = (num_poses, POSE_DIM)
    problems = []
    if poses.shape != expected:
        problems.append(f"{token}: poses shape {poses.shape}, expected {expected}")
    sampled = _num_poses(trajectory)
    if sampled != num_poses:
        problems.append(f"{token}: trajectory_sampling has {sampled} poses, expected {num_poses}")
    if poses.dtype != EXPECTED_POSE_DTYPE:
        problems.append(f"{token}: poses dtype {poses.dtype}, expected {np.dtype(EXPECTED_POSE_DTYPE)}")
    if np.issubdtype(poses.dtype, np.number) and not np.all(np.isfinite(poses)):
        problems.append(f"{token}: poses contain NaN or inf")
    return problems


def _prediction_tables(submission: Mapping[str, Any]) -> Tuple[str, Sequence[str]]:
    has_v1 = all(key in submission for key in PREDICTION_KEYS_V1)
    has_v2 = all(key in submission for key in PREDICTION_KEYS_V2)
    if has_v1 and not has_v2:
        return "v1", PREDICTION_KEYS_V1
    if has_v2 and not has_v1:
        return "v2", PREDICTION_KEYS_V2
    return "unknown", ()


def _merge_table(value: Any, key: str, problems: List[str]) -> Dict[str, Any]:
    # NAVSIM stores each table as a one-element list of {token: Trajectory}.
    if not isinstance(value, list) or not all(isinstance(part, dict) for part in value):
        problems.append(f"{key}: expected a list of {{token: Trajectory}} dicts, got {type(value).__name__}")
        return {}
    merged: Dict[str, Any] = {}
    for part in value:
        duplicated = merged.keys() & part.keys()
        if duplicated:
            problems.append(f"{key}: {len(duplicated)} tokens appear twice, e.g. {sorted(duplicated)[0]}")
        merged.update(part)
    return merged


def validate_submission(
    submission: Mapping[str, Any],
    expected_tokens: Optional[Iterable[str]] = None,
    num_poses: int = DEFAULT_NUM_POSES,
) -> SubmissionReport:
    """Check a loaded submission dict.

    :param expected_tokens: the split's tokens; every one must have a first-stage (v2) or the only
        (v1) prediction. ``None`` skips the completeness check.
    :param num_poses: the poses every trajectory must have: NAVSIM's leaderboard takes 8 (4 s at 2 Hz).
    :raises ValueError: for ``num_poses`` < 1.
    """
    if isinstance(num_poses, bool) or int(num_poses) != num_poses or num_poses < 1:
        raise ValueError(f"num_poses must be an integer >= 1, got {num_poses!r}")
    version, table_keys = _prediction_tables(submission)
    report = SubmissionReport(version=version)
    for key in METADATA_KEYS:
        value = submission.get(key)
        if not isinstance(value, str) or not value.strip():
            report.problems.append(f"metadata {key!r} is missing or empty")
    if not table_keys:
        report.problems.append(
            f"no prediction table: expected {PREDICTION_KEYS_V1} (NAVSIM v1.1) or "
            f"{PREDICTION_KEYS_V2} (v2.x), found keys {sorted(submission)}"
        )
        return report
    tables = {key: _merge_table(submission[key], key, report.problems) for key in table_keys}
    for key, table in tables.items():
        report.num_predictions[key] = len(table)
        if not table:
            report.problems.append(f"{key} is empty")
        counts: Dict[int, int] = {}
        for token, trajectory in table.items():
            report.problems += check_trajectory(f"{key}[{token}]", trajectory, num_poses)
            poses = getattr(trajectory, "poses", None)
            if isinstance(poses, np.ndarray) and poses.ndim >= 1:
                counts[poses.shape[0]] = counts.get(poses.shape[0], 0) + 1
        if len(counts) > 1:
            mix = ", ".join(f"{count} with {poses} poses" for poses, count in sorted(counts.items()))
            report.problems.insert(0, f"{key}: trajectories of mixed lengths ({mix})")
    if expected_tokens is not None:
        expected = set(expected_tokens)
        predicted = set(tables[table_keys[0]])
        report.missing_tokens = sorted(expected - predicted)
        report.unexpected_tokens = sorted(predicted - expected)
    return report


def read_token_file(path: Path) -> List[str]:
    """One token per line; blank lines and ``#`` comments ignored."""
    lines = Path(path).read_text().splitlines()
    return [line.strip() for line in lines if line.strip() and not line.lstrip().startswith("#")]
