"""Input checks: one message format, ``"<field> must be <allowed>, got <value!r>"``, raised as ``ValueError``.

Every layer checks its inputs with these few functions, so a user sees the same kind of message
whether a config value, a recipe key or a function argument is wrong. ``field`` names the value as
the user wrote it (``EISPHConfig.viscosity``, ``dataset.splits.train``, ``fluid[1].radius``).
"""

from __future__ import annotations

import difflib
import enum
import math
from numbers import Integral, Real
from typing import Any, Mapping, NoReturn, Sequence, TypeVar

__all__ = ["fail", "require", "integer", "finite_float", "one_of", "table", "unknown_keys", "close_name"]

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


def close_name(name: object, names: Sequence[str]) -> str | None:
    """The one of ``names`` closest to ``name`` (``difflib``'s ratio >= 0.6), or ``None``."""
    if not isinstance(name, str):
        return None
    close = difflib.get_close_matches(name, list(names), n=1)
    if not close:  # a case slip (``Resolution``) reads as far apart to difflib
        close = [n for n in names if n.lower() == name.lower()][:1]
    return close[0] if close else None


def unknown_keys(where: str, unknown: Sequence[str], keys: Sequence[str], *, tables: Sequence[str] = ()) -> ValueError:
    """The error for keys outside ``keys``: ``"unknown key 'resolutoin' in [dam-break]; did you mean
    'resolution'?"``, else the valid keys listed. ``where`` places them (``in [solver]``, ``at the top
    level``); names in ``tables`` were written as tables (``[solvr]``) and are named so."""
    unknown = sorted(unknown)

    def shown(name: str) -> str:
        return f"[{name}]" if name in tables else repr(name)

    kind = ("table" if unknown[0] in tables else "key") if len(unknown) == 1 else \
        ("tables" if all(u in tables for u in unknown) else "keys")
    head = f"unknown {kind} {', '.join(shown(u) for u in unknown)} {where}"
    hints = [(u, close_name(u, keys)) for u in unknown]
    hints = [(u, c) for u, c in hints if c is not None]
    if len(unknown) == 1 and hints:
        close = hints[0][1]
        return ValueError(f"{head}; did you mean {f'[{close}]' if unknown[0] in tables else repr(close)}?")
    tail = "; ".join(f"did you mean {c!r} for {u!r}?" for u, c in hints)
    return ValueError(f"{head}; {tail + ' ' if tail else ''}valid keys: {', '.join(keys)}")


def table(field: str, value: Any, keys: Sequence[str]) -> Mapping:
    """``value`` if it is a mapping whose keys are all in ``keys`` (an unknown one is named with the
    closest valid key)."""
    if not isinstance(value, Mapping):
        fail(field, "a table", value)
    unknown = set(value) - set(keys)
    if unknown:
        raise unknown_keys(f"in [{field}]", [str(u) for u in unknown], keys,
                           tables=[str(u) for u in unknown if isinstance(value[u], Mapping)])
    return value
