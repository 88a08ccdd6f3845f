"""``torchsph dataset``: quick datasets (--trajectories/--resolution/--t-end), the recipe checked before
anything is written, and Ctrl-C answered with one line and exit status 130."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from torchsph.cases import CASES
from torchsph.cli import main
from torchsph.datasets import generate as gen
from torchsph.datasets.generate import MIN_WINDOW_FRAMES, generate_dataset, load_recipe, trajectory_path
from torchsph.datasets.lagrangebench import read_lagrangebench

REPO = Path(__file__).resolve().parents[2]

TINY_TOML = """\
scene = "taylor-green"
resolution = 8
{scene_extra}
[solver]
integrator = "symplectic-euler"

[dataset]
name = "2D_TGV_64_tiny"
dt = 0.01
write_every = 2          # frame spacing 0.02 s
t_end = 0.2              # 11 frames
seed = 7
{dataset_extra}
[dataset.splits]
train = 2
valid = 1
test = 1

[dataset.initial]
jitter = 0.1
relax_iterations = 3
{tables}"""


def write_recipe(path: Path, *, scene_extra: str = "", dataset_extra: str = "", tables: str = "") -> Path:
    path.write_text(TINY_TOML.format(scene_extra=scene_extra, dataset_extra=dataset_extra, tables=tables))
    return path


@pytest.fixture
def place(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("TORCHSPH_DEBUG", raising=False)
    write_recipe(tmp_path / "tiny.toml")
    return tmp_path


def error_line(capsys, argv) -> str:
    """The one error line of ``torchsph ARGV`` (exit status 2, no traceback)."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and re.match(r"torchsph( \w+)?: error: ", err) and "Traceback" not in err, err
    return err.strip()


QUICK = ["--trajectories", "3", "--resolution", "10", "--t-end", "0.16"]


# ------------------------------------------------------------------------------ quick datasets


def test_quick_dataset_is_recorded_as_not_the_recipes(place, capsys):
    assert main(["dataset", "tiny.toml", "--out", "2D_TGV_quick", *QUICK]) == 0
    out = capsys.readouterr().out
    assert "not the recipe's dataset: recipe_overrides trajectories = 3, resolution = 10, t_end = 0.16" in out
    overrides = {"trajectories": 3, "resolution": 10, "t_end": 0.16}
    meta = json.loads((place / "2D_TGV_quick" / "metadata.json").read_text())
    record = json.loads((place / "2D_TGV_quick" / "generation.json").read_text())
    assert meta["recipe_overrides"] == overrides and record["recipe_overrides"] == overrides
    assert record["recipe"]["recipe_overrides"] == overrides
    data = read_lagrangebench(place / "2D_TGV_quick")
    assert (len(data.train), len(data.valid), len(data.test)) == (1, 1, 1)  # 2:1:1 scaled to 3
    position = data.train[0].position
    assert position.shape == (9, 100, 2)  # t = 0, 0.02, ..., 0.16 s; 10 x 10 particles
    assert meta["t_end"] == 0.16 and meta["dx"] == pytest.approx(0.1)

    # the same command again finds it finished and writes nothing
    stamp = (place / "2D_TGV_quick" / "metadata.json").stat().st_mtime_ns
    assert main(["dataset", "tiny.toml", "--out", "2D_TGV_quick", *QUICK, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["merge"] == "unchanged" and summary["generated"] == 0 and summary["skipped"] == 3
    assert summary["recipe_overrides"] == overrides and summary["statistics_splits"] == ["train"]
    assert (place / "2D_TGV_quick" / "metadata.json").stat().st_mtime_ns == stamp

    # a resume with other overrides, or none, is refused naming both
    other = error_line(capsys, ["dataset", "tiny.toml", "--out", "2D_TGV_quick", "--trajectories", "3",
                                "--resolution", "12", "--t-end", "0.16", "--quiet"])
    assert "made with overrides trajectories = 3, resolution = 10, t_end = 0.16" in other
    assert "this run has trajectories = 3, resolution = 12, t_end = 0.16" in other
    plain = error_line(capsys, ["dataset", "tiny.toml", "--out", "2D_TGV_quick", "--quiet"])
    assert "this run has none (the recipe's dataset)" in plain


def test_help_states_the_window_minimum(capsys):
    from torchsph import cli

    assert cli._MIN_WINDOW_FRAMES == MIN_WINDOW_FRAMES
    with pytest.raises(SystemExit) as exit_info:
        main(["dataset", "--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert f"needs >= {MIN_WINDOW_FRAMES} frames" in text and "recipe_overrides" in text


def test_the_recipes_own_values_are_no_override(place):
    recipe = load_recipe(place / "tiny.toml", CASES)
    same = recipe.with_overrides(trajectories=4, resolution=8, t_end=0.2, dtype="float32")
    assert same == recipe and same.overrides == () and same.fingerprint() == recipe.fingerprint()
    quick = recipe.with_overrides(t_end=0.3)
    assert quick.overrides == (("t_end", 0.3),) and quick.num_frames == 16
    assert quick.fingerprint() != recipe.fingerprint()
    assert recipe.with_overrides(dtype="float64").overrides == (("dtype", "float64"),)


def test_resolution_of_a_particle_spacing_scene_is_particles_per_metre():
    rpf = load_recipe(REPO / "datasets" / "rpf2d" / "recipe.toml", CASES)
    assert rpf.with_overrides(resolution=40) == rpf  # its dx = 0.025 m
    assert rpf.with_overrides(resolution=20).scene.particle_spacing == 0.05
    dam = load_recipe(REPO / "datasets" / "dam2d" / "recipe.toml", CASES)
    assert dam.with_overrides(resolution=10).scene.particle_spacing == 0.1
    with pytest.raises(ValueError, match=r"resolution 3: reverse-poiseuille\.length must be a whole number \(>= 8\)"):
        rpf.with_overrides(resolution=3)


def test_t_end_of_a_time_split_recipe_scales_its_ranges():
    rpf = load_recipe(REPO / "datasets" / "rpf2d" / "recipe.toml", CASES)
    quick = rpf.with_overrides(t_end=10.0)  # 201 frames at 0.05 s in each chain's run
    split = quick.time_split
    assert quick.num_frames == 201 and split.total_frames == 201 and split.chains == rpf.time_split.chains
    assert min(split.chain_frames(name) for name in ("train", "valid", "test")) >= MIN_WINDOW_FRAMES
    assert split.train > split.valid == split.test and split.skip_frames == int(998 * 201 / 10998)
    least = (3 * MIN_WINDOW_FRAMES - 1) * 0.05
    with pytest.raises(ValueError, match=rf"t_end must be >= {least:.6g} s \(24 frames"):
        rpf.with_overrides(t_end=0.5)
    with pytest.raises(ValueError, match="trajectories applies to recipes with"):
        rpf.with_overrides(trajectories=3)


BAD_FLAGS = [
    (["--trajectories", "2"], "--trajectories must be an integer >= 3, got 2"),
    (["--trajectories", "-1"], "--trajectories must be an integer >= 3"),
    (["--resolution", "0"], "--resolution must be an integer >= 1, got 0"),
    (["--resolution", "3"], "--resolution 3: taylor-green.resolution must be an integer >= 8, got 3"),
    (["--t-end", "0"], "--t-end must be > 0, got 0.0"),
    (["--t-end", "-1"], "--t-end must be > 0"),
    (["--t-end", "nan"], "--t-end must be a finite number"),
    (["--t-end", "inf"], "--t-end must be a finite number"),
    (["--t-end", "0.1"], "--t-end must be >= 0.14 s (8 frames at the recipe's frame spacing 0.02 s"),
    (["--statistics", "valid"], "--statistics must be one of train, all, got 'valid'"),
]


@pytest.mark.parametrize("flags, message", BAD_FLAGS, ids=[" ".join(f) for f, _ in BAD_FLAGS])
def test_bad_quick_flags_are_one_line_before_anything_is_written(place, capsys, flags, message):
    assert message in error_line(capsys, ["dataset", "tiny.toml", "--out", "data", *flags, "--quiet"])
    assert sorted(p.name for p in place.iterdir()) == ["tiny.toml"]


def test_trajectories_on_a_time_split_recipe_names_the_flag(place, capsys):
    line = error_line(capsys, ["dataset", str(REPO / "datasets" / "rpf2d"), "--out", "data", "--trajectories", "3"])
    assert "--trajectories applies to recipes with [dataset.splits]" in line
    assert not (place / "data").exists()


# ------------------------------------------------------------------------------ validated before anything is written

BAD_RECIPES = {
    "bad value": dict(dataset_extra="max_extra_seeds = -1\n", named="dataset.max_extra_seeds"),
    "unknown case": dict(scene_extra='scene = "taylor-grean"\n', named="taylor-grean"),
    "invalid scene": dict(scene_extra="reynolds = -5.0\n", named="reynolds"),
    "vary into an invalid scene": dict(scene_extra="velocity = 1.0\n",
                                       tables="[dataset.vary]\nvelocity = [-1.0, 1.0]\n",
                                       named="dataset.vary.velocity must give a valid scene at both ends"),
    "frames that don't fit": dict(dataset_extra="", tables="", named="dataset.time_split", time_split=True),
    "unknown statistics rule": dict(dataset_extra='statistics = "test"\n', named="dataset.statistics"),
}


@pytest.mark.parametrize("case", sorted(BAD_RECIPES))
def test_a_failing_recipe_writes_nothing(place, capsys, case):
    spec = dict(BAD_RECIPES[case])
    named = spec.pop("named")
    path = place / "bad.toml"
    if spec.pop("time_split", False):
        text = TINY_TOML.format(scene_extra="", dataset_extra="", tables="")
        text = text.replace("[dataset.splits]\ntrain = 2\nvalid = 1\ntest = 1\n",
                            "[dataset.time_split]\ntrain = 5\nvalid = 4\ntest = 4\n")  # 13 frames of 11
        path.write_text(text)
    else:
        if case == "unknown case":
            text = TINY_TOML.format(scene_extra="", dataset_extra="", tables="").replace(
                'scene = "taylor-green"', 'scene = "taylor-grean"')
            path.write_text(text)
        else:
            write_recipe(path, **spec)
    line = error_line(capsys, ["dataset", "bad.toml", "--out", "2D_TGV_bad", "--quiet"])
    assert named in line, line
    assert not (place / "2D_TGV_bad").exists(), "no generation.json, no trajectories/"


def test_a_dtype_or_device_error_writes_nothing(tmp_path):
    recipe = load_recipe(write_recipe(tmp_path / "tiny.toml"), CASES)
    with pytest.raises(ValueError, match=r"solver\.dtype must be float32 or float64, got 'float16'"):
        generate_dataset(recipe, tmp_path / "a", dtype="float16", progress=False)
    assert not (tmp_path / "a").exists()
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"device 'cuda:0' with dtype float32"):
            generate_dataset(recipe, tmp_path / "b", device="cuda:0", progress=False)
        assert not (tmp_path / "b").exists()


def test_a_directory_name_that_needs_force_py_is_refused_up_front(tmp_path):
    recipe = load_recipe(write_recipe(tmp_path / "tiny.toml"), CASES)
    with pytest.raises(ValueError, match="LagrangeBench requires force.py"):
        generate_dataset(recipe, tmp_path / "2D_RPF_64_tiny", progress=False)
    assert not (tmp_path / "2D_RPF_64_tiny").exists()


# ------------------------------------------------------------------------------ Ctrl-C


def test_keyboard_interrupt_is_one_line_exit_130_and_the_rerun_resumes(place, capsys, monkeypatch):
    real = gen.simulate_batched
    calls = []

    def interrupted_third(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(gen, "simulate_batched", interrupted_third)
    assert main(["dataset", "tiny.toml", "--out", "2D_TGV_int", "--quiet", "--batch-size", "1"]) == 130
    err = capsys.readouterr().err
    assert err == "torchsph: interrupted; rerun the same command to resume 2D_TGV_int\n"
    committed = {s: trajectory_path(place / "2D_TGV_int", s).read_bytes() for s in (7, 8)}
    assert not trajectory_path(place / "2D_TGV_int", 9).exists()
    assert sorted(p.name for p in (place / "2D_TGV_int" / "trajectories").iterdir()) == \
        ["seed-000007.h5", "seed-000008.h5"], "no partial or temporary file left"

    monkeypatch.setattr(gen, "simulate_batched", real)
    assert main(["dataset", "tiny.toml", "--out", "2D_TGV_int", "--quiet"]) == 0  # resumed at the automatic size
    assert {s: trajectory_path(place / "2D_TGV_int", s).read_bytes() for s in (7, 8)} == committed
    assert main(["dataset", "tiny.toml", "--out", "2D_TGV_whole", "--quiet"]) == 0
    for split in ("train", "valid", "test"):
        with h5py.File(place / "2D_TGV_int" / f"{split}.h5") as a, h5py.File(place / "2D_TGV_whole" / f"{split}.h5") as b:
            assert sorted(a) == sorted(b)
            for name in a:
                np.testing.assert_array_equal(a[name]["position"][()], b[name]["position"][()])


@pytest.mark.slow  # two spawned workers import torch before the first trajectory commits
def test_sigint_with_workers_stops_soon_and_keeps_what_was_committed(tmp_path):
    """SIGINT to the parent of a 2-worker generation: the running seeds are interrupted (their partial
    files removed), the queued ones never start, exit 130 with one line; the rerun finishes the rest."""
    write_recipe(tmp_path / "tiny.toml")
    argv = [sys.executable, "-m", "torchsph", "dataset", "tiny.toml", "--out", "2D_TGV_sig", "--trajectories", "8",
            "--t-end", "0.6", "--workers", "2", "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    env.pop("TORCHSPH_DEBUG", None)
    trajectories = tmp_path / "2D_TGV_sig" / "trajectories"
    process = subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not list(trajectories.glob("seed-*.h5")):
            time.sleep(0.05)
        committed = {p.name: p.read_bytes() for p in trajectories.glob("seed-*.h5")}
        assert committed, "no trajectory was committed in time"
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 130, err
    assert err == "torchsph: interrupted; rerun the same command to resume 2D_TGV_sig\n"
    left = {p.name: p.read_bytes() for p in trajectories.glob("seed-*.h5")}
    assert {name: left[name] for name in committed} == committed, "a committed trajectory changed"
    assert len(left) < 8, "the queued seeds must not run after the interrupt"
    assert not list(trajectories.glob("*.partial")), "an interrupted seed removes its partial file"
    assert not (tmp_path / "2D_TGV_sig" / "metadata.json").exists()
    rerun = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    assert sorted(p.name for p in trajectories.glob("seed-*.h5")) == [f"seed-{s:06d}.h5" for s in range(7, 15)]
    assert {name: (trajectories / name).read_bytes() for name in committed} == committed


def test_a_second_generation_into_the_same_directory_is_refused(place, capsys):
    """One generation per directory: a second gets "locked by another run (pid ...)" before writing;
    the first, killed, leaves a lock nobody holds."""
    from torchsph.io.lock import lock_path

    out = place / "2D_TGV_busy"
    argv = ["dataset", "tiny.toml", "--out", out.name, "--t-end", "60", "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    env.pop("TORCHSPH_DEBUG", None)
    first = subprocess.Popen([sys.executable, "-m", "torchsph", *argv], cwd=place, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not (lock_path(out).exists() and lock_path(out).read_text().strip()):
            assert first.poll() is None and time.monotonic() < deadline, "the first generation never took the lock"
            time.sleep(0.05)
        # The first generation is frozen while the second is refused: what it writes meanwhile would
        # otherwise show up between the two listings.
        os.kill(first.pid, signal.SIGSTOP)
        before = sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) if out.exists() else []
        line = error_line(capsys, argv)
        assert line == (f"torchsph: error: {out.name} is locked by another run (pid {first.pid}); wait for it to "
                        f"end or write elsewhere")
        after = sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) if out.exists() else []
        assert [p for p in after if not p.endswith(".partial")] == [p for p in before if not p.endswith(".partial")]
        os.kill(first.pid, signal.SIGCONT)
        deadline = time.monotonic() + 60  # the first records its request before it is killed
        while not (out / "generation.json").exists() and first.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        first.kill()
        first.wait(timeout=30)
    # the kernel dropped the dead generation's lock: the next one gets past it (to the overrides check)
    assert "holds a dataset made with overrides t_end = 60.0" in error_line(
        capsys, ["dataset", "tiny.toml", "--out", out.name, "--quiet"])
    assert not lock_path(out).exists()
