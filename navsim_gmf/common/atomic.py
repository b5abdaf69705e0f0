"""Outputs that are complete or absent: atomic files, atomic folders, and output-folder rules.

A file is written under a temporary name in its own folder and renamed into place (``os.replace`` is
atomic on one filesystem), so an interrupted run leaves the previous file or none, never half of
one. Files get the permissions a plain ``open`` would give (0666 minus the umask), not the 0600 of
``tempfile``. A folder of many files (a synthetic split, the demo report) is built under a temporary
name and renamed in one step, or carries a manifest written last that readers require.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator, Union

from navsim_gmf.common.errors import UserInputError

PathLike = Union[str, os.PathLike]
TEMP_PREFIX = ".partial-"
DEFAULT_FILE_MODE = 0o666


class OutputExistsError(UserInputError, FileExistsError):
    """The output folder holds files from an earlier run and overwriting was not asked for."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def normal_permissions(path: PathLike) -> None:
    """chmod a temporary file to what ``open(path, "w")`` would have created."""
    os.chmod(path, DEFAULT_FILE_MODE & ~_umask())


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it into place, else delete it."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f"{TEMP_PREFIX}{target.name}.", dir=str(target.parent))
    os.close(fd)
    temporary = Path(name)
    try:
        yield temporary
        normal_permissions(temporary)
        os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (fsync'd before the rename)."""
    with atomic_path(path) as temporary:
        with open(temporary, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())


def atomic_write_text(path: PathLike, text: str) -> None:  # noqa: D103
    atomic_write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_directory(path: PathLike) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``path``; on success it replaces ``path`` (an earlier
    folder there is removed), else it is deleted and ``path`` is left as it was."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(prefix=f"{TEMP_PREFIX}{target.name}.", dir=str(target.parent)))
    try:
        yield temporary
        os.chmod(temporary, 0o777 & ~_umask())
        if target.exists():
            retired = target.with_name(f"{TEMP_PREFIX}old-{target.name}")
            shutil.rmtree(retired, ignore_errors=True)
            os.replace(target, retired)
            os.replace(temporary, target)
            shutil.rmtree(retired, ignore_errors=True)
        else:
            os.replace(temporary, target)
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)
        raise


def prepare_output_folder(path: PathLike, overwrite: bool, what: str) -> Path:
    """Create ``path``; refuse a non-empty one unless ``overwrite``, which empties it first.

    :param what: the command, for the message (e.g. "navsim-gmf synth").
    :raises OutputExistsError: ``path`` holds files and ``overwrite`` is False.
    """
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise OutputExistsError(f"{folder} exists and is not a folder")
    if folder.is_dir() and any(folder.iterdir()):
        if not overwrite:
            raise OutputExistsError(
                f"{folder} is not empty: {what} would mix its output with an earlier run's. Pick an empty "
                f"folder, or pass --overwrite to replace what is there"
            )
        for child in folder.iterdir():
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    folder.mkdir(parents=True, exist_ok=True)
    return folder
