"""Every code block in the README and in ``docs/`` runs.

``python`` blocks are executed as they stand (they are written short); what the README's blocks
print is checked against what their comments say, recomputed here from the files they wrote (the run
file, the dataset's ``.h5`` files), by brute force or by finite differences. ``toml`` blocks are scene
files: each is loaded and run for a few steps. ``bash`` blocks are executed command by command
through ``torchsph.cli.main``, shortened the way ``tests/test_examples.py`` shortens the examples
(``--max-steps 3`` for ``run``); the set-up lines (``python3 -m venv ...``) are what ``.ci/run``
itself runs, ``benchmarks/`` scripts run in their own right, and ``dataset`` / ``torchrun`` lines
are run by ``tests/datasets/test_generate.py`` on a tiny recipe, so those are only checked to
parse.
"""

from __future__ import annotations

import ast
import math
import re
import shlex
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import torchsph
from torchsph.cli import build_parser, main
from torchsph.io import read_run_file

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


# ------------------------------------------------------------- what the README's python blocks print

def _numbers(line: str) -> list[float]:
    return [float(v) for v in re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", line)]


def _check_tour(lines: list[str], where: str) -> None:
    """The tour block: N and the positions' shape; the run's frames and last time; its front metric;
    the pair count and the time after one step; the gradient of the mean fluid x with respect to nu."""
    assert len(lines) == 5, f"{where}: five printed lines expected, got {lines}"
    scene = torchsph.build_scene(torchsph.default_config("dam-break"))
    n = scene.state.num_particles
    assert lines[0] == f"{n} ({n}, 2)", f"{where}: N and the shape (N, 2), got {lines[0]!r}"

    run = read_run_file("runs/tour.h5")  # the run file the block wrote
    frames, last_time = _numbers(lines[1])
    assert frames == run.num_frames and last_time == pytest.approx(float(run.time[-1]), abs=0)
    assert last_time == pytest.approx(0.005, rel=1e-9)  # the block's t_end
    # The front, recomputed from the run file: the furthest fluid x within 3 dx of the bed, over a.
    cfg = run.config
    a, g = cfg["column_width"], cfg["gravity"]
    x = run.position[-1][run.particle_type == 0]
    front = x[x[:, 1] < 3.0 * a / cfg["resolution"], 0].max() / a
    metrics = ast.literal_eval(lines[2])
    assert metrics["front_final_Z"] == pytest.approx(front, rel=1e-6)
    assert metrics["T_final"] == pytest.approx(last_time * math.sqrt(2 * g / a), rel=1e-9)

    # Brute force: directed pairs i != j closer than the support radius.
    pair_count, time_after = _numbers(lines[3])
    position = scene.state.position
    cutoff = torchsph.build_step(scene).support_radius
    close = torch.cdist(position, position) < cutoff
    assert pair_count == int(close.sum()) - position.shape[0]
    assert time_after == pytest.approx(1e-4, rel=1e-9)

    # The gradient against a central finite difference of the same rollout.
    (gradient,) = _numbers(lines[4])
    step, state = torchsph.build_step(scene), scene.state

    def mean_x(nu: float) -> float:
        model = step.replace(physical_parameters=torchsph.PhysicalParameters(viscosity=torch.tensor(nu, dtype=torch.float64)))
        with torch.no_grad():
            final = torchsph.rollout(model, state, 4, dt=1e-4).state
        return float(final.position[state.is_fluid, 0].mean())

    h = 1e-4
    difference = (mean_x(1e-3 + h) - mean_x(1e-3 - h)) / (2 * h)
    assert gradient == pytest.approx(difference, rel=1e-3)
    assert gradient != 0.0


def _check_dataset(lines: list[str], where: str) -> None:
    """The dataset block: train's trajectories, frames and particles; the windows and a batch's shape.
    Recomputed from the ``.h5`` files the block wrote, and against the sentence above the block."""
    assert len(lines) == 2, f"{where}: two printed lines expected, got {lines}"
    root = Path("data/2D_TGV_64_tour")
    shapes = {}
    for split in ("train", "valid", "test"):
        with h5py.File(root / f"{split}.h5", "r") as f:
            shapes[split] = [f[name]["position"].shape for name in sorted(f)]  # [T, N, d] each
    train = shapes["train"]
    assert _numbers(lines[0]) == [len(train), train[0][0], train[0][1]], lines[0]
    # "shrunk to three 11-frame trajectories of 64 particles": the sentence says what the files hold.
    text = (ROOT / "README.md").read_text()
    claim = re.search(r"shrunk to (\w+) (\d+)-frame trajectories of (\d+) particles", text)
    assert claim, "README: the sentence above the dataset block names its trajectories"
    words = {"one": 1, "two": 2, "three": 3, "four": 4, "five": 5}
    every = [shape for split in shapes.values() for shape in split]
    assert words[claim.group(1)] == len(every)
    assert {(int(claim.group(2)), int(claim.group(3)))} == {shape[:2] for shape in every}
    # LagrangeBench windows: 6 input frames + 1 target, stride 1, within each trajectory.
    windows, *batch_shape = _numbers(lines[1])
    frames_per_window = 6 + 1
    expected = sum(shape[0] - frames_per_window + 1 for shape in train)
    assert windows == expected
    assert batch_shape == [min(2, expected), train[0][1], frames_per_window, train[0][2]]


#: The README's python blocks, each known by a line it holds, and the check of what it prints.
README_CHECKS = {
    'result = torchsph.run("dam-break"': _check_tour,
    "generate_dataset(recipe,": _check_dataset,
}


def _readme_check(code: str):
    found = [check for marker, check in README_CHECKS.items() if marker in code]
    return found[0] if len(found) == 1 else None


def test_every_readme_python_block_has_its_output_checked():
    blocks = [code for code, where in _blocks("python") if where.startswith("README.md:")]
    assert blocks and all(_readme_check(code) is not None for code in blocks)
    for code in blocks:  # each print says in a comment what it shows
        prints = [line for line in code.splitlines() if line.startswith("print(")]
        assert prints and all("  # " in line for line in prints), prints


@pytest.mark.parametrize("code,where", _blocks("python"), ids=lambda v: v if isinstance(v, str) and ".md:" in v else "")
def test_python_block_runs(code, where, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(ROOT))
    capsys.readouterr()
    exec(compile(code, where, "exec"), {"__name__": "__readme__"})
    if where.startswith("README.md:"):
        lines = capsys.readouterr().out.splitlines()
        _readme_check(code)(lines, where)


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
