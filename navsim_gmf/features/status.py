"""Ego status feature, as NAVSIM TransFuser: driving command, velocity, acceleration (8 floats).

``status_feature = concat(driving_command (4,) one-hot [left, straight, right, unknown],
ego_velocity (2,) [vx, vy] m/s, ego_acceleration (2,) [ax, ay] m/s^2)``, all in the ego frame of the
current (last history) frame, float32, unnormalised (as TransFuser feeds it to its status encoder).
There is nothing to configure, so no config dataclass.
"""

from __future__ import annotations

from typing import Any, Tuple

import numpy as np

DRIVING_COMMAND_SIZE = 4
VELOCITY_SIZE = 2
ACCELERATION_SIZE = 2
STATUS_FEATURE_SIZE = DRIVING_COMMAND_SIZE + VELOCITY_SIZE + ACCELERATION_SIZE
# Slices of the 8-vector, for consumers that need one part (e.g. the planner's command embedding).
DRIVING_COMMAND_SLICE = slice(0, DRIVING_COMMAND_SIZE)
VELOCITY_SLICE = slice(DRIVING_COMMAND_SIZE, DRIVING_COMMAND_SIZE + VELOCITY_SIZE)
ACCELERATION_SLICE = slice(DRIVING_COMMAND_SIZE + VELOCITY_SIZE, STATUS_FEATURE_SIZE)


def _vector(value: Any, size: int, name: str) -> np.ndarray:
    if value is None:
        raise ValueError(f"status_feature: {name} is missing (None)")
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (size,):
        raise ValueError(f"status_feature: {name} must have shape ({size},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"status_feature: {name} has non-finite values: {array.tolist()}")
    return array


def status_feature(driving_command: Any, velocity: Any, acceleration: Any) -> np.ndarray:
    """TransFuser's status vector ``(8,)`` float32.

    :param driving_command: (4,) one-hot [left, straight, right, unknown] (ints or floats).
    :param velocity: (2,) ego velocity [vx, vy] (m/s, ego frame).
    :param acceleration: (2,) ego acceleration [ax, ay] (m/s^2, ego frame).
    :raises ValueError: for a missing part, a wrong shape or a non-finite value (named).
    """
    parts: Tuple[np.ndarray, ...] = (
        _vector(driving_command, DRIVING_COMMAND_SIZE, "driving_command"),
        _vector(velocity, VELOCITY_SIZE, "velocity"),
        _vector(acceleration, ACCELERATION_SIZE, "acceleration"),
    )
    # Each part is cast to float32 on its own first, as TransFuser's per-part torch.tensor does.
    return np.concatenate([part.astype(np.float32) for part in parts]).astype(np.float32)


def status_feature_from_ego_status(ego_status: Any) -> np.ndarray:
    """``status_feature`` of a NAVSIM ``EgoStatus`` (or any object with the same attributes)."""
    return status_feature(
        getattr(ego_status, "driving_command", None),
        getattr(ego_status, "ego_velocity", None),
        getattr(ego_status, "ego_acceleration", None),
    )


__all__ = [
    "status_feature",
    "status_feature_from_ego_status",
    "STATUS_FEATURE_SIZE",
    "DRIVING_COMMAND_SLICE",
    "VELOCITY_SLICE",
    "ACCELERATION_SLICE",
]
