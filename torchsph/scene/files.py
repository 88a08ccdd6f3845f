"""Scene files (TOML) <-> typed configs. The only module that knows TOML or JSON exist.

A scene file names a built-in scene and overrides any of its documented keys::

    scene = "dam-break"
    resolution = 30          # particles across the column
    column_width = 0.05715   # [m]

    [solver]
    kernel = "wendland_c2"
    integrator = "rk2"

or describes a whole case with ``scene = "custom"`` (``torchsph.cases.custom.CustomSceneConfig``)::

    scene = "custom"
    dimension = 2
    spacing = 0.02                       # dx [m]
    t_end = 1.5                          # [s]

    [domain]                             # the fluid's box [m]
    lower = [0.0, 0.0]
    upper = [1.6, 0.8]

    [[fluid]]                            # one table per block
    shape = "box"
    lower = [0.0, 0.0]
    upper = [0.4, 0.6]

    [[wall]]
    shape = "tank"
    lower = [0.0, 0.0]
    upper = [1.6, 0.8]
    open_top = false

A custom file must give ``dimension``, ``spacing``, ``[domain]`` and at least one ``[[fluid]]``; without
``[[wall]]`` blocks it has no walls. Every other key starts from the scene's default.

Unknown keys and values of the wrong type or outside their range are errors that name the key path
(``fluid[1].shape``, counting blocks from 0) and what is allowed; an unknown key or table is named
with the closest valid one (``unknown key 'resolutoin' in [dam-break]; did you mean 'resolution'?``). ``torchsph run SCENE --print-config``
prints a complete file to start from.

This module knows no case: a config class names its scene in its ``SCENE`` class variable, and
``config_from_dict`` / ``load_scene_file`` take the table of config classes by scene name
(``torchsph.cases`` passes its registry's). A config class whose file must describe it whole lists
the keys a file must give in ``FILE_REQUIRED`` (a custom scene: its geometry never comes from the
default scene); its arrays of tables a file leaves out are then empty.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import types
import typing
from pathlib import Path
from typing import Any, Mapping

from torchsph.checks import close_name, require, unknown_keys
from torchsph.scene.scene import SolverSettings

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["config_from_dict", "config_to_dict", "config_to_toml", "load_scene_file", "read_toml", "with_overrides",
           "scene_name"]

#: what a file must hold for each scalar field type, as the messages say it
_SCALARS = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}
#: the plural, for lists (``a list of numbers``)
_PLURALS = {int: "integers", float: "numbers", str: "strings", bool: "booleans"}


def scene_name(config: object) -> str:
    """The scene a config describes: its class's ``SCENE``."""
    name = getattr(type(config), "SCENE", None)
    if not isinstance(name, str) or not dataclasses.is_dataclass(config):
        raise ValueError(f"not a scene config: {type(config).__name__}")
    return name


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _type_name(hint: Any) -> str:
    """``float``, ``list of float``, ``table``, ``array of tables``: what a file should hold."""
    if hint in _SCALARS:
        return _SCALARS[hint]
    if dataclasses.is_dataclass(hint):
        return "a table"
    args = typing.get_args(hint)
    if typing.get_origin(hint) is tuple and dataclasses.is_dataclass(args[0]):
        return "an array of tables"
    if typing.get_origin(hint) is tuple:
        inner = args[0]
        if inner in _PLURALS:
            return f"a list of {_PLURALS[inner]}"
        if typing.get_origin(inner) is tuple and typing.get_args(inner)[0] in _PLURALS:
            return f"a list of lists of {_PLURALS[typing.get_args(inner)[0]]}"
        return f"a list of {_type_name(inner)}"
    return str(hint)


def _optional(hint: Any) -> tuple[Any, bool]:
    """``(T, True)`` for ``T | None``, else ``(hint, False)``."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(hint)) == 2:
            return args[0], True
    return hint, False


def _coerce(key: str, hint: Any, value: Any) -> Any:
    """``value`` as the field type ``hint`` (scalars, ``T | None``, ``tuple[T, ...]``, dataclasses)."""
    base, optional = _optional(hint)
    if value is None and optional:
        return None
    if dataclasses.is_dataclass(base):
        if isinstance(value, base):
            return value
        if not isinstance(value, dict):
            raise ValueError(f"{key} must be a table, got {value!r}")
        return _build(base, key, value)
    origin, args = typing.get_origin(base), typing.get_args(base)
    if origin is tuple:
        if len(args) != 2 or args[1] is not Ellipsis:
            raise ValueError(f"{key}: unsupported field type {hint}")
        if not isinstance(value, (list, tuple)):
            kind = f"{_type_name(base)} or unset" if optional else _type_name(base)
            raise ValueError(f"{key} must be {kind}, got {value!r}")
        return tuple(_coerce(f"{key}[{i}]", args[0], v) for i, v in enumerate(value))
    if base not in _SCALARS:
        raise ValueError(f"{key}: unsupported field type {hint}")
    allowed = (int, float) if base is float else (base,)
    if isinstance(value, bool) and base is not bool or not isinstance(value, allowed):
        kind = f"{_SCALARS[base]} or unset" if optional else _SCALARS[base]
        raise ValueError(f"{key} must be {kind}, got {value!r}")
    if base is float:
        try:
            value = float(value)
        except OverflowError:  # an integer beyond the float range (TOML integers are 64-bit; Python's are not)
            value = math.inf if value > 0 else -math.inf
        require(math.isfinite(value), key, "a finite number", value)
    return value


def _build(cls: type, path: str, data: dict, *, label: str | None = None) -> object:
    """``cls(**data)`` with every value checked against its field type.

    ``path`` is the table's key path (``""`` at the top of a file, ``fluid[1]``); ``label`` names the
    top-level keys of a built-in scene (``dam-break.resolution``) as their own checks do.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    unknown = set(data) - set(fields)
    where = (f"in [{label}]" if label else f"in [{path}]" if path and "[" not in path else f"in {path}" if path
             else "at the top level")
    if unknown:
        # A table the file wrote at the top ([solvr]) is named as the file wrote it.
        tables = [name for name in unknown if isinstance(data[name], dict)
                  or (isinstance(data[name], list) and data[name] and all(isinstance(v, dict) for v in data[name]))]
        raise unknown_keys("at the top level" if label and tables else where, [str(u) for u in unknown],
                           list(fields), tables=tables)
    missing = [name for name, f in fields.items() if name not in data and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ValueError(f"missing key{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))} {where}")
    kwargs = {}
    for name, value in data.items():
        table = dataclasses.is_dataclass(_optional(hints[name])[0])
        # Tables sit at the top of a file whatever the scene: [solver], not [dam-break.solver].
        key = _join(path, name) if table or not label else f"{label}.{name}"
        kwargs[name] = _coerce(key, hints[name], value)
    try:
        return cls(**kwargs)
    except ArithmeticError as exc:  # a check's own arithmetic overflowed: values far beyond any scene's
        raise ValueError(f"{label or path or 'the scene'}: a value is out of the range its checks can compute "
                         f"with ({exc}): {', '.join(f'{k} = {v!r}' for k, v in data.items() if isinstance(v, (int, float)))}"
                         ) from None
    except ValueError as exc:
        # Blocks check themselves under their generic name (``fluid.radius``); name the entry instead.
        generic = getattr(cls, "KEY", None)
        message = str(exc)
        if generic and path != generic and message.startswith(generic + "."):
            raise ValueError(path + message[len(generic):]) from None
        raise


def config_from_dict(data: dict, configs: Mapping[str, type]) -> object:
    """A typed scene config from a dict: key ``scene`` names one of ``configs`` (config classes by scene
    name), table ``solver`` optional."""
    if not isinstance(data, dict):
        raise ValueError(f"a scene must be a table of keys, got {data!r}")
    data = dict(data)
    if "scene" not in data:
        close = [key for key in data if close_name(key, ["scene"]) == "scene"]
        hint = f" (the file has {close[0]!r}: did you mean 'scene'?)" if close else ""
        raise ValueError(f"missing key 'scene' at the top level: scene = \"<name>\" names a built-in scene "
                         f"({', '.join(configs)}){hint}")
    name = data.pop("scene")
    if not isinstance(name, str) or name not in configs:
        close = close_name(name, list(configs))
        hint = f"; did you mean {close!r}?" if close else ""
        raise ValueError(f"key 'scene' must name a built-in scene ({', '.join(configs)}), got {name!r}{hint}")
    cls = configs[name]
    if "solver" in data and isinstance(data["solver"], dict):
        # Start from the scene's own solver defaults, then apply the file's.
        defaults = dataclasses.asdict(cls().solver)
        unknown = set(data["solver"]) - set(defaults)
        if unknown:
            raise unknown_keys("in [solver]", [str(u) for u in unknown], list(defaults),
                               tables=[u for u in unknown if isinstance(data["solver"][u], dict)])
        data["solver"] = {**defaults, **data["solver"]}
    required = getattr(cls, "FILE_REQUIRED", None)
    if required is not None:
        # A file that describes the whole case: its geometry never comes from the default scene.
        missing = [key for key in required if key not in data]
        if missing:
            raise ValueError(f"a {name} scene needs the key(s) {', '.join(missing)} "
                             f"({getattr(cls, 'FILE_REQUIRED_HELP', ', '.join(required))})")
        for f in dataclasses.fields(cls):
            if _kind(cls, f.name) == "array":
                data.setdefault(f.name, [])
        return _build(cls, "", data)
    return _build(cls, "", data, label=name)


def load_scene_file(path: str | Path, configs: Mapping[str, type]) -> object:
    """Read a TOML scene file into a typed config (``configs``: config classes by scene name)."""
    return config_from_dict(read_toml(path, "scene file"), configs)


def read_toml(path: str | Path, what: str) -> dict:
    """The TOML document at ``path``; a file that is not UTF-8 text, not TOML or empty is a ``ValueError``
    naming it (``what``: ``scene file``, ``recipe``)."""
    path = Path(path)
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a {what} (TOML text): byte {exc.start} is not UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    if not data:
        raise ValueError(f"{path}: an empty {what}: it needs at least scene = \"<name>\"")
    return data


def config_to_dict(config: object) -> dict:
    """Plain dict (JSON-able) of a config, with its ``scene`` name."""
    return {"scene": scene_name(config), **dataclasses.asdict(config)}


def with_overrides(config: object, **changes: Any) -> object:
    """Replace scene keys and solver keys (``kernel``, ``integrator``, ...) by name; ``None`` keeps a value."""
    changes = {k: v for k, v in changes.items() if v is not None}
    solver_keys = {f.name for f in dataclasses.fields(SolverSettings)}
    solver_changes = {k: changes.pop(k) for k in list(changes) if k in solver_keys}
    scene_keys = {f.name for f in dataclasses.fields(config)}
    unknown = set(changes) - scene_keys
    if unknown:
        raise unknown_keys(f"for scene {scene_name(config)}", list(unknown), sorted(scene_keys | solver_keys))
    if solver_changes:
        changes["solver"] = dataclasses.replace(config.solver, **solver_changes)
    return dataclasses.replace(config, **changes)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def _kind(cls: type, name: str) -> str:
    """``table``, ``array`` (of tables) or ``key``: how field ``name`` of ``cls`` is written."""
    base = _optional(typing.get_type_hints(cls)[name])[0]
    if dataclasses.is_dataclass(base):
        return "table"
    args = typing.get_args(base)
    if typing.get_origin(base) is tuple and args and dataclasses.is_dataclass(args[0]):
        return "array"
    return "key"


def _key_lines(obj: object, *, unset: str, show_unset: bool = True) -> list[str]:
    """``key = value`` lines of a dataclass's plain fields; unset ones commented out (or left out)."""
    lines = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if _kind(type(obj), f.name) != "key":
            continue
        if value is None:
            if show_unset:
                lines.append(f"# {f.name} =   # unset: {f.metadata.get('unset', unset)}")
        else:
            lines.append(f"{f.name} = {_toml_value(value)}")
    return lines


def config_to_toml(config: object) -> str:
    """A complete TOML scene file for ``config`` (unset optional keys appear commented out).

    Loading the text gives back an equal config (``load_scene_file``).
    """
    cls = type(config)
    doc = (cls.__doc__ or "").strip().splitlines()[0]
    lines = [f"# torchsph scene file: {doc}", f"# keys and units: help({cls.__module__}.{cls.__name__})",
             f'scene = "{scene_name(config)}"']
    lines += _key_lines(config, unset="derived default")
    tables = [f.name for f in dataclasses.fields(config) if _kind(cls, f.name) == "table"]
    for name in tables:
        lines += ["", f"[{name}]"]
        lines += _key_lines(getattr(config, name), unset="adaptive" if name == "solver" else "default")
    # Arrays of tables last: a key after [[wall]] would belong to the last wall. An empty array is
    # left out (a custom file without [[wall]] has no walls).
    for name in (f.name for f in dataclasses.fields(config) if _kind(cls, f.name) == "array"):
        for block in getattr(config, name):
            # A block's unset keys are another shape's: left out rather than listed.
            lines += ["", f"[[{name}]]"] + _key_lines(block, unset="", show_unset=False)
    return "\n".join(lines) + "\n"
