"""Every code block in the README and in ``docs/`` runs.

``python`` blocks are executed as they stand (they are written short). ``toml`` blocks are scene
files: each is loaded and run for a few steps. ``bash`` blocks are executed command by command
through ``torchsph.cli.main``, shortened the way ``tests/test_examples.py`` shortens the examples
(``--max-steps 3`` for ``run``); the set-up lines (``python3 -m venv ...``) are what ``.ci/run``
itself runs, ``benchmarks/`` scripts run in their own right, and ``dataset`` / ``torchrun`` lines
are run by ``tests/datasets/test_generate.py`` on a tiny recipe, so those are only checked to
parse.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

import torchsph
from torchsph.cli import build_parser, main

ROOT = Path(__file__).parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _page_blocks(page: Path) -> list[tuple[str, str, str]]:
    """``(language, code, "page:line")`` of every fenced block of a page."""
    text = page.read_text()
    name = page.relative_to(ROOT).as_posix()
    return [(m.group(1), m.group(2), f"{name}:{text[: m.start()].count(chr(10)) + 1}")
            for m in re.finditer(r"^```(\w+)\n(.*?)^```", text, flags=re.S | re.M)]


BLOCKS = [block for page in PAGES for block in _page_blocks(page)]


def _blocks(language: str) -> list[tuple[str, str]]:
    return [(code, where) for lang, code, where in BLOCKS if lang == language]


def _commands(code: str) -> list[list[str]]:
    """The torchsph command lines of a bash block, as argument lists (comments and blanks dropped)."""
    out = []
    for line in code.replace("\\\n", " ").splitlines():
        line = line.split(" #")[0].strip()
        if not line or line.startswith("#"):
            continue
        for command in line.split("&&"):
            words = shlex.split(command)
            if words and words[0].endswith("torchsph"):
                out.append(words[1:])
            elif words[:3] == ["torchrun", "--nproc-per-node", "2"] and "torchsph.cli" in words:
                out.append(words[words.index("torchsph.cli") + 1:])
    return out


def test_readme_has_blocks_of_each_kind():
    in_readme = {lang for lang, _, where in BLOCKS if where.startswith("README.md:")}
    assert {"python", "bash"} <= in_readme
    assert "toml" in {lang for lang, _, _ in BLOCKS}  # the scene-file example, docs/scene-files.md


@pytest.mark.parametrize("code,where", _blocks("python"), ids=lambda v: v if isinstance(v, str) and ".md:" in v else "")
def test_python_block_runs(code, where, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(ROOT))
    exec(compile(code, where, "exec"), {"__name__": "__readme__"})


@pytest.mark.parametrize("code,where", _blocks("toml"), ids=lambda v: v if isinstance(v, str) and ".md:" in v else "")
def test_toml_block_is_a_scene_that_runs(code, where, tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(code)
    result = torchsph.run(path, max_steps=3)
    assert result.summary["steps"] == 3


@pytest.mark.parametrize("code,where", _blocks("bash"), ids=lambda v: v if isinstance(v, str) and ".md:" in v else "")
def test_bash_block_commands_run(code, where, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    for name in ("examples", "datasets"):  # the commands name files relative to the project
        (tmp_path / name).symlink_to(ROOT / name)
    parser = build_parser()
    for args in _commands(code):
        if args[0] == "dataset":
            parser.parse_args(args)  # generation itself: tests/datasets/test_generate.py
            continue
        if args[0] == "run" and "--print-config" not in args:
            args = [*args, "--max-steps", "3"]
        redirect = args.index(">") if ">" in args else None
        if redirect is not None:
            target = tmp_path / args[redirect + 1]
            args = args[:redirect]
        assert main(args) == 0, f"{where}: torchsph {' '.join(args)}"
        if redirect is not None:
            target.write_text(capsys.readouterr().out)
