"""The cases torchsph knows, one file each, registered in one table (``CASES``).

A case (``torchsph.cases.case.Case``) bundles a scene's typed config, its builder, its validation
metric and plot, and its dataset export. Adding a case is one new file defining its ``CASE`` plus
one line in ``_BUILT_IN`` below.

Example:
    >>> from torchsph.cases import CASES, build_scene
    >>> scene = build_scene(CASES["dam-break"].config(resolution=10))  # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import torch

from torchsph.cases import (
    custom,
    dam_break,
    dam_break_tank,
    hydrostatic,
    lid_driven_cavity,
    lid_driven_cavity_3d,
    poiseuille,
    reverse_poiseuille,
    taylor_green,
    taylor_green_3d,
)
from torchsph.cases.case import Case
from torchsph.scene import files
from torchsph.scene.scene import Scene

__all__ = ["Case", "CASES", "register", "unregister", "case_named", "case_of", "build_scene", "default_config",
           "config_types", "load_scene_file", "config_from_dict"]

_BUILT_IN: tuple[Case, ...] = (
    hydrostatic.CASE,
    dam_break.CASE,
    poiseuille.CASE,
    taylor_green.CASE,
    lid_driven_cavity.CASE,
    reverse_poiseuille.CASE,
    dam_break_tank.CASE,
    taylor_green_3d.CASE,
    lid_driven_cavity_3d.CASE,
    custom.CASE,
)

#: every case by scene name, in the order ``torchsph run --help`` lists them
CASES: dict[str, Case] = {case.name: case for case in _BUILT_IN}


def register(case: Case) -> Case:
    """Add ``case`` to ``CASES`` (a name already there is an error); returns it."""
    if case.name in CASES:
        raise ValueError(f"a case named {case.name!r} is registered already")
    CASES[case.name] = case
    return case


def unregister(name: str) -> None:
    """Take the case ``name`` out of ``CASES`` (the built-in ones stay)."""
    if any(case.name == name for case in _BUILT_IN):
        raise ValueError(f"{name!r} is a built-in case")
    del CASES[name]


def case_named(name: str) -> Case:
    """The case of a scene name."""
    if name not in CASES:
        raise ValueError(f"unknown scene {name!r}; built-in scenes: {', '.join(CASES)}")
    return CASES[name]


def case_of(config: object) -> Case:
    """The case whose config class ``config`` is an instance of."""
    for case in CASES.values():
        if isinstance(config, case.config):
            return case
    raise ValueError(f"not a scene config: {type(config).__name__}")


def config_types() -> Mapping[str, type]:
    """Config classes by scene name (what ``torchsph.scene.files`` reads scene files with)."""
    return {name: case.config for name, case in CASES.items()}


def default_config(name: str) -> object:
    """The default typed config of a scene."""
    return case_named(name).config()


def build_scene(config: object, *, device: torch.device | str | None = None,
                dtype: torch.dtype | None = None) -> Scene:
    """Build the scene a typed config describes, its tensors on ``device`` in ``dtype`` (default: CPU and
    the config's ``solver.dtype``).

    Raises:
        ValueError: values that pass their own checks but overflow or divide by zero together (a
            length of 1e308, a speed of 1e-308) are named with the scene, never an ``ArithmeticError``.
    """
    case = case_of(config)
    try:
        return case.build(config, device=device, dtype=dtype)
    except ArithmeticError as exc:
        raise ValueError(f"{case.name}: the scene's values overflow or divide by zero when it is built "
                         f"({exc}); check the keys far from their defaults (torchsph run {case.name} "
                         "--print-config shows them)") from exc


def load_scene_file(path: str | Path) -> object:
    """Read a TOML scene file into the typed config of its case."""
    return files.load_scene_file(path, config_types())


def config_from_dict(data: dict) -> object:
    """A typed config from a scene-file dict (key ``scene`` names its case)."""
    return files.config_from_dict(data, config_types())
