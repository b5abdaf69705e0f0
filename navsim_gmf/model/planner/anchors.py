"""Trajectory anchors for the truncated-diffusion planner.

An anchor set is ``K`` trajectories of ``P`` waypoints ``(x, y)`` in metres in the ego rear-axle frame,
an array of shape ``(K, P, 2)``. The planner starts its denoising from (noised) anchors, so they are
the planner's prior over driving modes. DiffusionDrive obtained them by k-means (K = 20) on the
flattened 16-D future trajectories of navtrain but never released the clustering script:
:func:`compute_anchors` and :func:`trajectories_from_cache` are that script.
"""

from __future__ import annotations

import gzip
import os
import pickle
from pathlib import Path
from typing import Optional, Union

import numpy as np

from navsim_gmf.common.atomic import atomic_path
from navsim_gmf.common.safe_pickle import UnsafePickleError, safe_load
from navsim_gmf.features.keys import TARGET_BUILDER_NAME, TRAJECTORY_KEY
from navsim_gmf.geometry import XY_DIMS

# Waypoints per trajectory and their spacing: NAVSIM's default 4 s horizon at 2 Hz.
DEFAULT_NUM_POSES = 8
DEFAULT_POSE_INTERVAL_S = 0.5
# K = 20 modes as DiffusionDrive.
DEFAULT_NUM_MODES = 20
DEFAULT_KMEANS_ITERS = 100
# Lloyd iterations stop once no centre moves more than this (metres in the flattened 16-D space).
KMEANS_TOLERANCE_M = 1e-6
# The target builder whose cached dict holds the trajectory target.
DEFAULT_TARGET_NAME = TARGET_BUILDER_NAME
CACHE_SUFFIX = ".gz"

PathLike = Union[str, os.PathLike]


def _validate_trajectories(trajectories: np.ndarray) -> np.ndarray:
    arr = np.asarray(trajectories)
    if arr.ndim != 3 or arr.shape[2] not in (2, 3):
        raise ValueError(f"trajectories must have shape (N, P, 2 or 3), got {arr.shape}")
    arr = arr[..., :XY_DIMS].astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError("trajectories contain NaN or infinite values")
    return arr


def _squared_distances(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(N, D) x (K, D) -> (N, K) squared Euclidean distances (vectorised)."""
    # Expanded form ||p||^2 - 2 p.c + ||c||^2 is fast but can go slightly negative by rounding.
    d2 = (points**2).sum(1)[:, None] - 2.0 * points @ centres.T + (centres**2).sum(1)[None, :]
    return np.maximum(d2, 0.0)


def _squared_distances_ref(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Plain reference of :func:`_squared_distances`: explicit loops."""
    out = np.empty((points.shape[0], centres.shape[0]), dtype=np.float64)
    for i in range(points.shape[0]):
        for k in range(centres.shape[0]):
            diff = points[i] - centres[k]
            out[i, k] = float(np.dot(diff, diff))
    return out


def _kmeans_plus_plus_init(points: np.ndarray, num_modes: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding: each new centre drawn with probability proportional to D^2."""
    centres = [points[rng.integers(points.shape[0])]]
    closest = _squared_distances(points, centres[0][None])[:, 0]
    for _ in range(1, num_modes):
        total = closest.sum()
        if total <= 0.0:
            # Fewer distinct points than modes: the caller checks this, so this is a duplicate-heavy
            # set; fall back to a uniform draw so seeding still terminates.
            index = rng.integers(points.shape[0])
        else:
            index = rng.choice(points.shape[0], p=closest / total)
        centres.append(points[index])
        closest = np.minimum(closest, _squared_distances(points, points[index][None])[:, 0])
    return np.stack(centres)


def compute_anchors(
    trajectories: np.ndarray,
    num_modes: int = DEFAULT_NUM_MODES,
    seed: int = 0,
    iters: int = DEFAULT_KMEANS_ITERS,
) -> np.ndarray:
    """K-means anchors over flattened ``P x 2`` waypoint vectors.

    :param trajectories: (N, P, 2) or (N, P, 3) future trajectories (x, y[, heading]); heading ignored.
    :param num_modes: K, the number of anchors.
    :param seed: seed of the k-means++ initialisation; the result is a deterministic function of it.
    :param iters: maximum Lloyd iterations.
    :return: (K, P, 2) float32 cluster centres, sorted by (final x, final y) so the order is stable.
    """
    if num_modes < 1:
        raise ValueError(f"num_modes must be >= 1, got {num_modes}")
    if iters < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")
    xy = _validate_trajectories(trajectories)
    num_samples, num_poses = xy.shape[:2]
    points = xy.reshape(num_samples, num_poses * XY_DIMS)
    num_distinct = np.unique(points, axis=0).shape[0]
    if num_distinct < num_modes:
        raise ValueError(
            f"k-means needs at least num_modes={num_modes} distinct trajectories, got {num_distinct} "
            f"(of N={num_samples})"
        )
    rng = np.random.default_rng(seed)
    centres = _kmeans_plus_plus_init(points, num_modes, rng)
    for _ in range(iters):
        d2 = _squared_distances(points, centres)
        assignment = d2.argmin(1)
        new_centres = centres.copy()
        for k in range(num_modes):
            members = assignment == k
            if members.any():
                new_centres[k] = points[members].mean(0)
            else:
                # An empty cluster is re-seeded at the point worst served by the current centres.
                worst = d2[np.arange(num_samples), assignment].argmax()
                new_centres[k] = points[worst]
                assignment[worst] = k
        shift = np.abs(new_centres - centres).max()
        centres = new_centres
        if shift <= KMEANS_TOLERANCE_M:
            break
    anchors = centres.reshape(num_modes, num_poses, XY_DIMS)
    order = np.lexsort((anchors[:, -1, 1], anchors[:, -1, 0]))
    return anchors[order].astype(np.float32)


def validate_anchors(anchors: np.ndarray, num_poses: Optional[int] = None) -> np.ndarray:
    """Check an anchor array is (K, P, 2), finite, and (optionally) has ``num_poses`` waypoints."""
    arr = np.asarray(anchors)
    if arr.ndim != 3 or arr.shape[2] != XY_DIMS or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"anchors must have shape (K, P, 2) with K, P >= 1, got {arr.shape}")
    if num_poses is not None and arr.shape[1] != num_poses:
        raise ValueError(f"anchors have {arr.shape[1]} waypoints, expected num_poses={num_poses}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"anchors must be numeric, got dtype {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("anchors contain NaN or infinite values")
    return arr.astype(np.float32)


def save_anchors(path: PathLike, anchors: np.ndarray) -> None:
    """Write anchors as ``.npy`` atomically (a temp file in the same folder, then a rename), with the
    permissions a plain write would give: an error mid-write leaves any previous file untouched."""
    arr = validate_anchors(anchors)
    with atomic_path(path) as temporary:
        with open(temporary, "wb") as handle:
            np.save(handle, arr, allow_pickle=False)
            handle.flush()
            os.fsync(handle.fileno())


def load_anchors(path: PathLike, num_poses: Optional[int] = None) -> np.ndarray:
    """Read anchors written by :func:`save_anchors`; returns (K, P, 2) float32.

    :raises FileNotFoundError: no such file.
    :raises ValueError: not a ``.npy`` array, wrong shape, wrong number of waypoints, or non-finite.
    """
    target = Path(path)
    if not target.is_file():
        raise FileNotFoundError(f"anchor file not found: {target}")
    try:
        arr = np.load(target, allow_pickle=False)
    except (ValueError, OSError, EOFError) as error:  # EOFError: an empty file
        raise ValueError(f"anchor file {target} is not a readable .npy array: {error}") from error
    try:
        return validate_anchors(arr, num_poses=num_poses)
    except ValueError as error:
        raise ValueError(f"anchor file {target}: {error}") from error


# Built-in demo set: speeds (m/s) x curvatures (1/m). Chosen to span standstill to ~50 km/h and
# turns of radius down to 10 m, so a demo planner has distinct modes without any data.
KINEMATIC_SPEEDS_MPS = (0.0, 2.0, 5.0, 8.0, 11.0, 14.0)
KINEMATIC_CURVATURES_PER_M = (0.0, 0.02, -0.02, 0.05, -0.05, 0.1, -0.1)
# Below this |curvature * arc length| the straight-line limit is used (avoids 0/0).
STRAIGHT_LIMIT = 1e-9


def kinematic_anchor_set(
    num_modes: int, num_poses: int = DEFAULT_NUM_POSES, dt: float = DEFAULT_POSE_INTERVAL_S
) -> np.ndarray:
    """A small built-in anchor set of constant-speed, constant-curvature arcs. FOR TESTS AND DEMOS ONLY.

    Do not train on NAVSIM with it: real anchors come from :func:`compute_anchors` on navtrain.
    Modes are the first ``num_modes`` of speeds x curvatures ordered by speed then curvature.

    :return: (num_modes, num_poses, 2) float32.
    """
    combos = [(v, c) for v in KINEMATIC_SPEEDS_MPS for c in KINEMATIC_CURVATURES_PER_M]
    # Standstill repeats for every curvature: keep one, so modes are distinct.
    combos = [combos[0]] + [vc for vc in combos if vc[0] > 0.0]
    if not 1 <= num_modes <= len(combos):
        raise ValueError(f"num_modes must be in [1, {len(combos)}] for the kinematic set, got {num_modes}")
    if num_poses < 1:
        raise ValueError(f"num_poses must be >= 1, got {num_poses}")
    if dt <= 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    times = dt * np.arange(1, num_poses + 1, dtype=np.float64)
    anchors = np.zeros((num_modes, num_poses, XY_DIMS), dtype=np.float64)
    for index, (speed, curvature) in enumerate(combos[:num_modes]):
        arc = speed * times
        if abs(curvature) * arc[-1] < STRAIGHT_LIMIT:
            anchors[index, :, 0] = arc
        else:
            anchors[index, :, 0] = np.sin(curvature * arc) / curvature
            anchors[index, :, 1] = (1.0 - np.cos(curvature * arc)) / curvature
    return anchors.astype(np.float32)


def _load_cache_pickle(path: Path, allow_unsafe_pickle: bool = False) -> dict:
    # NAVSIM's dataset cache: a gzip-compressed pickle of a dict of tensors, read without running code.
    try:
        with gzip.open(path, "rb") as handle:
            return safe_load(handle, what=str(path), allow_unsafe_pickle=allow_unsafe_pickle)
    except UnsafePickleError:
        raise
    except (OSError, EOFError, pickle.UnpicklingError, ValueError) as error:
        raise ValueError(f"cache file {path} is unreadable (truncated or not a gzip pickle): {error}") from error


def trajectories_from_cache(
    cache_dir: PathLike, target_name: str = DEFAULT_TARGET_NAME, allow_unsafe_pickle: bool = False
) -> np.ndarray:
    """Stack the ``"trajectory"`` targets of a NAVSIM dataset cache.

    Reads ``<cache_dir>/<log>/<token>/<target_name>.gz`` (as written by ``run_dataset_caching.py``).
    Tokens without that file are skipped (a cache may hold other agents' builders).

    :return: (N, P, 3) float32 trajectories (x, y, heading), sorted by (log, token) path.
    :raises FileNotFoundError: ``cache_dir`` missing, or no file named ``<target_name>.gz`` found.
    :raises ValueError: a file lacks the trajectory key or trajectories have inconsistent shapes.
    """
    root = Path(cache_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"cache directory not found: {root}")
    files = sorted(root.glob(f"*/*/{target_name}{CACHE_SUFFIX}"))
    if not files:
        raise FileNotFoundError(f"no '{target_name}{CACHE_SUFFIX}' files under {root}/<log>/<token>/")
    trajectories = []
    for file in files:
        data = _load_cache_pickle(file, allow_unsafe_pickle)
        if not isinstance(data, dict) or TRAJECTORY_KEY not in data:
            raise ValueError(f"{file} has no '{TRAJECTORY_KEY}' entry")
        value = data[TRAJECTORY_KEY]
        array = value.detach().cpu().numpy() if hasattr(value, "detach") else np.asarray(value)
        if array.ndim != 2 or array.shape[1] != 3:
            raise ValueError(f"{file}: trajectory must be (P, 3), got {array.shape}")
        if trajectories and array.shape != trajectories[0].shape:
            raise ValueError(f"{file}: trajectory shape {array.shape} differs from {trajectories[0].shape}")
        trajectories.append(array.astype(np.float32))
    return np.stack(trajectories)
