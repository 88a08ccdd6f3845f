"""Dataset generation: determinism, resume, blow-ups, loading, Lagrangian frames, sharding, recipes."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from torchsph.datasets import generate as gen
from torchsph.datasets.export import randomised_state
from torchsph.datasets.frames import frame_velocities
from torchsph.datasets.generate import (
    DatasetRecipe,
    failure_path,
    generate_dataset,
    load_recipe,
    recipe_from_dict,
    trajectory_path,
)
from torchsph.cases import CASES, build_scene
from torchsph.datasets.lagrangebench import SPLITS, read_lagrangebench
from torchsph.datasets.bulk import TrajectoryFileWriter
from torchsph.integrate.batch import SceneFailure
from torchsph.integrate.loop import simulate
from torchsph.io.h5frames import partial_path
from torchsph.io.resume import checkpoint_path
from torchsph.trajectory import LoopCheckpoint, SimulationError
from torchsph.trajectory import atomic
from torchsph.loader import TrajectoryDataset

REPO = Path(__file__).resolve().parents[2]

TINY = {
    "scene": "taylor-green",
    "resolution": 8,
    "solver": {"integrator": "symplectic-euler"},
    "dataset": {
        "name": "2D_TGV_64_tiny",
        "dt": 0.01,
        "write_every": 2,
        "t_end": 0.2,  # 11 frames
        "seed": 7,
        "max_extra_seeds": 2,
        "splits": {"train": 1, "valid": 1, "test": 1},
        "initial": {"jitter": 0.1, "relax_iterations": 3},
    },
}


def tiny_recipe(**dataset_changes) -> DatasetRecipe:
    data = json.loads(json.dumps(TINY))
    data["dataset"].update(dataset_changes)
    return recipe_from_dict(data, CASES)


def split_arrays(directory: Path) -> dict[str, list[np.ndarray]]:
    data = read_lagrangebench(directory)
    return {split: [t.position for t in getattr(data, split)] for split in SPLITS}


def assert_same_dataset(a: Path, b: Path) -> None:
    left, right = split_arrays(a), split_arrays(b)
    for split in SPLITS:
        assert len(left[split]) == len(right[split])
        for x, y in zip(left[split], right[split]):
            np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """One uninterrupted single-process run of the tiny recipe."""
    out = tmp_path_factory.mktemp("reference") / "2D_TGV_64_tiny"
    generate_dataset(tiny_recipe(), out, progress=False)
    return out


class _CountingSimulate:
    """Wraps ``simulate_batched``; counts the scenes it runs and can raise for a batch holding chosen seeds."""

    def __init__(self, fail_seed_at: dict[int, BaseException] | None = None) -> None:
        self.calls: list[float] = []
        self.fail = fail_seed_at or {}
        self.real = gen.simulate_batched

    def __call__(self, scenes, *, states, **kwargs):
        """A chosen seed's ``SimulationError`` is its scene's blow-up at the start (the batch goes on
        without it); any other exception stops the whole batch."""
        self.calls.extend(float(state.position[0, 0]) for state in states if state is not None)
        seeds = getattr(self, "current_seeds", ())
        for seed in seeds:
            if seed in self.fail and not isinstance(self.fail[seed], SimulationError):
                raise self.fail[seed]
        failing = {k for k, seed in enumerate(seeds) if isinstance(self.fail.get(seed), SimulationError)}

        def events():
            for k in sorted(failing):
                yield SceneFailure(k, self.fail[seeds[k]])
            for event in self.real(scenes, states=states, **kwargs):
                if event.scene not in failing:
                    yield event

        return events()


@pytest.fixture
def counting(monkeypatch):
    wrapper = _CountingSimulate()
    real_run_batch = gen._run_batch

    def run_batch(recipe, directory, seeds, progress, slot, *rest):
        wrapper.current_seeds = [s for s in seeds if not gen._is_finished(directory, recipe, s)
                                 and not gen.failure_path(directory, s).exists()]
        return real_run_batch(recipe, directory, seeds, progress, slot, *rest)

    monkeypatch.setattr(gen, "simulate_batched", wrapper)
    monkeypatch.setattr(gen, "_run_batch", run_batch)
    return wrapper


# ------------------------------------------------------------------------------------------- determinism


def test_same_seed_gives_identical_arrays_and_a_different_seed_does_not(reference, tmp_path):
    again = tmp_path / "2D_TGV_64_tiny"
    generate_dataset(tiny_recipe(), again, progress=False)
    assert_same_dataset(reference, again)
    other = tmp_path / "other" / "2D_TGV_64_tiny"
    generate_dataset(tiny_recipe(), other, seed=8, progress=False)
    # seed 8 is the reference's valid trajectory, now in train; seed 7 is gone
    np.testing.assert_array_equal(split_arrays(other)["train"][0], split_arrays(reference)["valid"][0])
    assert not np.array_equal(split_arrays(other)["test"][0], split_arrays(reference)["test"][0])


def test_two_workers_equal_one(reference, tmp_path):
    out = tmp_path / "2D_TGV_64_tiny"
    report = generate_dataset(tiny_recipe(), out, workers=2, progress=False)
    assert sorted(report.generated) == [7, 8, 9]
    assert_same_dataset(reference, out)


# ------------------------------------------------------------------------------------------- resume


def test_resume_after_interruption_recomputes_nothing_finished(reference, tmp_path, counting):
    out = tmp_path / "2D_TGV_64_tiny"
    counting.fail = {9: KeyboardInterrupt()}
    with pytest.raises(KeyboardInterrupt):  # one seed a batch: seeds 7 and 8 are committed before 9 starts
        generate_dataset(tiny_recipe(), out, progress=False, batch_size=1)
    done = [trajectory_path(out, s) for s in (7, 8)]
    assert all(p.exists() for p in done) and not trajectory_path(out, 9).exists()
    assert not (out / "metadata.json").exists() and not (out / "train.h5").exists()
    assert not list(out.rglob(".*tmp*")), "an interrupted run must leave no temporary files"
    mtimes = [p.stat().st_mtime_ns for p in done]

    counting.fail = {}
    counting.calls.clear()
    report = generate_dataset(tiny_recipe(), out, progress=False)
    assert len(counting.calls) == 1, "only the unfinished seed may be simulated again"
    assert report.generated == (9,) and sorted(report.skipped) == [7, 8]
    assert [p.stat().st_mtime_ns for p in done] == mtimes
    assert_same_dataset(reference, out)


def test_resume_refuses_a_different_recipe(reference, tmp_path):
    out = tmp_path / "2D_TGV_64_tiny"
    generate_dataset(tiny_recipe(), out, progress=False)
    with pytest.raises(ValueError, match="different recipe"):
        generate_dataset(tiny_recipe(write_every=1, t_end=0.1), out, progress=False)


def test_time_split_resume_equals_an_uninterrupted_run(tmp_path, monkeypatch):
    data = {
        "scene": "reverse-poiseuille", "particle_spacing": 0.125,
        "dataset": {"name": "2D_RPF_128_tiny", "dt": 0.01, "write_every": 2, "t_end": 0.4,
                    "checkpoint_frames": 3, "time_split": {"skip_frames": 2, "train": 7, "valid": 4, "test": 4},
                    "initial": {"jitter": 0.1}},
    }
    recipe = recipe_from_dict(data, CASES)
    whole = tmp_path / "whole" / "2D_RPF_128_tiny"
    generate_dataset(recipe, whole, progress=False)

    resumed = tmp_path / "resumed" / "2D_RPF_128_tiny"
    original = TrajectoryFileWriter.append

    def append(self, frame):
        if self.num_frames == 8:  # checkpoints after frames 3 and 6; frames 6 and 7 are past the last one
            raise KeyboardInterrupt
        original(self, frame)

    monkeypatch.setattr(TrajectoryFileWriter, "append", append)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(recipe, resumed, progress=False)
    monkeypatch.setattr(TrajectoryFileWriter, "append", original)
    run = gen._long_run_path(resumed, 0)
    assert not run.exists() and partial_path(run).exists()
    assert LoopCheckpoint.load(checkpoint_path(run)).frames == 6
    generate_dataset(recipe, resumed, progress=False)
    assert_same_dataset(whole, resumed)
    meta = read_lagrangebench(whole).metadata
    assert (meta.sequence_length_train, meta.sequence_length_test) == (7, 4)
    assert (whole / "force.py").exists()


# ------------------------------------------------------------------------------------------- blow-ups


def test_blow_up_is_left_out_and_recorded(tmp_path, counting):
    out = tmp_path / "2D_TGV_64_tiny"
    counting.fail = {8: SimulationError(3, 0.03, "forced blow-up")}
    report = generate_dataset(tiny_recipe(), out, progress=False)
    assert report.failed_seeds == (8,)
    assert report.split_seeds == {"train": (7,), "valid": (9,), "test": (10,)}
    assert not trajectory_path(out, 8).exists()
    assert json.loads(failure_path(out, 8).read_text())["cause"] == "forced blow-up"
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["failed_seeds"] == [8] and meta["seeds"] == [7, 9, 10]
    # a rerun neither retries the failed seed nor recomputes the others
    counting.calls.clear()
    generate_dataset(tiny_recipe(), out, progress=False)
    assert counting.calls == []


def test_too_many_blow_ups_is_an_error(tmp_path, counting):
    counting.fail = {s: SimulationError(1, 0.01, "forced") for s in range(7, 20)}
    with pytest.raises(RuntimeError, match="max_extra_seeds"):
        generate_dataset(tiny_recipe(), tmp_path / "2D_TGV_64_tiny", progress=False)


# ------------------------------------------------------------------------------------------- output


def test_output_loads_with_trajectory_dataset(reference):
    train = TrajectoryDataset(reference, "train", input_seq_length=3, extra_seq_length=1)
    assert len(train) == 11 - (3 + 1 + 1) + 1
    sample = train[0]
    assert tuple(sample.position.shape) == (64, 5, 2) and sample.position.dtype == torch.float32
    assert torch.equal(sample.particle_type, torch.zeros(64, dtype=sample.particle_type.dtype))
    valid = TrajectoryDataset(reference, "valid", input_seq_length=3, extra_seq_length=2)
    assert len(valid) == 11 // 5
    meta = train.metadata
    assert meta.frame_dt == pytest.approx(0.02) and meta.seeds == (7, 8, 9) and meta.failed_seeds == ()
    assert meta.default_connectivity_radius == pytest.approx(0.18)


def test_finite_differences_of_positions_are_the_velocities(tmp_path):
    """write_every = 1 with symplectic Euler: x_{k+1} - x_k = dt u_{k+1} exactly, so FD / dt = u."""
    recipe = tiny_recipe(write_every=1, t_end=0.1)
    out = tmp_path / "2D_TGV_64_tiny"
    generate_dataset(recipe, out, progress=False)
    stored = torch.from_numpy(read_lagrangebench(out).train[0].position).double()
    velocity = frame_velocities(stored, (1.0, 1.0)) / recipe.dt  # [T-1, N, d] m/s

    scene, export, state = gen._prepare_run(recipe, recipe.seed)
    frames = list(simulate(scene, state=state, t_end=recipe.run_end, frame_interval=recipe.frame_spacing,
                           dt=recipe.dt, progress=False))
    solver_velocity = torch.stack([f.velocity for f in frames[1:]]).double()
    scale = float(solver_velocity.abs().max())
    # float32 positions of magnitude 1 carry 6e-8 m, i.e. 6e-6 m/s at dt = 0.01 s.
    torch.testing.assert_close(velocity, solver_velocity, atol=2e-5 * max(scale, 1.0), rtol=0)
    assert scale > 0.1


def test_recipe_with_shifting_is_refused():
    data = json.loads(json.dumps(TINY))
    data["shifting"] = 6.0
    with pytest.raises(ValueError, match="shifting"):
        recipe_from_dict(data, CASES)
    assert tiny_recipe().scene.shifting == 0.0  # the scene default (6) is forced off


@pytest.mark.parametrize(
    ("changes", "field"),
    [({"write_every": 0}, "dataset.write_every"), ({"dt": -1.0}, "dataset.dt"), ({"t_end": 0.03}, "dataset.t_end"),
     ({"frame_spacing": 0.05}, "dataset.frame_spacing"), ({"splits": {"train": 0, "valid": 1, "test": 1}},
                                                          "dataset.splits.train"),
     ({"initial": {"jitter": -0.1}}, "dataset.initial.jitter"), ({"bogus": 1}, "bogus"),
     ({"vary": {"nope": [0.0, 1.0]}}, "dataset.vary.nope")],
)
def test_bad_recipe_values_name_the_field(changes, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        tiny_recipe(**changes)


def test_trajectories_override_scales_the_splits():
    recipe = load_recipe(REPO / "datasets" / "tgv2d" / "recipe.toml", CASES)
    assert dataclasses.astuple(recipe.with_trajectories(4).splits) == (2, 1, 1)
    assert dataclasses.astuple(recipe.with_trajectories(200).splits) == (100, 50, 50)
    with pytest.raises(ValueError, match="trajectories"):
        recipe.with_trajectories(2)
    rpf = load_recipe(REPO / "datasets" / "rpf2d" / "recipe.toml", CASES)
    with pytest.raises(ValueError, match="time-splits"):
        rpf.with_trajectories(3)


# ------------------------------------------------------------------------------------------- recipes vs §5

# dataset: (dim, particles in file, dx, frame spacing, t_end, train/valid/test trajectories, or the time
# split: spin-up frames, train/valid/test frames over all chains, chains; t_end then ends one chain's run)
SECTION_5 = {
    "tgv2d": (2, 2500, 0.02, 0.04, 5.0, ("splits", 100, 50, 50)),
    "rpf2d": (2, 3200, 0.025, 0.05, 549.85, ("time", 998, 20000, 10000, 10000, 4)),
    "ldc2d": (2, 2708, 0.02, 0.04, 249.88, ("time", 1248, 10000, 5000, 5000, 4)),
    "dam2d": (2, 5740, 0.02, 0.03, 12.0, ("splits", 50, 25, 25)),
    "tgv3d": (3, 8000, 2 * math.pi / 20, 0.5, 30.0, ("splits", 200, 100, 100)),
    "rpf3d": (3, 8000, 0.05, 0.1, 549.7, ("time", 498, 10000, 5000, 5000, 4)),
    "ldc3d": (3, 8160, 1 / 24, 0.09, 499.86, ("time", 555, 10000, 5000, 5000, 4)),
}


@pytest.mark.parametrize("name", sorted(SECTION_5))
def test_recipes_match_the_lagrangebench_cases(name):
    dim, particles, dx, spacing, t_end, split = SECTION_5[name]
    recipe = load_recipe(REPO / "datasets" / name / "recipe.toml", CASES)
    scene = build_scene(recipe.scene)
    export = recipe.case.export(scene)
    assert scene.state.dim == dim
    assert int(export.keep.sum()) == particles
    assert scene.particle_spacing == pytest.approx(dx, rel=1e-12)
    assert recipe.frame_spacing == pytest.approx(spacing, rel=1e-12)
    assert recipe.t_end == pytest.approx(t_end)
    assert all(lo == 0.0 for lo, _ in export.bounds)
    if split[0] == "splits":
        assert dataclasses.astuple(recipe.splits) == split[1:]
    else:
        assert dataclasses.astuple(recipe.time_split) == split[1:]
        assert recipe.time_split.total_frames == recipe.num_frames  # t_end ends a chain's last frame
    assert scene.physics.shifting == 0.0
    assert (REPO / "datasets" / name / "README.md").exists()


@pytest.mark.parametrize("name", ["ldc2d", "ldc3d"])
def test_randomised_cavity_starts_at_the_pinned_mean_pressure(name):
    # The cavity pins its mean fluid pressure at rho U^2 (background_pressure): a seed's jittered start
    # begins there, as the scene's lattice does, not at 0 (its first wall pressures are extrapolated
    # from it).
    recipe = load_recipe(REPO / "datasets" / name / "recipe.toml", CASES)
    scene = build_scene(recipe.scene)
    state = randomised_state(scene, generator=torch.Generator().manual_seed(0), jitter=0.25, relax_iterations=2)
    level = torch.full((int(state.is_fluid.sum()),), scene.physics.background_pressure, dtype=state.pressure.dtype)
    lattice = scene.state.in_id_order()
    assert torch.equal(lattice.pressure[lattice.is_fluid], level)
    assert torch.equal(state.pressure[state.is_fluid], level)


# ------------------------------------------------------------------------------------------- torch.distributed


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _distributed_worker(rank: int, world_size: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world_size))
    torch.set_num_threads(1)
    report = generate_dataset(tiny_recipe(), out, progress=False)
    # every rank simulated only its own shard: seeds 7 + k with k % 2 == rank
    assert all((s - 7) % world_size == rank for s in report.generated), report.generated


def test_two_ranks_with_torch_distributed_equal_one_process(reference, tmp_path):
    out = tmp_path / "2D_TGV_64_tiny"
    torch.multiprocessing.spawn(_distributed_worker, args=(2, _free_port(), str(out)), nprocs=2, join=True)
    assert_same_dataset(reference, out)
    with h5py.File(trajectory_path(out, 8), "r") as f:
        assert f["position"].dtype == np.float32


def test_a_killed_workers_temporaries_are_swept_on_resume(reference, tmp_path, counting):
    # A worker killed while writing seed 9's trajectory or the merged split left temporaries behind;
    # the resumed run removes those of dead processes of this machine and finishes the dataset.
    out = tmp_path / "2D_TGV_64_tiny"
    counting.fail = {9: KeyboardInterrupt()}
    with pytest.raises(KeyboardInterrupt):  # one seed a batch: seeds 7 and 8 are committed before 9 starts
        generate_dataset(tiny_recipe(), out, progress=False, batch_size=1)
    counting.fail = {}
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = atomic._host()
    trajectory = trajectory_path(out, 9)
    stale = [trajectory.with_name(f".{trajectory.name}.tmp-{host}-{dead.pid}"),
             out / f".train.h5.tmp-{host}-{dead.pid}"]
    elsewhere = out / f".test.h5.tmp-{host}_elsewhere-{dead.pid}"
    for path in stale + [elsewhere]:
        path.write_bytes(b"half written")
    generate_dataset(tiny_recipe(), out, progress=False)
    assert not any(p.exists() for p in stale)
    assert elsewhere.exists(), "a temporary of another machine is never judged dead"
    elsewhere.unlink()
    assert_same_dataset(reference, out)
