"""Every example runs, shortened to a few steps; the examples that draw a picture write a PNG."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).parents[1] / "examples").glob("*.py"))
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

#: The examples whose result is a curve against a reference: each must draw it (``--plot PATH``).
DRAWN = {"dam_break_2d", "poiseuille_2d", "taylor_green_2d", "inverse_viscosity", "solver_in_the_loop"}


def _draws(path: Path) -> bool:
    return '"--plot"' in path.read_text()


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_example_runs(path, monkeypatch, capsys, tmp_path):
    monkeypatch.chdir(tmp_path)  # whatever an example writes by default lands here
    args = ["--max-steps", "3"]
    if path.stem in ("dam_break_2d",):
        args += ["--resolution", "8", "--out", str(tmp_path / "run.h5")]
    picture = tmp_path / "picture" / f"{path.stem}.png"
    picture.parent.mkdir()
    if _draws(path):
        args += ["--plot", str(picture)]
    monkeypatch.setattr(sys, "argv", [str(path), *args])
    runpy.run_path(str(path), run_name="__main__")
    out = capsys.readouterr().out
    assert out.strip()
    if _draws(path):
        data = picture.read_bytes()
        assert data.startswith(PNG_SIGNATURE) and len(data) > 1000, f"{path.stem}: no PNG at {picture}"
        assert f"plot: {picture}" in out  # the example says where its picture is
        assert [p.name for p in picture.parent.iterdir()] == [picture.name]


def test_there_are_examples():
    assert len(EXAMPLES) >= 4


def test_the_curve_examples_draw_their_curve():
    assert DRAWN <= {p.stem for p in EXAMPLES if _draws(p)}
