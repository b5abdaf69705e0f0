"""Checks shared by the configuration dataclasses: one wording for every rule.

Every ``*Config`` dataclass starts its ``__post_init__`` with :func:`reject_non_finite` (a NaN field
passes ``x <= 0`` checks, since every comparison with NaN is False) and states its other rules
with the helpers below, whose messages name the class and the field:
``PlannerConfig.dropout must be in [0, 1), got 1.5``. ``tests/test_validation.py`` walks every float
field of every config and checks that NaN and inf are refused.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any, Collection, Iterable

_FLOAT_TYPES = (float,)


def _label(config: Any, name: str) -> str:
    return f"{type(config).__name__}.{name}"


def config_error(config: Any, name: str, rule: str) -> ValueError:
    """The ValueError of a broken rule: ``<Class>.<field> must be <rule>, got <value>``."""
    return ValueError(f"{_label(config, name)} must be {rule}, got {getattr(config, name)!r}")


def _is_float_field(annotation: Any) -> bool:
    if annotation in _FLOAT_TYPES:
        return True
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Union:  # Optional[float]
        return any(_is_float_field(arg) for arg in args if arg is not type(None))
    if origin in (list, tuple, typing.List, typing.Tuple, typing.Sequence):
        return any(arg in _FLOAT_TYPES for arg in args)
    return False


def float_fields(config_type: type) -> list:
    """Names of the fields annotated float, Optional[float] or a list / tuple of floats."""
    hints = typing.get_type_hints(config_type)
    return [field.name for field in dataclasses.fields(config_type) if _is_float_field(hints.get(field.name))]


def reject_non_finite(config: Any, allow_infinite: Collection[str] = ()) -> None:
    """Raise for a NaN (or, unless listed in ``allow_infinite``, an infinite) float field.

    Integers given where a float is declared count as floats; None (an Optional's "off") passes.
    """
    for name in float_fields(type(config)):
        value = getattr(config, name)
        values: Iterable[Any] = value if isinstance(value, (list, tuple)) else (value,)
        for item in values:
            if item is None or isinstance(item, bool) or not isinstance(item, (int, float)):
                continue
            if math.isnan(item) or (math.isinf(item) and name not in allow_infinite):
                raise config_error(config, name, "a finite number")


def require_positive(config: Any, *names: str) -> None:
    """Each named field is > 0."""
    for name in names:
        if not getattr(config, name) > 0:
            raise config_error(config, name, "> 0")


def require_non_negative(config: Any, *names: str) -> None:
    """Each named field is >= 0."""
    for name in names:
        if not getattr(config, name) >= 0:
            raise config_error(config, name, ">= 0")


def require_at_least(config: Any, minimum: int, *names: str) -> None:
    """Each named field is an integer >= ``minimum``."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or int(value) != value or value < minimum:
            raise config_error(config, name, f"an integer >= {minimum}")


def require_fraction(config: Any, *names: str, upper_inclusive: bool = False) -> None:
    """Each named field lies in [0, 1) (or [0, 1] with ``upper_inclusive``): dropouts, probabilities."""
    for name in names:
        value = getattr(config, name)
        inside = 0.0 <= value <= 1.0 if upper_inclusive else 0.0 <= value < 1.0
        if not inside:
            raise config_error(config, name, "in [0, 1]" if upper_inclusive else "in [0, 1)")


def require_one_of(config: Any, name: str, choices: Collection[Any]) -> None:
    """The named field is one of ``choices``."""
    if getattr(config, name) not in choices:
        raise config_error(config, name, f"one of {tuple(choices)}")


def require_divisible(config: Any, name: str, divisor_name: str) -> None:
    """The named field is a multiple of another field (e.g. d_model of num_heads)."""
    value, divisor = getattr(config, name), getattr(config, divisor_name)
    if value % divisor != 0:
        raise config_error(config, name, f"divisible by {divisor_name} ({divisor})")


def require_less(config: Any, low_name: str, high_name: str) -> None:
    """Field ``low_name`` is < field ``high_name`` (both finite)."""
    low, high = getattr(config, low_name), getattr(config, high_name)
    if not low < high:
        raise ValueError(f"{_label(config, low_name)} ({low!r}) must be < {high_name} ({high!r})")


def set_fields(config: Any, *names: str) -> tuple:
    """The names among ``names`` whose field is set (not None): derived fields are checked once set."""
    return tuple(name for name in names if getattr(config, name) is not None)
