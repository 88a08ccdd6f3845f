"""Every bad input of the command line answered at the front door: exit status 2, one line, no traceback."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import torchsph
from torchsph.api import recipe_file, scene_file
from torchsph.cli import main

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def place(tmp_path, monkeypatch):
    """A working directory with an empty folder, a non-HDF5 file and a truncated HDF5 file."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("TORCHSPH_DEBUG", raising=False)
    (tmp_path / "empty").mkdir()
    (tmp_path / "junk.h5").write_text("not an HDF5 file\n")
    with h5py.File(tmp_path / "whole.h5", "w") as f:
        f["position"] = np.zeros((1000, 2))
    data = (tmp_path / "whole.h5").read_bytes()
    (tmp_path / "truncated.h5").write_bytes(data[: len(data) // 2])
    return tmp_path


# (argv, a name the one error line must contain)
BAD_INPUTS = [
    (["run", "dam-break", "--t-end", "inf"], "--t-end"),
    (["run", "dam-break", "--t-end", "nan"], "--t-end"),
    (["run", "dam-break", "--t-end", "0"], "--t-end"),
    (["run", "dam-break", "--t-end", "-1"], "--t-end"),
    (["run", "dam-break", "--frames", "0"], "--frames"),
    (["run", "dam-break", "--frames", "-3"], "--frames"),
    (["run", "dam-break", "--max-steps", "-1"], "--max-steps"),
    (["run", "dam-break", "--checkpoint-interval", "-1"], "--checkpoint-interval must be >= 0.0"),
    (["run", "dam-break", "--checkpoint-interval", "inf"], "--checkpoint-interval"),
    (["run", "dam-break", "--resolution", "0"], "--resolution"),
    (["run", "dam-break", "--resolution", "-5"], "--resolution"),
    (["run", "dam-break", "--resolution", "2"], "dam-break.resolution must be an integer >= 4"),  # the case's rule
    (["run", "dam-brake"], "did you mean 'dam-break'?"),
    (["run", "empty"], "empty"),
    (["run", "dam-break", "--out", "empty"], "--out"),
    (["run", "dam-break", "--out", "junk.h5/run.h5"], "--out"),
    (["dataset", "empty", "--out", "data"], "empty"),
    (["dataset", "missing.toml", "--out", "data"], "missing.toml"),
    (["dataset", str(REPO / "datasets" / "tgv2d"), "--out", "junk.h5"], "--out"),
    (["dataset", str(REPO / "datasets" / "tgv2d"), "--out", "data", "--trajectories", "2"], "--trajectories"),
    (["plot", "junk.h5"], "junk.h5"),
    (["plot", "truncated.h5"], "truncated.h5"),
    (["render", "junk.h5"], "junk.h5"),
    (["render", "truncated.h5"], "truncated.h5"),
    (["plot", "empty"], "empty"),
    (["render", "missing.h5"], "missing.h5"),
    (["plot", "whole.h5", "--out", "empty"], "--out"),
    (["render", "whole.h5", "--fps", "0"], "--fps"),
    (["render", "whole.h5", "--fps", "inf"], "--fps"),
    (["render", "whole.h5", "--out", "movie.txt"], "--out"),
    (["dataset", str(REPO / "datasets" / "tgv2d"), "--out", "data", "--workers", "0"], "--workers"),
    (["dataset", str(REPO / "datasets" / "tgv2d"), "--out", "data", "--seed", "-1"], "--seed"),
]


@pytest.mark.parametrize("argv, named", BAD_INPUTS, ids=[" ".join(a) for a, _ in BAD_INPUTS])
def test_a_bad_input_is_one_line_and_exit_status_2(place, capsys, argv, named):
    with pytest.raises(SystemExit) as exit_info:
        main(argv + ["--quiet"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("torchsph: error:"), err
    assert named in lines[0], err
    assert "Traceback" not in err
    # answered before anything was written
    assert sorted(p.name for p in place.iterdir()) == ["empty", "junk.h5", "truncated.h5", "whole.h5"]


def test_a_recipe_directory_is_not_a_scene_file(place, capsys):
    with pytest.raises(SystemExit):
        main(["run", str(REPO / "datasets" / "tgv2d")])
    assert "torchsph dataset" in capsys.readouterr().err


def test_a_directory_with_one_scene_file_runs_that_file(place, capsys):
    (place / "scene").mkdir()
    (place / "scene" / "tgv.toml").write_text('scene = "taylor-green"\nresolution = 9\n')
    assert main(["run", "scene", "--print-config"]) == 0
    assert "resolution = 9" in capsys.readouterr().out
    assert scene_file(place / "scene") == place / "scene" / "tgv.toml"


def test_a_dataset_directory_gives_its_recipe():
    assert recipe_file(REPO / "datasets" / "tgv2d") == REPO / "datasets" / "tgv2d" / "recipe.toml"
    with pytest.raises(FileNotFoundError, match="no such recipe file"):
        recipe_file(REPO / "datasets" / "no-such-dataset")


@pytest.mark.parametrize("how", ["flag", "environment"])
def test_debug_shows_the_traceback(place, monkeypatch, how):
    argv = ["run", "dam-break", "--frames", "0"]
    if how == "flag":
        argv = ["--debug"] + argv
    else:
        monkeypatch.setenv("TORCHSPH_DEBUG", "1")
    with pytest.raises(ValueError, match="--frames must be an integer >= 1, got 0"):
        main(argv)


def test_run_help_says_what_frames_and_out_write(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "N + 1 frames, t = 0 included" in help_text
    assert "runs/<scene file stem or scene name>.h5" in help_text
    assert "[output] path" in help_text


@pytest.mark.parametrize("argument, value, message", [
    ("t_end", math.inf, "t_end must be a finite number, got inf"),
    ("t_end", 0.0, "t_end must be > 0, got 0.0"),
    ("t_end", math.nan, "t_end must be a finite number, got nan"),
    ("frame_interval", math.inf, "frame_interval must be a finite number, got inf"),
    ("frame_interval", -0.1, "frame_interval must be > 0, got -0.1"),
    ("frame_count", 0, "frame_count must be an integer >= 1, got 0"),
    ("frame_count", 2.5, "frame_count must be an integer >= 1, got 2.5"),
    ("max_steps", -1, "max_steps must be an integer >= 0, got -1"),
])
def test_the_api_names_the_bad_argument(argument, value, message):
    with pytest.raises(ValueError, match=f"^{message.replace('.', '[.]').replace('+', '[+]')}$"):
        torchsph.run("dam-break", resolution=4, **{argument: value})


def test_the_api_rejects_a_directory_as_out(tmp_path):
    with pytest.raises(ValueError, match="out must be a run file path, not a directory"):
        torchsph.run("dam-break", resolution=4, out=tmp_path)


def test_an_infinite_end_time_is_answered_at_once(tmp_path):
    """Once it hung in the frame schedule; now the front door answers within seconds."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    env.pop("TORCHSPH_DEBUG", None)
    done = subprocess.run([sys.executable, "-m", "torchsph", "run", "dam-break", "--t-end", "inf", "--quiet"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip() == "torchsph: error: --t-end must be a finite number, got inf"


def test_the_loop_rejects_an_end_or_interval_that_never_closes_the_schedule():
    scene = torchsph.build_scene(torchsph.default_config("dam-break").__class__(resolution=4))
    with pytest.raises(ValueError, match="t_end must be a finite number"):
        next(torchsph.simulate(scene, t_end=math.inf, frame_interval=0.01, progress=False))
    with pytest.raises(ValueError, match="frame_interval must be a finite number > 0"):
        next(torchsph.simulate(scene, frame_interval=math.inf, progress=False))


def test_debug_after_the_subcommand(place):
    with pytest.raises(ValueError, match="--max-steps"):
        main(["run", "dam-break", "--max-steps", "-2", "--debug"])
