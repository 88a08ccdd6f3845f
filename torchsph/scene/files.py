"""Scene files (TOML) <-> typed configs. The only module that knows TOML or JSON exist.

A scene file names a built-in scene and overrides any of its documented keys::

    scene = "dam-break"
    resolution = 30          # particles across the column
    column_width = 0.05715   # [m]

    [solver]
    kernel = "wendland_c2"
    integrator = "rk2"

Unknown keys and values of the wrong type or outside their range are errors that name the key and
what is allowed. ``torchsph run SCENE --print-config`` prints a complete file to start from.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

from torchsph.scene.scenes import SCENES, SolverSettings

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["config_from_dict", "config_to_dict", "config_to_toml", "load_scene_file", "with_overrides",
           "scene_name"]

_TYPES = {"int": (int,), "float": (int, float), "str": (str,), "bool": (bool,)}


def scene_name(config: object) -> str:
    for name, (cls, _) in SCENES.items():
        if isinstance(config, cls):
            return name
    raise ValueError(f"not a scene config: {type(config).__name__}")


def _coerce(owner: str, f: dataclasses.Field, value: Any) -> Any:
    spec = str(f.type).replace(" ", "")
    optional = spec.endswith("|None")
    base = spec[: -len("|None")] if optional else spec
    allowed = _TYPES.get(base)
    if allowed is None:
        raise ValueError(f"{owner}.{f.name}: unsupported field type {f.type}")
    if value is None and optional:
        return None
    if isinstance(value, bool) and base != "bool" or not isinstance(value, allowed):
        kind = f"{base} or unset" if optional else base
        raise ValueError(f"{owner}.{f.name} must be {kind}, got {value!r} ({type(value).__name__})")
    if base == "float":
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{owner}.{f.name} must be finite, got {value!r}")
    return value


def _build(cls: type, owner: str, data: dict) -> object:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown key(s) {', '.join(unknown)} in [{owner}]; valid keys: {', '.join(fields)}")
    kwargs = {}
    for name, value in data.items():
        f = fields[name]
        if f.name == "solver":
            if not isinstance(value, dict):
                raise ValueError(f"{owner}.solver must be a table of solver settings")
            kwargs[name] = _build(SolverSettings, "solver", value)
        else:
            kwargs[name] = _coerce(owner, f, value)
    return cls(**kwargs)


def config_from_dict(data: dict) -> object:
    """A typed scene config from a dict: key ``scene`` names the built-in scene, table ``solver`` optional."""
    data = dict(data)
    name = data.pop("scene", None)
    if name not in SCENES:
        raise ValueError(f"key 'scene' must name a built-in scene ({', '.join(SCENES)}), got {name!r}")
    cls = SCENES[name][0]
    if "solver" in data and isinstance(data["solver"], dict):
        # Start from the scene's own solver defaults, then apply the file's.
        defaults = dataclasses.asdict(cls().solver)
        unknown = sorted(set(data["solver"]) - set(defaults))
        if unknown:
            raise ValueError(f"unknown key(s) {', '.join(unknown)} in [solver]; valid keys: {', '.join(defaults)}")
        data["solver"] = {**defaults, **data["solver"]}
    return _build(cls, name, data)


def load_scene_file(path: str | Path) -> object:
    """Read a TOML scene file into a typed config."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from exc
    return config_from_dict(data)


def config_to_dict(config: object) -> dict:
    """Plain dict (JSON-able) of a config, with its ``scene`` name."""
    return {"scene": scene_name(config), **dataclasses.asdict(config)}


def with_overrides(config: object, **changes: Any) -> object:
    """Replace scene keys and solver keys (``kernel``, ``integrator``, ...) by name; ``None`` keeps a value."""
    changes = {k: v for k, v in changes.items() if v is not None}
    solver_keys = {f.name for f in dataclasses.fields(SolverSettings)}
    solver_changes = {k: changes.pop(k) for k in list(changes) if k in solver_keys}
    scene_keys = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(changes) - scene_keys)
    if unknown:
        raise ValueError(f"unknown key(s) {', '.join(unknown)} for scene {scene_name(config)}; "
                         f"valid keys: {', '.join(sorted(scene_keys | solver_keys))}")
    if solver_changes:
        changes["solver"] = dataclasses.replace(config.solver, **solver_changes)
    return dataclasses.replace(config, **changes)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    return repr(value)


def config_to_toml(config: object) -> str:
    """A complete TOML scene file for ``config`` (unset optional keys appear commented out)."""
    cls = type(config)
    doc = (cls.__doc__ or "").strip().splitlines()[0]
    lines = [f"# torchsph scene file: {doc}", f"# keys and units: help(torchsph.scene.scenes.{cls.__name__})",
             f'scene = "{scene_name(config)}"']
    for f in dataclasses.fields(config):
        if f.name == "solver":
            continue
        value = getattr(config, f.name)
        lines.append(f"# {f.name} =   # unset: derived default" if value is None
                     else f"{f.name} = {_toml_value(value)}")
    lines += ["", "[solver]"]
    for f in dataclasses.fields(config.solver):
        value = getattr(config.solver, f.name)
        lines.append(f"# {f.name} =   # unset: adaptive" if value is None else f"{f.name} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"
