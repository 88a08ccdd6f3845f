"""The trajectory layer sits below the integrators, and the integrators do no I/O."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "torchsph"

#: package -> torchsph subpackages it must not import (the layers above it)
FORBIDDEN = {
    "trajectory": ("integrate", "io", "datasets", "loader", "learning", "cases", "api", "cli"),
    "integrate": ("io", "datasets", "loader", "learning", "cases", "api", "cli"),
}


def _imported(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return {name.split(".")[1] for name in names if name.startswith("torchsph.") and name.count(".") >= 1}


@pytest.mark.parametrize("package", list(FORBIDDEN))
def test_no_import_from_a_higher_layer(package: str) -> None:
    files = sorted((PACKAGE / package).rglob("*.py"))
    assert files
    for path in files:
        wrong = _imported(path) & set(FORBIDDEN[package])
        assert not wrong, f"{path.relative_to(PACKAGE.parent)} imports torchsph.{sorted(wrong)}"
