"""One restricted unpickler for every pickle the package reads (NAVSIM caches and logs, submissions).

NAVSIM stores its dataset cache as gzip pickles of dicts of torch tensors, its logs as pickles of
dicts of numpy arrays and strings, and submissions as pickles of its ``Trajectory`` dataclass. A plain
``pickle.load`` of any of them runs whatever a ``__reduce__`` in the file says. :func:`safe_load`
rebuilds only plain containers, numpy arrays, torch tensors (their storages through
``torch.load(weights_only=True)``, not torch's own ``_load_from_bytes``, which unpickles without
restriction) and the record classes a caller names; anything else raises :class:`UnsafePickleError`
naming the class. Plain pickle stays available through each reader's ``allow_unsafe_pickle`` flag.
"""

from __future__ import annotations

import importlib
import io
import pickle
from typing import IO, Any, Mapping, Optional

from navsim_gmf.common.errors import UserInputError

# Globals that rebuild numpy arrays (numpy 1.x and 2.x spell the module differently) and builtins.
_NUMPY_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}
_BUILTIN_GLOBALS = {
    ("collections", "OrderedDict"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "complex"),
}
# torch.Tensor.__reduce_ex__ for a plain pickle: _rebuild_tensor_v2(storage, ...), storage from bytes.
_TORCH_REBUILD_GLOBALS = {("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_tensor")}
_TORCH_STORAGE_FROM_BYTES = ("torch.storage", "_load_from_bytes")


class UnsafePickleError(UserInputError, pickle.UnpicklingError):
    """The pickle asks for a class or function outside the allow-list."""


def _storage_from_bytes(data: bytes) -> Any:
    import torch

    return torch.load(io.BytesIO(data), weights_only=True)


class SafeUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only allow-listed globals (see the module docstring).

    :param records: class path -> class to build instead (e.g. a stand-in for NAVSIM's Trajectory).
    """

    def __init__(self, handle: IO[bytes], records: Optional[Mapping[str, type]] = None, what: str = "this file") -> None:
        super().__init__(handle)
        self._records = dict(records or {})
        self._what = what

    def find_class(self, module: str, name: str) -> Any:
        key = (module, name)
        if key in _NUMPY_GLOBALS or key in _BUILTIN_GLOBALS or key in _TORCH_REBUILD_GLOBALS:
            return getattr(importlib.import_module(module), name)
        if key == _TORCH_STORAGE_FROM_BYTES:
            return _storage_from_bytes
        path = f"{module}.{name}"
        if path in self._records:
            return self._records[path]
        raise UnsafePickleError(
            f"refusing to unpickle {path!r} from {self._what}: it may run code when loaded. "
            f"If you trust the file, read it with allow_unsafe_pickle (see the command's help)."
        )


def safe_load(handle: IO[bytes], records: Optional[Mapping[str, type]] = None, what: str = "this file",
              allow_unsafe_pickle: bool = False) -> Any:
    """Unpickle ``handle`` with :class:`SafeUnpickler` (or plain ``pickle`` when allowed)."""
    if allow_unsafe_pickle:
        return pickle.load(handle)
    return SafeUnpickler(handle, records, what).load()

