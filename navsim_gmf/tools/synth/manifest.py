"""The manifest of a synthetic split: written last, required by the reader.

A split is many files (one pickle per log, thousands of sensor blobs). ``generate_split`` writes the
manifest after everything else, so a split cut short by Ctrl-C, or one whose folder also holds files
of another run, is refused by name instead of being read as if complete.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import List, Optional, Sequence

from navsim_gmf.common.errors import UserInputError

# Written last as navsim_logs/<split>.manifest.json, beside the split's folder and not in it: NAVSIM's
# SceneLoader unpickles every file in navsim_logs/<split> (v1.1 and v2), so a manifest there breaks
# it. The reader refuses a split without its manifest, or whose files differ.
MANIFEST_SUFFIX = ".manifest.json"
MANIFEST_FORMAT = 1
HASH_CHUNK_BYTES = 1 << 20


class IncompleteSplitError(UserInputError, RuntimeError):
    """A split's files do not match its manifest (or it has none): an interrupted or mixed run."""


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(HASH_CHUNK_BYTES), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _sensor_files(folder: Path) -> int:
    return sum(1 for path in folder.rglob("*") if path.is_file()) if folder.is_dir() else 0


def split_manifest(logs_path: Path, blobs_path: Path, log_names: Sequence[str]) -> dict:
    """What a complete split holds: per log its pickle's size and hash and its sensor file count."""
    return {"format": MANIFEST_FORMAT, "logs": {
        name: {"pickle_bytes": (logs_path / f"{name}.pkl").stat().st_size,
               "pickle_sha256": _sha256(logs_path / f"{name}.pkl"),
               "sensor_files": _sensor_files(blobs_path / name)}
        for name in log_names}}


def manifest_path(logs_path: Path) -> Path:
    """Where the manifest of the split in ``navsim_logs/<split>`` lives: ``navsim_logs/<split>.manifest.json``."""
    logs_path = Path(logs_path)
    return logs_path.parent / f"{logs_path.name}{MANIFEST_SUFFIX}"


def check_split(logs_path: Path, blobs_path: Optional[Path] = None) -> List[str]:
    """The log names of a complete split; raise IncompleteSplitError naming what differs."""
    path = manifest_path(logs_path)
    if not path.is_file():
        raise IncompleteSplitError(
            f"{logs_path} has no manifest {path.name}: the split is incomplete (an interrupted `navsim-gmf synth`?) "
            f"or was not written by navsim-gmf; regenerate it with --overwrite"
        )
    manifest = json.loads(path.read_text())
    logs = manifest.get("logs", {})
    found = sorted(path.stem for path in Path(logs_path).glob("*.pkl"))
    if found != sorted(logs):
        raise IncompleteSplitError(
            f"{logs_path} holds logs {found} but its manifest lists {sorted(logs)}: files of another run are mixed in"
        )
    for name, entry in logs.items():
        pickle_path = Path(logs_path) / f"{name}.pkl"
        if pickle_path.stat().st_size != entry["pickle_bytes"] or _sha256(pickle_path) != entry["pickle_sha256"]:
            raise IncompleteSplitError(f"{pickle_path} differs from the split's manifest (changed or truncated)")
        if blobs_path is not None and _sensor_files(Path(blobs_path) / name) != entry["sensor_files"]:
            raise IncompleteSplitError(
                f"{Path(blobs_path) / name} holds {_sensor_files(Path(blobs_path) / name)} sensor files, the manifest "
                f"{entry['sensor_files']}: missing or stray files"
            )
    return sorted(logs)
