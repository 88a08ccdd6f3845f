"""The package's imports follow its data flow: docs/architecture.md's layer order, read from the source.

Every ``import torchsph.x`` / ``from torchsph.x import ...`` (including relative imports and imports
inside functions) in a module of layer L must name a module of layer L or lower; and no two
subpackages import each other in a cycle.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torchsph"
ARCHITECTURE = ROOT / "docs" / "architecture.md"

# Outside the order: the version string, the package's front page (it re-exports everything) and
# the packaged reference data.
UNORDERED = {"_version", "__init__", "__main__", "data"}


def layer_order() -> list[str]:
    """The layers, lowest first, from the ``Layer order:`` line of docs/architecture.md."""
    text = ARCHITECTURE.read_text()
    match = re.search(r"^Layer order(?: \(lowest first\))?:\s*(.+)$", text, flags=re.MULTILINE)
    assert match, "docs/architecture.md must state the order on a line 'Layer order (lowest first): a → b → ...'"
    return [name.strip(" `") for name in re.split(r"→|->", match.group(1))]


def top_unit(module: str) -> str:
    """``torchsph.neighbours.cells`` → ``neighbours``; ``torchsph.api`` → ``api``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def module_name(path: Path, root: Path = ROOT) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__" and len(parts) > 1:
        parts = parts[:-1] if len(parts) > 2 else parts
    return ".".join(parts)


def imported_modules(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """``(line, module)`` of every torchsph import in the file, relative imports resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module_name(path, root).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "torchsph"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] == "torchsph":
                if target == "torchsph":  # from torchsph import x: x is a unit
                    found += [(node.lineno, f"torchsph.{a.name}") for a in node.names]
                else:
                    found.append((node.lineno, target))
    return found


def source_files() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def test_every_unit_has_a_layer():
    layers = set(layer_order())
    units = {top_unit(module_name(p)) for p in source_files()} - UNORDERED
    assert units <= layers, f"not in docs/architecture.md's layer order: {sorted(units - layers)}"


def test_no_import_from_a_higher_layer():
    rank = {name: i for i, name in enumerate(layer_order())}
    wrong = []
    for path in source_files():
        unit = top_unit(module_name(path))
        if unit in UNORDERED:
            continue
        for line, target in imported_modules(path):
            other = top_unit(target)
            if other in UNORDERED:
                if other == "__init__":
                    wrong.append(f"{path.relative_to(ROOT)}:{line} imports the package front page")
                continue
            if other not in rank or unit not in rank:
                continue  # test_every_unit_has_a_layer names it
            if rank[other] > rank[unit]:
                wrong.append(f"{path.relative_to(ROOT)}:{line}: {unit} imports {target} ({other} is higher)")
    assert not wrong, "imports against the data flow:\n" + "\n".join(wrong)


def test_no_circular_imports_between_subpackages():
    graph: dict[str, set[str]] = {}
    for path in source_files():
        unit = top_unit(module_name(path))
        for _, target in imported_modules(path):
            other = top_unit(target)
            if other != unit and other not in UNORDERED and unit not in UNORDERED:
                graph.setdefault(unit, set()).add(other)
    cycles = []

    def visit(node: str, trail: list[str]) -> None:
        for nxt in sorted(graph.get(node, ())):
            if nxt in trail:
                cycles.append(" → ".join(trail[trail.index(nxt):] + [nxt]))
            elif len(trail) < len(graph) + 1:
                visit(nxt, trail + [nxt])

    for start in sorted(graph):
        visit(start, [start])
    assert not cycles, "circular imports between subpackages:\n" + "\n".join(sorted(set(cycles)))


def test_the_checker_sees_a_violation(tmp_path):
    """The import reader resolves absolute, relative and function-level imports (so the test can fail)."""
    pkg = tmp_path / "torchsph" / "neighbours"
    pkg.mkdir(parents=True)
    probe = pkg / "probe.py"
    probe.write_text("from ..api import run\n\ndef f():\n    import torchsph.cli\n    from torchsph import cases\n")
    targets = [t for _, t in imported_modules(probe, root=tmp_path)]
    assert targets == ["torchsph.api", "torchsph.cli", "torchsph.cases"]
