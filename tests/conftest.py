"""Shared pytest fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
# The real nuScenes keyframe lives beside the checkout (non-commercial licence: never copied in).
NUSCENES_SAMPLE_ENV = "NAVSIM_GMF_NUSCENES_SAMPLE"
DEFAULT_NUSCENES_SAMPLE = REPO_ROOT.parent / "shared" / "data" / "nuscenes_sample"


@pytest.fixture(scope="session")
def nuscenes_sample() -> Path:
    """Folder of the real nuScenes keyframe; skips the test when it is absent."""
    path = Path(os.environ.get(NUSCENES_SAMPLE_ENV, DEFAULT_NUSCENES_SAMPLE))
    if not path.is_dir() or not any(path.glob("*LIDAR_TOP*.pcd.bin")):
        pytest.skip(f"nuScenes sample not found at {path} (set {NUSCENES_SAMPLE_ENV})")
    return path
