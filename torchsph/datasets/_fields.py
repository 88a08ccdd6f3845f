"""Typed conversion of JSON values for the metadata dataclasses.

Each converter takes the full field label (``"DatasetMetadata.dx"``) so its
``ValueError`` names the field, and returns a plain Python value (tuples for
lists) so frozen dataclasses stay hashable and compare equal after a JSON round
trip.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from torch import Tensor

__all__ = ["to_int", "to_float", "to_bool", "to_str", "to_float_tuple", "to_int_tuple", "to_bool_tuple", "to_bounds",
           "to_pairs", "as_list"]


def _reject_bool(label: str, value: Any, what: str) -> None:
    # bool is a subclass of int in Python; `true` where a number belongs is a typo, not a 1.
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{label} must be {what}, got the bool {value!r}")


def to_int(label: str, value: Any) -> int:
    _reject_bool(label, value, "an int")
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)) and float(value).is_integer():
        return int(value)
    raise ValueError(f"{label} must be an int, got {value!r}")


def to_float(label: str, value: Any) -> float:
    _reject_bool(label, value, "a number")
    if not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{label} must be a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise ValueError(f"{label} must be finite, got {out!r}")
    return out


def to_bool(label: str, value: Any) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ValueError(f"{label} must be true or false, got {value!r}")


def to_str(label: str, value: Any) -> str:
    if isinstance(value, str):
        return value
    raise ValueError(f"{label} must be a string, got {value!r}")


def _as_list(label: str, value: Any) -> list:
    if isinstance(value, (Tensor, np.ndarray)):
        value = value.tolist()
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise ValueError(f"{label} must be a list, got {value!r}")
    return list(value)


as_list = _as_list


def to_pairs(label: str, value: Any) -> tuple[tuple[str, Any], ...]:
    """A JSON object of named numbers or strings (``{"trajectories": 3, "t_end": 0.2}``) as ``(key, value)``
    pairs in their order, so the frozen owner stays hashable; written back as an object."""
    if isinstance(value, Mapping):
        items = list(value.items())
    else:
        items = [tuple(item) if isinstance(item, (list, tuple)) else item for item in _as_list(label, value)]
        if not all(isinstance(item, tuple) and len(item) == 2 for item in items):
            raise ValueError(f"{label} must be an object of key: value, got {value!r}")
    out = []
    for key, item in items:
        if not isinstance(key, str):
            raise ValueError(f"{label} keys must be strings, got {key!r}")
        if isinstance(item, (bool, np.bool_)) or not isinstance(item, (str, int, float, np.integer, np.floating)):
            raise ValueError(f"{label}.{key} must be a number or a string, got {item!r}")
        out.append((key, item.item() if isinstance(item, np.generic) else item))
    return tuple(out)


def to_float_tuple(label: str, value: Any) -> tuple[float, ...]:
    return tuple(to_float(f"{label}[{i}]", v) for i, v in enumerate(_as_list(label, value)))


def to_int_tuple(label: str, value: Any) -> tuple[int, ...]:
    return tuple(to_int(f"{label}[{i}]", v) for i, v in enumerate(_as_list(label, value)))


def to_bool_tuple(label: str, value: Any) -> tuple[bool, ...]:
    return tuple(to_bool(f"{label}[{i}]", v) for i, v in enumerate(_as_list(label, value)))


def to_bounds(label: str, value: Any) -> tuple[tuple[float, float], ...]:
    rows = _as_list(label, value)
    out = []
    for i, row in enumerate(rows):
        pair = to_float_tuple(f"{label}[{i}]", row)
        if len(pair) != 2:
            raise ValueError(f"{label}[{i}] must be [lo, hi], got {row!r}")
        out.append((pair[0], pair[1]))
    return tuple(out)


def normalise_fields(obj: Any, converters: Mapping[str, Callable[[str, Any], Any]]) -> None:
    """Convert every non-``None`` field of the frozen dataclass ``obj`` in place with its converter.

    A ``None`` field without a default is an error naming it. Lists become tuples and numpy scalars
    Python numbers, so an instance read back from JSON compares equal and hashes.
    """
    owner = type(obj).__name__
    for field in dataclasses.fields(obj):
        value = getattr(obj, field.name)
        if value is None:
            if field.default is dataclasses.MISSING:
                raise ValueError(f"{owner}.{field.name} is required, got None")
            continue
        object.__setattr__(obj, field.name, converters[field.name](f"{owner}.{field.name}", value))


def as_numpy(value: Any) -> np.ndarray:
    """A tensor (detached, on the CPU) or array-like as a numpy array."""
    if isinstance(value, Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def map_codes(codes: np.ndarray, table: Mapping[int, int], what: str, dtype: type = np.int64) -> np.ndarray:
    """Particle-type codes translated through ``table``; unknown codes are an error naming them."""
    if not np.issubdtype(codes.dtype, np.integer):
        raise ValueError(f"particle_type must be an integer array, got dtype {codes.dtype}")
    unknown = sorted(int(c) for c in np.unique(codes) if int(c) not in table)
    if unknown:
        raise ValueError(f"particle_type holds {what} code(s) {unknown}; allowed codes are {sorted(table)}")
    out = np.empty(codes.shape, dtype=dtype)
    for src, dst in table.items():
        out[codes == src] = dst
    return out


def json_object(obj: Any, keys: Sequence[str]) -> dict[str, Any]:
    """The fields ``keys`` of ``obj`` as JSON values (tuples as lists), ``None`` fields omitted."""
    out: dict[str, Any] = {}
    for key in keys:
        value = getattr(obj, key)
        if value is None:
            continue
        if key == "bounds":
            value = [list(pair) for pair in value]
        elif key == "recipe_overrides":
            value = dict(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[key] = value
    return out
