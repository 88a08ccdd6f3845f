"""Faults a dataset generation survives, injected: ``kill -9`` and Ctrl-C of ``torchsph dataset`` in a
subprocess at seeded points, a trajectory write that fails (inside the HDF5 writer, or a full disk
by ``RLIMIT_FSIZE``), and a merge into ``{train,valid,test}.h5`` that fails.

After each, rerunning the same command gives the uninterrupted generation's files, dataset for
dataset; no trajectory is lost, duplicated or half-written; a failed merge leaves the split files
and ``metadata.json`` as they were.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from torchsph.cases import CASES
from torchsph.cli import main
from torchsph.datasets.generate import generate_dataset, trajectory_path
from torchsph.datasets.lagrangebench import SPLITS, split_path
from torchsph.datasets.metadata import METADATA_FILENAME
from torchsph.io.h5frames import FrameStore, partial_path
from torchsph.trajectory.atomic import WriteError

from fault_injection import assert_same_h5, fail_at, interrupt_when, leftovers, run_limited

#: 64 fluid particles, 3 trajectories (seeds 7, 8, 9) of 11 frames over 50 steps each.
RECIPE = """\
scene = "taylor-green"
resolution = 8

[solver]
integrator = "symplectic-euler"

[dataset]
name = "2D_TGV_64_tiny"
dt = 0.004
write_every = 5
t_end = 0.2
seed = 7
max_extra_seeds = 2

[dataset.splits]
train = 1
valid = 1
test = 1

[dataset.initial]
jitter = 0.1
relax_iterations = 3
"""
SEEDS = (7, 8, 9)
FRAMES = 11
#: attributes of a trajectory file that are wall-clock readings
WALL_TIME_ATTRS = ("wall_time_s",)


@pytest.fixture(scope="module")
def recipe(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("recipe") / "recipe.toml"
    path.write_text(RECIPE)
    return path


@pytest.fixture(scope="module")
def straight(recipe, tmp_path_factory) -> Path:
    """The uninterrupted generation, in this process."""
    out = tmp_path_factory.mktemp("straight") / "2D_TGV_64_tiny"
    generate_dataset(recipe, out, progress=False, cases=CASES)
    return out


@pytest.fixture
def quiet(monkeypatch):
    monkeypatch.delenv("TORCHSPH_DEBUG", raising=False)


def _argv(recipe: Path, out: Path, batch_size: str = "1") -> list[str]:
    """The faulted runs step one trajectory a batch, so that each is committed before the next
    starts (the kill points below are per trajectory); the straight generation batches all three, so
    every comparison with it also checks that the batch size changes no array."""
    return ["dataset", str(recipe), "--out", str(out), "--quiet", "--batch-size", batch_size]


def assert_trajectory_complete(path: Path, straight: Path) -> None:
    """A committed trajectory file: whole, and the straight generation's (wall time aside)."""
    assert_same_h5(path, straight / path.relative_to(path.parents[1]), unequal={key: () for key in WALL_TIME_ATTRS})


def assert_same_dataset(out: Path, straight: Path) -> None:
    """The split files hold one group per trajectory of the recipe, equal to the straight run's; every
    trajectory file is whole and equal; metadata.json and generation.json are equal."""
    for split in SPLITS:
        with h5py.File(split_path(out, split), "r") as f:
            assert list(f.keys()) == ["00000"], split  # one trajectory: none lost, none duplicated
        assert_same_h5(split_path(out, split), split_path(straight, split))
    committed = sorted(p.name for p in (out / "trajectories").iterdir())
    assert committed == sorted(p.name for p in (straight / "trajectories").iterdir())
    for seed in SEEDS:
        assert_trajectory_complete(trajectory_path(out, seed), straight)
    for name in (METADATA_FILENAME, "generation.json"):
        assert json.loads((out / name).read_text()) == json.loads((straight / name).read_text()), name
    assert leftovers(out) == []


def _committed(out: Path) -> list[Path]:
    directory = out / "trajectories"
    return sorted(directory.glob("seed-*.h5")) if directory.exists() else []


# ------------------------------------------------------------------------------------- kill -9 and SIGINT

SIGNALS = [signal.SIGKILL, signal.SIGINT] * 2


def kill_points(seed: int, count: int) -> list[tuple[int, float]]:
    """``count`` distinct points ``(trajectory j, share q)``, in order: q < 1 is "while trajectory j's
    partial file holds about q of its bytes", q = 1 "just after trajectory j was committed"."""
    shares = (0.3, 0.55, 0.8, 1.0)
    events = [(j, q) for j in range(len(SEEDS)) for q in shares]
    return sorted(random.Random(seed).sample(events, count))


@pytest.mark.parametrize("seed", [28])
def test_killed_and_interrupted_at_seeded_points_the_rerun_is_the_straight_generation(recipe, straight, tmp_path,
                                                                                      quiet, seed):
    out = tmp_path / "2D_TGV_64_tiny"
    size = trajectory_path(straight, SEEDS[0]).stat().st_size
    points = kill_points(seed, len(SIGNALS))
    delays = [random.Random(seed + k).uniform(0.0, 0.02) for k in range(len(SIGNALS))]
    for attempt in range(2):
        shutil.rmtree(out, ignore_errors=True)
        exercised: list[tuple[str, int, float, int, int]] = []
        for index, ((j, share), sig) in enumerate(zip(points, SIGNALS)):
            partial = partial_path(trajectory_path(out, SEEDS[j]))
            started = time.time_ns()

            def ready(j=j, share=share, partial=partial, started=started) -> bool:
                done = len(_committed(out))
                if done != j:
                    return done > j
                if share >= 1.0:
                    return False
                try:
                    stat = partial.stat()
                except FileNotFoundError:
                    return False
                # written by this process (a killed one's partial file may still be there)
                return stat.st_mtime_ns > started and stat.st_size >= share * size

            interrupted = interrupt_when(_argv(recipe, out), ready, sig, delay=delays[index])
            if not interrupted.landed or (out / METADATA_FILENAME).exists():  # it finished first
                break
            exercised.append((signal.Signals(sig).name, j, share, len(_committed(out)), interrupted.returncode))
            if sig == signal.SIGINT:
                assert interrupted.returncode == 130, interrupted.stderr
                assert interrupted.stderr.strip().splitlines() == [
                    f"torchsph: interrupted; rerun the same command to resume {out}"], interrupted.stderr
            else:
                assert interrupted.returncode == -signal.SIGKILL
            # what a kill leaves: whole trajectories only, each the straight run's
            for path in _committed(out):
                assert_trajectory_complete(path, straight)
        else:
            break
        points = [(0, min(share, 0.3)) for _, share in points]  # it ended before a kill: earlier points, once
    else:
        pytest.fail(f"a generation ended before its kill point twice; exercised {exercised}")
    assert len(exercised) == len(SIGNALS)
    print("exercised (signal, trajectory, share, committed after the kill, exit status):", exercised)
    assert main(_argv(recipe, out)) == 0
    assert_same_dataset(out, straight)


# ------------------------------------------------------------------------------------- a trajectory write that fails

FAULTS = {
    # the reservation before seed 8's frame 4 (the second frame 4) finds the disk full: HDF5 has
    # written nothing of it
    "no-room": (FrameStore, "reserve", 1, WriteError("could not write frame 4: No space left on device"),
                lambda store, nbytes, what="": what == "frame 4"),
    # h5py's own write raises in seed 8's frame 4 (one write per frame: positions)
    "hdf5-midway": (h5py.Dataset, "__setitem__", FRAMES + 4, OSError(5, "Input/output error"), None),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_failed_trajectory_write_keeps_the_committed_ones(recipe, straight, tmp_path, monkeypatch, quiet, capsys,
                                                            fault):
    out = tmp_path / "2D_TGV_64_tiny"
    target, name, call, error, when = FAULTS[fault]
    fail_at(monkeypatch, target, name, call, error, when)
    with pytest.raises(SystemExit) as stop:
        main(_argv(recipe, out))
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("torchsph: error: could not write frame 4"), err
    assert "the trajectories committed so far are kept" in err[0] and "rerun the same command" in err[0]
    assert _committed(out) == [trajectory_path(out, SEEDS[0])]
    assert_trajectory_complete(trajectory_path(out, SEEDS[0]), straight)
    assert leftovers(out) == []  # seed 8's partial file is gone: a split trajectory restarts from its start
    monkeypatch.undo()
    assert main(_argv(recipe, out)) == 0
    assert_same_dataset(out, straight)


# ------------------------------------------------------------------------------------- a merge that fails


def _snapshot(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("earlier", [True, False], ids=["over-earlier-split-files", "first-merge"])
def test_a_failed_merge_leaves_the_earlier_split_files(recipe, straight, tmp_path, monkeypatch, quiet, earlier):
    # h5py's copy raises while valid.h5 is being built (train.h5's is already built): no split file
    # is replaced, no temporary is left; the rerun finishes the dataset. A finished dataset is not
    # merged again (only its metadata restated), so "earlier" split files are those of a merge whose
    # metadata.json was never written.
    out = tmp_path / "2D_TGV_64_tiny"
    shutil.copytree(straight, out)
    (out / METADATA_FILENAME).unlink()
    if not earlier:  # the trajectories committed, the merge not yet begun
        for path in (split_path(out, split) for split in SPLITS):
            path.unlink()
    before = _snapshot(out)
    copies_per_trajectory = 2  # position, particle_type
    fail_at(monkeypatch, h5py.Group, "copy", copies_per_trajectory, OSError(28, "No space left on device"))
    with pytest.raises(WriteError) as failed:
        generate_dataset(recipe, out, progress=False, cases=CASES)
    message = str(failed.value)
    assert f"could not write {split_path(out, 'valid')}: No space left on device" in message, message
    assert "the split files and metadata are as before" in message
    assert _snapshot(out) == before  # generation.json is rewritten by every run, with the same bytes
    monkeypatch.undo()
    generate_dataset(recipe, out, progress=False, cases=CASES)
    assert_same_dataset(out, straight)


# ------------------------------------------------------------------------------------- a full disk

pytestmark_posix = pytest.mark.skipif(os.name != "posix", reason="needs RLIMIT_FSIZE (POSIX)")


@pytestmark_posix
def test_a_full_disk_during_a_trajectory_is_one_line_and_the_rerun_finishes(recipe, straight, tmp_path, quiet):
    # A generation killed after seed 7 was committed, rerun with files limited to half a trajectory
    # file: seed 8 cannot be written. Before the reservation HDF5 hit the limit itself (a partial file
    # that no longer opens, a segfault at exit).
    out = tmp_path / "2D_TGV_64_tiny"
    shutil.copytree(straight, out)
    for path in [*(split_path(out, split) for split in SPLITS), out / METADATA_FILENAME,
                 trajectory_path(out, SEEDS[1]), trajectory_path(out, SEEDS[2])]:
        path.unlink()
    seed7 = trajectory_path(out, SEEDS[0]).read_bytes()
    done = run_limited(len(seed7) // 2, _argv(recipe, out), tmp_path)
    err = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(err) == 1 and err[0].startswith("torchsph: error: could not write frame "), err
    assert f"{partial_path(trajectory_path(out, SEEDS[1]))}: File too large" in err[0]
    assert "the trajectories committed so far are kept" in err[0]
    assert trajectory_path(out, SEEDS[0]).read_bytes() == seed7 and _committed(out) == [trajectory_path(out, SEEDS[0])]
    assert leftovers(out) == []
    assert main(_argv(recipe, out)) == 0
    assert_same_dataset(out, straight)


@pytestmark_posix
def test_a_full_disk_during_the_merge_leaves_the_earlier_split_files(recipe, straight, tmp_path, quiet):
    # Split files of an earlier merge whose metadata.json was never written: the same command merges
    # again; with files limited to half a split file it fails before replacing any: every file is as
    # it was. (A finished dataset is not merged again.)
    out = tmp_path / "2D_TGV_64_tiny"
    shutil.copytree(straight, out)
    (out / METADATA_FILENAME).unlink()
    before = _snapshot(out)
    done = run_limited(split_path(out, "train").stat().st_size // 2, _argv(recipe, out), tmp_path)
    err = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(err) == 1 and err[0].startswith(f"torchsph: error: could not write {split_path(out, 'train')}: "
                                               f"File too large"), err
    assert "the split files and metadata are as before" in err[0]
    assert _snapshot(out) == before


# ------------------------------------------------------------------------------------- appending to a split file


@pytest.mark.parametrize("fault", ["no-room", "hdf5-midway"])
def test_a_failed_append_to_a_split_file_leaves_it_as_it_was(tmp_path, monkeypatch, fault):
    # LagrangeBenchWriter.append rebuilds <split>.h5 under its partial name: a write failing in the
    # second trajectory leaves the file with the first one, byte for byte, and no partial file.
    from torchsph.datasets.lagrangebench import LagrangeBenchWriter
    from torchsph.datasets.metadata import DatasetMetadata

    metadata = DatasetMetadata(dim=2, dx=0.1, dt=1e-3, write_every=40, bounds=((0.0, 1.0), (0.0, 1.0)),
                               default_connectivity_radius=0.14, periodic_boundary_conditions=(True, True, True))
    writer = LagrangeBenchWriter(tmp_path, metadata)
    generator = np.random.default_rng(28)
    kinds = np.zeros(16, dtype=np.int64)
    writer.append("train", generator.random((5, 16, 2)), kinds)
    before = split_path(tmp_path, "train").read_bytes()
    if fault == "no-room":
        fail_at(monkeypatch, FrameStore, "reserve", 0, WriteError("could not write frame 2: No space left on device"),
                when=lambda store, nbytes, what="": what == "frame 2")
    else:
        fail_at(monkeypatch, h5py.Dataset, "__setitem__", 2, OSError(5, "Input/output error"))
    with pytest.raises(WriteError, match="could not write frame 2"):
        writer.append("train", generator.random((5, 16, 2)), kinds)
    assert split_path(tmp_path, "train").read_bytes() == before
    assert leftovers(tmp_path) == [] and writer.num_trajectories("train") == 1
    monkeypatch.undo()
    assert writer.append("train", generator.random((5, 16, 2)), kinds) == 1
