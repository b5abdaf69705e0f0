"""Checkpoint reading: formats, prefixes, strictness, no pickled code by default."""

from __future__ import annotations

import pickle

import pytest
import torch
from safetensors.torch import save_file
from torch import nn

from navsim_gmf.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    load_checkpoint,
    read_state_dict,
)


def _model() -> nn.Module:
    torch.manual_seed(0)
    # A submodule whose name contains "agent." must survive prefix stripping.
    return nn.ModuleDict({"agent_head": nn.Linear(3, 2), "my_agent": nn.ModuleDict({"fc": nn.Linear(2, 2)})})


def _assert_same(a: nn.Module, b: nn.Module) -> None:
    for (key_a, value_a), (key_b, value_b) in zip(a.state_dict().items(), b.state_dict().items()):
        assert key_a == key_b
        torch.testing.assert_close(value_a, value_b, rtol=0, atol=0)


def test_lightning_ckpt_with_agent_prefix(tmp_path):
    source = _model()
    path = tmp_path / "epoch=9-step=100.ckpt"
    state = {f"agent.{key}": value for key, value in source.state_dict().items()}
    torch.save({"state_dict": state, "epoch": 9, "global_step": 100}, path)
    target = nn.ModuleDict({"agent_head": nn.Linear(3, 2), "my_agent": nn.ModuleDict({"fc": nn.Linear(2, 2)})})
    load_checkpoint(target, path)
    _assert_same(source, target)


def test_plain_state_dict_and_safetensors(tmp_path):
    source = _model()
    plain, tensors = tmp_path / "model.pt", tmp_path / "model.safetensors"
    torch.save(source.state_dict(), plain)
    save_file({k: v.contiguous() for k, v in source.state_dict().items()}, str(tensors))
    for path in (plain, tensors):
        target = _model()
        with torch.no_grad():
            for parameter in target.parameters():
                parameter.zero_()
        load_checkpoint(target, path)
        _assert_same(source, target)


def test_mismatch_lists_missing_unexpected_and_shapes(tmp_path):
    state = _model().state_dict()
    state.pop("agent_head.bias")
    state["extra.weight"] = torch.zeros(1)
    state["my_agent.fc.weight"] = torch.zeros(5, 5)
    path = tmp_path / "bad.pt"
    torch.save(state, path)
    with pytest.raises(CheckpointMismatchError) as info:
        load_checkpoint(_model(), path)
    assert info.value.missing == ["agent_head.bias"]
    assert info.value.unexpected == ["extra.weight"]
    assert info.value.mismatched == ["my_agent.fc.weight (5, 5) vs model (2, 2)"]
    assert "missing (1): agent_head.bias" in str(info.value)


def test_pickled_code_is_refused_by_default(tmp_path):
    class Payload:
        def __reduce__(self):
            return (print, ("pickled code ran",))

    path = tmp_path / "evil.ckpt"
    with path.open("wb") as handle:
        pickle.dump({"state_dict": {}, "x": Payload()}, handle)
    with pytest.raises(CheckpointError, match="allow_unsafe_pickle"):
        read_state_dict(path)


def test_corrupt_and_absent_files(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        read_state_dict(tmp_path / "none.ckpt")
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="safetensors"):
        read_state_dict(corrupt)
    truncated = tmp_path / "truncated.ckpt"
    torch.save(_model().state_dict(), truncated)
    truncated.write_bytes(truncated.read_bytes()[:50])
    with pytest.raises(CheckpointError, match="truncated.ckpt is not a PyTorch checkpoint"):
        read_state_dict(truncated)
