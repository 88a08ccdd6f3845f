"""Batched generation: the dataset's arrays are bitwise the same for every batch size and worker count.

Per-trajectory recipes step a batch of seeds as one batched state; time-split recipes run independent
chains, each one trajectory in every split. Tiny recipes: 64-128 particles, a few dozen steps.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest

from torchsph.cases import CASES
from torchsph.cli import main
from torchsph.datasets import generate as gen
from torchsph.datasets.bulk import TrajectoryFileWriter
from torchsph.datasets.generate import (BATCH_PARTICLES, automatic_batch_size, generate_dataset, recipe_from_dict,
                                        trajectory_path)
from torchsph.datasets.lagrangebench import SPLITS, read_lagrangebench, split_path
from torchsph.io.h5frames import partial_path
from torchsph.io.resume import checkpoint_path
from torchsph.trajectory import LoopCheckpoint

TGV = {
    "scene": "taylor-green", "resolution": 8, "solver": {"integrator": "symplectic-euler"},
    "dataset": {"name": "2D_TGV_64_tiny", "dt": 0.01, "write_every": 2, "t_end": 0.2, "seed": 7,
                "max_extra_seeds": 2, "splits": {"train": 2, "valid": 1, "test": 1},
                "initial": {"jitter": 0.1, "relax_iterations": 3}},
}

#: 3 chains of 2 spin-up + 3 + 3 + 3 frames each (t_end = 10 frame spacings)
RPF = {
    "scene": "reverse-poiseuille", "particle_spacing": 0.125,
    "dataset": {"name": "2D_RPF_128_tiny", "dt": 0.01, "write_every": 2, "t_end": 0.2, "checkpoint_frames": 3,
                "time_split": {"skip_frames": 2, "train": 9, "valid": 9, "test": 9, "chains": 3},
                "initial": {"jitter": 0.1}},
}


def _recipe(data: dict, **dataset_changes):
    data = json.loads(json.dumps(data))
    data["dataset"].update(dataset_changes)
    return recipe_from_dict(data, CASES)


def _split_files(directory: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for split in SPLITS:
        with h5py.File(split_path(directory, split), "r") as f:
            out[split] = {name: f[name]["position"][()] for name in f}
    return out


def _assert_same_arrays(a: Path, b: Path) -> None:
    left, right = _split_files(a), _split_files(b)
    for split in SPLITS:
        assert sorted(left[split]) == sorted(right[split]), split
        for name in left[split]:
            assert left[split][name].dtype == right[split][name].dtype
            np.testing.assert_array_equal(left[split][name], right[split][name])
    assert json.loads((a / "metadata.json").read_text()) == json.loads((b / "metadata.json").read_text())


@pytest.fixture(scope="module")
def tgv_one_by_one(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("b1") / "2D_TGV_64_tiny"
    report = generate_dataset(_recipe(TGV), out, progress=False, batch_size=1)
    assert report.batch_size == 1
    return out


def test_batch_sizes_give_the_same_arrays(tgv_one_by_one, tmp_path):
    out = tmp_path / "2D_TGV_64_tiny"
    report = generate_dataset(_recipe(TGV), out, progress=False, batch_size=3)  # batches [7, 8, 9], [10]
    assert report.batch_size == 3 and sorted(report.generated) == [7, 8, 9, 10]
    _assert_same_arrays(tgv_one_by_one, out)
    automatic = tmp_path / "auto" / "2D_TGV_64_tiny"
    assert generate_dataset(_recipe(TGV), automatic, progress=False).batch_size == 4  # all in one batch
    _assert_same_arrays(tgv_one_by_one, automatic)


@pytest.mark.slow  # two spawned workers import torch
def test_two_workers_with_batches_give_the_same_arrays(tgv_one_by_one, tmp_path):
    out = tmp_path / "2D_TGV_64_tiny"
    report = generate_dataset(_recipe(TGV), out, progress=False, workers=2, batch_size=2)
    assert sorted(report.generated) == [7, 8, 9, 10]
    _assert_same_arrays(tgv_one_by_one, out)


def test_the_recipe_key_sets_the_batch_size_and_changes_no_fingerprint(tmp_path):
    keyed = _recipe(TGV, batch_size=3)
    assert keyed.batch_size == 3 and _recipe(TGV, batch_size="auto").batch_size is None
    assert keyed.fingerprint() == _recipe(TGV).fingerprint()
    assert "batch_size" not in keyed.to_dict()
    for bad in (0, -2, 1.5, True, "four"):
        with pytest.raises(ValueError, match=re.escape('dataset.batch_size must be an integer >= 1 or "auto"')):
            _recipe(TGV, batch_size=bad)
    with pytest.raises(ValueError, match=re.escape('batch_size must be an integer >= 1 or "auto", got 0')):
        generate_dataset(_recipe(TGV), tmp_path / "x", progress=False, batch_size=0)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("value", ["0", "two"])
def test_a_bad_batch_size_flag_is_one_line(tmp_path, capsys, monkeypatch, value):
    monkeypatch.delenv("TORCHSPH_DEBUG", raising=False)
    recipe = tmp_path / "tiny.toml"
    recipe.write_text('scene = "taylor-green"\nresolution = 8\n[dataset]\nname = "x"\ndt = 0.01\nwrite_every = 2\n'
                      't_end = 0.2\n[dataset.splits]\ntrain = 1\nvalid = 1\ntest = 1\n')
    with pytest.raises(SystemExit) as exit_info:
        main(["dataset", str(recipe), "--out", str(tmp_path / "2D_TGV_x"), "--batch-size", value])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err == f'torchsph: error: --batch-size must be an integer >= 1 or "auto", got {value!r}', err
    assert not (tmp_path / "2D_TGV_x").exists()


def test_the_automatic_batch_size():
    assert automatic_batch_size(2500, 200, 2) == round(BATCH_PARTICLES / 2500)
    assert automatic_batch_size(64, 4) == 4  # capped by the runs
    assert automatic_batch_size(64, 7, 2) == 4  # every worker gets a batch
    assert automatic_batch_size(10 * BATCH_PARTICLES, 100) == 1


# ------------------------------------------------------------------------------------------- chains


@pytest.fixture(scope="module")
def chains_together(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("chains") / "2D_RPF_128_tiny"
    assert generate_dataset(_recipe(RPF), out, progress=False).batch_size == 3
    return out


def test_chains_are_trajectories_of_every_split(chains_together):
    data = read_lagrangebench(chains_together)
    meta = data.metadata
    assert meta.chains == 3 and meta.seeds == (0, 1, 2)
    assert "3 independent chain(s)" in meta.trajectory and "first 2 frames are dropped" in meta.trajectory
    for split in SPLITS:
        assert len(getattr(data, split)) == 3
        assert all(t.position.shape[0] == 3 for t in getattr(data, split))
    # group k of each split is chain k's frames [2, 5), [5, 8), [8, 11)
    for k in range(3):
        with h5py.File(gen._long_run_path(chains_together, k), "r") as f:
            run = f["position"][()]
        assert run.shape[0] == 11
        for split, start in zip(SPLITS, (2, 5, 8)):
            np.testing.assert_array_equal(getattr(data, split)[k].position, run[start:start + 3])
    assert not np.array_equal(data.train[0].position, data.train[1].position)  # each chain its own start
    assert (chains_together / "force.py").exists()


def test_chains_one_at_a_time_equal_chains_together(chains_together, tmp_path):
    out = tmp_path / "2D_RPF_128_tiny"
    generate_dataset(_recipe(RPF), out, progress=False, batch_size=1)
    _assert_same_arrays(chains_together, out)


def test_interrupted_chains_resume_bitwise(chains_together, tmp_path, monkeypatch):
    out = tmp_path / "2D_RPF_128_tiny"
    original = TrajectoryFileWriter.append

    def append(self, frame):
        if self.num_frames == 8:  # the first chain to reach frame 8; every chain has a checkpoint at frame 6
            raise KeyboardInterrupt
        original(self, frame)

    monkeypatch.setattr(TrajectoryFileWriter, "append", append)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(_recipe(RPF), out, progress=False)
    monkeypatch.setattr(TrajectoryFileWriter, "append", original)
    for seed in range(3):
        run = gen._long_run_path(out, seed)
        assert not run.exists() and partial_path(run).exists()
        assert LoopCheckpoint.load(checkpoint_path(run)).frames == 6
    generate_dataset(_recipe(RPF), out, progress=False, batch_size=2)  # resumed in other batches
    _assert_same_arrays(chains_together, out)
    assert not list(out.rglob("*.partial")) and not list(out.rglob("*.resume.pt"))


def test_time_split_frames_must_divide_among_the_chains():
    with pytest.raises(ValueError, match="dataset.time_split.valid must be a multiple of dataset.time_split.chains = 3"):
        _recipe(RPF, time_split={"skip_frames": 2, "train": 9, "valid": 10, "test": 9, "chains": 3})
    with pytest.raises(ValueError, match="dataset.time_split.chains must be"):
        _recipe(RPF, time_split={"skip_frames": 2, "train": 9, "valid": 9, "test": 9, "chains": 0})


def test_a_failed_chain_is_replaced_by_the_next_seed(tmp_path, monkeypatch):
    """Chain 1 blows up at its start: seed 3 runs in its place, the other chains are unchanged."""
    real = gen.simulate_batched
    outcome = {}

    def failing_seed_1(scenes, *, states, **kwargs):
        seeds = outcome.setdefault("batches", [])
        seeds.append(len(scenes))
        from torchsph.integrate.batch import SceneFailure
        from torchsph.trajectory import SimulationError

        first = len(seeds) == 1
        if first:  # the forced failure's scene still runs in the real batch: its checkpoints go nowhere
            save = kwargs["on_checkpoint"]
            kwargs["on_checkpoint"] = lambda k, c: None if k == 1 else save(k, c)

        def events():
            if first:
                yield SceneFailure(1, SimulationError(0, 0.0, "forced"))
            for event in real(scenes, states=states, **kwargs):
                if not (first and event.scene == 1):
                    yield event
        return events()

    monkeypatch.setattr(gen, "simulate_batched", failing_seed_1)
    out = tmp_path / "2D_RPF_128_tiny"
    report = generate_dataset(_recipe(RPF, max_extra_seeds=1), out, progress=False)
    assert report.failed_seeds == (1,) and report.split_seeds["train"] == (0, 2, 3)
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["seeds"] == [0, 2, 3] and meta["failed_seeds"] == [1] and meta["chains"] == 3
    assert gen.failure_path(out, 1).exists() and not trajectory_path(out, 1).exists()


def test_a_recipe_that_varies_its_scene_runs_one_trajectory_a_batch():
    varied = _recipe(TGV, vary={"velocity": [0.9, 1.1]})
    assert gen._batch_size_for(varied, runs=10, workers=1) == 1  # its scenes may need different steps
    assert gen._batch_size_for(_recipe(TGV), runs=10, workers=1) == 10
    assert gen._batch_size_for(_recipe(TGV, batch_size=2), runs=10, workers=1) == 2
