"""Input checks: one message format, ``"<field> must be <allowed>, got <value!r>"``, raised as ``ValueError``.

Every layer checks its inputs with these few functions, so a user sees the same kind of message
whether a config value, a recipe key or a function argument is wrong. ``field`` names the value as
the user wrote it (``EISPHConfig.viscosity``, ``dataset.splits.train``, ``fluid[1].radius``).
"""

from __future__ import annotations

import enum
import math
from numbers import Integral, Real
from typing import Any, Mapping, NoReturn, Sequence, TypeVar

__all__ = ["fail", "require", "integer", "finite_float", "one_of", "table"]

E = TypeVar("E", bound=enum.Enum)


def fail(field: str, allowed: str, value: object) -> NoReturn:
    """Raise ``ValueError("<field> must be <allowed>, got <value!r>")``."""
    raise ValueError(f"{field} must be {allowed}, got {value!r}")


def require(ok: bool, field: str, allowed: str, value: object) -> None:
    """``fail(field, allowed, value)`` unless ``ok``."""
    if not ok:
        fail(field, allowed, value)


def integer(field: str, value: Any, minimum: int) -> int:
    """``value`` as an ``int`` if it is an integer (not a bool) ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, Integral) or value < minimum:
        fail(field, f"an integer >= {minimum}", value)
    return int(value)


def finite_float(field: str, value: Any, *, positive: bool = False, minimum: float | None = None) -> float:
    """``value`` as a ``float`` if it is a finite real number (not a bool), ``> 0`` with ``positive``
    and ``>= minimum`` with ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(float(value)):
        fail(field, "a finite number", value)
    value = float(value)
    if positive and not value > 0:
        fail(field, "> 0", value)
    if minimum is not None and value < minimum:
        fail(field, f">= {minimum}", value)
    return value


def one_of(field: str, value: Any, choices: type[E] | Sequence[Any]) -> Any:
    """``choices(value)`` for an enum class, else ``value`` if it is one of ``choices``."""
    if isinstance(choices, type) and issubclass(choices, enum.Enum):
        try:
            return choices(value)
        except ValueError:
            pass  # raised below, outside the handler, so the message stands alone
        fail(field, "one of " + ", ".join(repr(m.value) for m in choices), value)
    if value not in choices:
        fail(field, "one of " + ", ".join(repr(c) for c in choices), value)
    return value


def table(field: str, value: Any, keys: Sequence[str]) -> Mapping:
    """``value`` if it is a mapping whose keys are all in ``keys``."""
    if not isinstance(value, Mapping):
        fail(field, "a table", value)
    unknown = sorted(set(value) - set(keys))
    if unknown:
        raise ValueError(f"unknown key(s) {', '.join(unknown)} in [{field}]; valid keys: {', '.join(keys)}")
    return value
