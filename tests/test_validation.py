"""Every float field of every configuration refuses NaN and inf (navsim_gmf.common.validation)."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import math
import pathlib

import pytest

import navsim_gmf
from navsim_gmf.common import validation

PACKAGE = pathlib.Path(navsim_gmf.__file__).parent


def _config_classes():
    """Every ``*Config`` dataclass defined in the package (found in the source, so none is missed)."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text())
        names = [node.name for node in tree.body if isinstance(node, ast.ClassDef) and node.name.endswith("Config")
                 and not node.name.startswith("_")]
        if names:
            module = importlib.import_module(
                ".".join(("navsim_gmf",) + path.relative_to(PACKAGE).with_suffix("").parts).replace(".__init__", ""))
            found += [getattr(module, name) for name in names if dataclasses.is_dataclass(getattr(module, name))]
    return found


CONFIGS = _config_classes()
CASES = [(cls, name) for cls in CONFIGS for name in validation.float_fields(cls)]


def test_the_walk_finds_the_configs():
    names = {cls.__name__ for cls in CONFIGS}
    assert {"PlannerConfig", "DiffusionConfig", "PillarConfig", "LossConfig", "DemoConfig", "LidarConfig"} <= names
    assert len(CASES) > 80


@pytest.mark.parametrize("cls,name", CASES, ids=[f"{c.__name__}.{n}" for c, n in CASES])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_every_float_field_refuses_non_finite_values(cls, name, bad):
    default = cls()
    current = getattr(default, name)
    value = [bad] * max(1, len(current)) if isinstance(current, (list, tuple)) else bad
    if isinstance(current, tuple):
        value = tuple(value)
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{name}\b|{name}"):
        dataclasses.replace(default, **{name: value})


def test_helpers_name_class_field_and_value():
    @dataclasses.dataclass
    class ToyConfig:
        rate: float = 0.5
        heads: int = 4
        width: int = 32

        def __post_init__(self) -> None:
            validation.reject_non_finite(self)
            validation.require_fraction(self, "rate")
            validation.require_at_least(self, 1, "heads")
            validation.require_divisible(self, "width", "heads")

    with pytest.raises(ValueError, match=r"ToyConfig\.rate must be a finite number, got nan"):
        ToyConfig(rate=math.nan)
    with pytest.raises(ValueError, match=r"ToyConfig\.rate must be in \[0, 1\), got 1.0"):
        ToyConfig(rate=1.0)
    with pytest.raises(ValueError, match=r"ToyConfig\.heads must be an integer >= 1, got 0"):
        ToyConfig(heads=0)
    with pytest.raises(ValueError, match=r"ToyConfig\.width must be divisible by heads \(3\), got 32"):
        ToyConfig(heads=3)
