"""Checkpoint loading: Lightning ``.ckpt``, plain state dicts and ``.safetensors``, strictly.

Loading never runs pickled code unless the caller opts in (``allow_unsafe_pickle=True``): ``.ckpt``
and ``.pt`` files are read with ``torch.load(weights_only=True)``, which only rebuilds tensors and
plain containers. A mismatch between the file and the model raises :class:`CheckpointMismatchError`
listing the missing, unexpected and mis-shaped keys, instead of silently loading half a model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Mapping, Tuple, Union

import torch
from torch import nn

# NAVSIM's AgentLightningModule stores the agent as ``self.agent``: every key starts with this.
LIGHTNING_AGENT_PREFIX = "agent."
# DDP-wrapped models saved without unwrapping.
DDP_PREFIX = "module."
SAFETENSORS_SUFFIX = ".safetensors"
MAX_LISTED_KEYS = 15


class CheckpointError(RuntimeError):
    """A checkpoint could not be read."""


class CheckpointMismatchError(CheckpointError):
    """The checkpoint's keys or shapes do not match the model."""

    def __init__(self, path: str, missing: List[str], unexpected: List[str], mismatched: List[str]):
        self.missing, self.unexpected, self.mismatched = missing, unexpected, mismatched
        parts = [f"checkpoint {path} does not match the model (was it trained with another config?)"]
        for title, keys in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", mismatched)):
            if keys:
                shown = ", ".join(keys[:MAX_LISTED_KEYS])
                more = f" (+{len(keys) - MAX_LISTED_KEYS} more)" if len(keys) > MAX_LISTED_KEYS else ""
                parts.append(f"  {title} ({len(keys)}): {shown}{more}")
        super().__init__("\n".join(parts))


def _strip_prefix(state_dict: Mapping[str, torch.Tensor], prefix: str) -> Dict[str, torch.Tensor]:
    # Only a leading prefix: a submodule name containing "agent." must survive (NAVSIM's TransFuser
    # loader replaces the substring everywhere, which breaks such names).
    if state_dict and all(key.startswith(prefix) for key in state_dict):
        return {key[len(prefix):]: value for key, value in state_dict.items()}
    return dict(state_dict)


def read_state_dict(path: Union[str, Path], allow_unsafe_pickle: bool = False) -> Dict[str, torch.Tensor]:
    """Read a state dict from ``.safetensors``, a Lightning ``.ckpt`` or a plain ``torch.save`` file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    if path.suffix == SAFETENSORS_SUFFIX:
        from safetensors.torch import load_file

        try:
            payload: object = load_file(str(path), device="cpu")
        except Exception as error:
            raise CheckpointError(f"{path} is not a readable safetensors file: {error}") from error
    else:
        try:
            payload = torch.load(path, map_location="cpu", weights_only=not allow_unsafe_pickle)
        except Exception as error:
            hint = (
                "" if allow_unsafe_pickle else
                " If you trust this file and it holds pickled Python objects, pass "
                "allow_unsafe_pickle=True (agent.config.checkpoint.allow_unsafe_pickle=true)."
            )
            raise CheckpointError(f"could not read checkpoint {path}: {error}.{hint}") from error
    if isinstance(payload, Mapping) and "state_dict" in payload:
        payload = payload["state_dict"]
    if not isinstance(payload, Mapping) or not all(isinstance(v, torch.Tensor) for v in payload.values()):
        raise CheckpointError(f"{path} holds no state dict of tensors")
    state_dict = _strip_prefix(payload, LIGHTNING_AGENT_PREFIX)
    return _strip_prefix(state_dict, DDP_PREFIX)


def diff_state_dict(
    model: nn.Module, state_dict: Mapping[str, torch.Tensor]
) -> Tuple[List[str], List[str], List[str]]:
    """(missing, unexpected, shape-mismatched) keys of ``state_dict`` against ``model``."""
    expected = model.state_dict()
    missing = sorted(expected.keys() - state_dict.keys())
    unexpected = sorted(state_dict.keys() - expected.keys())
    mismatched = sorted(
        f"{key} {tuple(state_dict[key].shape)} vs model {tuple(expected[key].shape)}"
        for key in expected.keys() & state_dict.keys()
        if state_dict[key].shape != expected[key].shape
    )
    return missing, unexpected, mismatched


def load_checkpoint(model: nn.Module, path: Union[str, Path], allow_unsafe_pickle: bool = False) -> None:
    """Load ``path`` into ``model`` strictly; raise CheckpointMismatchError with the key diff."""
    state_dict = read_state_dict(path, allow_unsafe_pickle=allow_unsafe_pickle)
    missing, unexpected, mismatched = diff_state_dict(model, state_dict)
    if missing or unexpected or mismatched:
        raise CheckpointMismatchError(str(path), missing, unexpected, mismatched)
    model.load_state_dict(state_dict, strict=True)
