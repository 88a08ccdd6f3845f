"""Dataset statistics: which splits they pool, recomputed by brute force from the written .h5 files,
and restating the metadata of a finished dataset without touching its arrays."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from torchsph.cases import CASES
from torchsph.datasets import (
    DatasetMetadata,
    LagrangeBenchWriter,
    read_metadata,
    restate_metadata,
    statistics_description,
)
from torchsph.datasets.generate import generate_dataset, recipe_from_dict

REPO = Path(__file__).resolve().parents[2]
TINY_FIXTURE = REPO / "tests" / "data" / "tiny_lagrangebench"
SPLITS = ("train", "valid", "test")

TINY = {
    "scene": "taylor-green",
    "resolution": 8,
    "solver": {"integrator": "symplectic-euler"},
    "dataset": {
        "name": "2D_TGV_64_tiny", "dt": 0.01, "write_every": 2, "t_end": 0.2, "seed": 7,
        "splits": {"train": 1, "valid": 1, "test": 1}, "initial": {"jitter": 0.1, "relax_iterations": 3},
    },
}


def tiny_recipe(**dataset_changes):
    data = json.loads(json.dumps(TINY))
    data["dataset"].update(dataset_changes)
    return recipe_from_dict(data, CASES)


# ------------------------------------------------------------------------------ brute force


def brute_force_statistics(directory: Path, splits, *, pooled: bool = False) -> dict[str, np.ndarray]:
    """LagrangeBench's compute_statistics_h5 in plain numpy over the .h5 files of ``splits``: fluid
    particles only, per-frame differences (minimum image when periodic); mean of the per-trajectory
    means, std from the mean of the per-trajectory mean squared deviations (``pooled``: over all frames
    and particles at once instead, the rule LagrangeBench does *not* follow)."""
    meta = json.loads((directory / "metadata.json").read_text())
    box = None
    if any(meta["periodic_boundary_conditions"]):
        box = np.array([hi - lo for lo, hi in meta["bounds"]])
    velocities, accelerations = [], []
    for split in splits:
        with h5py.File(directory / f"{split}.h5", "r") as f:
            for name in sorted(f):
                fluid = f[name]["particle_type"][()] == 0
                r = f[name]["position"][()][:, fluid].astype(np.float64)
                v = r[1:] - r[:-1]
                if box is not None:
                    v = v - box * np.round(v / box)
                velocities.append(v)
                accelerations.append(v[1:] - v[:-1])
    out = {}
    for key, series in (("vel", velocities), ("acc", accelerations)):
        if pooled:
            every = np.concatenate([s.reshape(-1, s.shape[-1]) for s in series])
            mean, std = every.mean(0), every.std(0)
        else:
            mean = np.mean([s.mean((0, 1)) for s in series], axis=0)
            std = np.sqrt(np.mean([((s - mean) ** 2).mean((0, 1)) for s in series], axis=0))
        out[f"{key}_mean"], out[f"{key}_std"] = mean, np.where(std < 1e-7, 1.0, std)
    return out


def assert_statistics(directory: Path, splits) -> None:
    written = json.loads((directory / "metadata.json").read_text())
    expected = brute_force_statistics(directory, splits)
    assert written["statistics_splits"] == list(splits)
    for key, value in expected.items():
        np.testing.assert_allclose(written[key], value, rtol=1e-10, atol=1e-15, err_msg=key)


def file_hashes(directory: Path) -> dict[str, str]:
    """SHA-256 of every .h5 file under ``directory`` (splits and committed trajectories)."""
    return {str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*.h5"))}


@pytest.fixture(scope="module")
def train_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rule") / "2D_TGV_64_tiny"
    generate_dataset(tiny_recipe(), out, progress=False)
    return out


# ------------------------------------------------------------------------------ the two rules


def test_default_rule_is_the_training_split(train_dataset):
    assert tiny_recipe().statistics == "train"
    assert_statistics(train_dataset, ("train",))
    meta = read_metadata(train_dataset)
    assert meta.description == statistics_description(("train",)) and "train split" in meta.description
    # the test discriminates: the pooled splits give other numbers
    pooled = brute_force_statistics(train_dataset, SPLITS)
    assert not np.allclose(meta.vel_std, pooled["vel_std"], rtol=1e-6, atol=0)


def test_recipe_key_all_pools_the_three_splits_as_lagrangebench(tmp_path, train_dataset):
    out = tmp_path / "2D_TGV_64_tiny"
    report = generate_dataset(tiny_recipe(statistics="all"), out, progress=False)
    assert report.merge == "merged"
    assert_statistics(out, SPLITS)
    assert "train, valid and test splits" in read_metadata(out).description
    # the rule changes no array
    for split in SPLITS:
        with h5py.File(out / f"{split}.h5") as a, h5py.File(train_dataset / f"{split}.h5") as b:
            np.testing.assert_array_equal(a["00000/position"][()], b["00000/position"][()])


def test_trajectories_weigh_the_same_whatever_their_particle_count(tmp_path):
    """LagrangeBench averages per-trajectory means: with N = 3 and N = 12 fluid particles in train, the
    mean of the means differs from the pooled mean, and the writer gives the former."""
    rng = np.random.default_rng(0)
    meta = DatasetMetadata(dim=2, dx=0.1, dt=1e-3, write_every=10, bounds=((0.0, 4.0), (0.0, 4.0)),
                           default_connectivity_radius=0.15, periodic_boundary_conditions=(False, False, False))
    writer = LagrangeBenchWriter(tmp_path, meta)
    for split, counts, drift in (("train", (3, 12), (0.01, 0.05)), ("valid", (5,), (0.1,)), ("test", (5,), (0.2,))):
        for n, u in zip(counts, drift):
            steps = rng.normal(u, 0.01, size=(9, n + 1, 2))
            position = 1.0 + np.concatenate([np.zeros((1, n + 1, 2)), np.cumsum(steps, axis=0)])
            position[:, -1] = 0.5  # one wall particle, left out of the statistics
            writer.append(split, position, np.array([0] * n + [1]))
    written = writer.finalize()
    assert written.statistics_splits == ("train",)
    assert_statistics(tmp_path, ("train",))
    pooled = brute_force_statistics(tmp_path, ("train",), pooled=True)
    assert not np.allclose(written.vel_mean, pooled["vel_mean"], rtol=1e-3)
    restate_metadata(tmp_path, "all")
    assert_statistics(tmp_path, SPLITS)


def test_shipped_tiny_fixture_holds_training_split_statistics():
    assert_statistics(TINY_FIXTURE, ("train",))


def test_unknown_rule_is_named():
    with pytest.raises(ValueError, match=r"dataset\.statistics must be one of 'train', 'all', got 'valid'"):
        tiny_recipe(statistics="valid")
    with pytest.raises(ValueError, match="statistics must be one of"):
        restate_metadata(TINY_FIXTURE, "everything")


# ------------------------------------------------------------------------------ restating a finished dataset


def test_rerun_with_another_rule_restates_metadata_only(tmp_path, train_dataset):
    out = tmp_path / "2D_TGV_64_tiny"
    shutil.copytree(train_dataset, out)
    arrays = file_hashes(out)
    before = (out / "metadata.json").read_text()

    report = generate_dataset(tiny_recipe(), out, statistics="all", progress=False)
    assert report.merge == "restated" and report.generated == () and len(report.skipped) == 3
    assert file_hashes(out) == arrays, "restating must leave every .h5 file byte for byte"
    after = (out / "metadata.json").read_text()
    assert after != before
    assert_statistics(out, SPLITS)
    # everything but the statistics, their rule and its description is kept
    keep = {k: v for k, v in json.loads(before).items()
            if k not in ("vel_mean", "vel_std", "acc_mean", "acc_std", "statistics_splits", "description")}
    assert {k: json.loads(after)[k] for k in keep} == keep

    stamp = (out / "metadata.json").stat().st_mtime_ns
    again = generate_dataset(tiny_recipe(statistics="all"), out, progress=False)
    assert again.merge == "unchanged" and (out / "metadata.json").stat().st_mtime_ns == stamp
    assert file_hashes(out) == arrays


def test_metadata_from_before_the_rule_is_restated_to_the_training_split(tmp_path, train_dataset):
    """A dataset written when the statistics pooled all splits (no statistics_splits key, the old
    description), as the full TGV 2D one: rerunning its command recomputes metadata.json alone."""
    out = tmp_path / "2D_TGV_64_tiny"
    shutil.copytree(train_dataset, out)
    restate_metadata(out, "all")
    old = json.loads((out / "metadata.json").read_text())
    old.pop("statistics_splits")
    old["description"] = old["description"].replace("of the train, valid and test splits (statistics_splits)",
                                                    "of train, valid and test")
    (out / "metadata.json").write_text(json.dumps(old, indent=2) + "\n")
    assert read_metadata(out).statistics_splits is None
    arrays = file_hashes(out)

    report = generate_dataset(tiny_recipe(), out, progress=False)
    assert report.merge == "restated"
    assert file_hashes(out) == arrays
    assert_statistics(out, ("train",))
    assert read_metadata(out).description == statistics_description(("train",))


def test_restate_keeps_a_description_of_ones_own(tmp_path, train_dataset):
    out = tmp_path / "2D_TGV_64_tiny"
    shutil.copytree(train_dataset, out)
    data = json.loads((out / "metadata.json").read_text())
    data["description"] = "my own words"
    (out / "metadata.json").write_text(json.dumps(data))
    assert restate_metadata(out, "all").description == "my own words"


def test_restate_needs_a_finished_dataset(tmp_path):
    with pytest.raises(ValueError, match="holds no metadata.json"):
        restate_metadata(tmp_path)
