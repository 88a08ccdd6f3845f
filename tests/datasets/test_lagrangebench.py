"""Tests of the LagrangeBench writer/reader: layout, type codes, wall trimming, atomicity, force.py."""

from __future__ import annotations

import dataclasses
import importlib.util
import itertools
import json
import sys
import types
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from torchsph.datasets import (
    LAGRANGEBENCH_READ_KEYS,
    DatasetMetadata,
    LagrangeBenchWriter,
    frame_statistics,
    innermost_wall_layer,
    kind_from_lagrangebench_type,
    lagrangebench_name,
    lagrangebench_particle_type,
    read_lagrangebench,
    read_metadata,
)
from torchsph.datasets.lagrangebench import force_py_source, write_force_py
from torchsph.eisph.forces import ConstantAcceleration, ReversePoiseuilleAcceleration

DATA = Path(__file__).resolve().parents[1] / "data"
TINY = DATA / "tiny_lagrangebench"


def _load_generator():
    spec = importlib.util.spec_from_file_location("make_tiny_dataset", DATA / "make_tiny_dataset.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


make_tiny = _load_generator()


_STATISTICS = ("vel_mean", "vel_std", "acc_mean", "acc_std")


def _assert_same_metadata(a: DatasetMetadata, b: DatasetMetadata) -> None:
    """Equal metadata; statistics to 1e-12 relative, because float64 summation order (SIMD
    width) may differ between the machine that wrote the fixture and the one testing it."""
    blank = dict.fromkeys(_STATISTICS)
    assert dataclasses.replace(a, **blank) == dataclasses.replace(b, **blank)
    for name in _STATISTICS:
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=0)


def _metadata(**override) -> DatasetMetadata:
    fields = dict(
        dim=2,
        dx=0.1,
        dt=1e-3,
        write_every=40,
        bounds=((0.0, 1.0), (0.0, 1.0)),
        default_connectivity_radius=0.14,
        periodic_boundary_conditions=(True, True, True),
    )
    fields.update(override)
    return DatasetMetadata(**fields)


def _as_stored(position: np.ndarray) -> np.ndarray:
    """What the writer stores for a periodic unit box: float32, with values that rounded up
    to exactly L = 1 mapped to 0 (jax-md's mod does the same)."""
    stored = position.astype(np.float32)
    stored[stored == 1.0] = 0.0
    return stored


def _write_rotating(directory: Path, phases=None, **meta) -> DatasetMetadata:
    writer = LagrangeBenchWriter(directory, _metadata(**meta))
    phases = phases or {"train": (0.0, 0.3), "valid": (0.6,), "test": (0.9,)}
    for split, values in phases.items():
        for phase in values:
            writer.append(split, *make_tiny.rotating_trajectory(phase))
    return writer.finalize()


# ---------------------------------------------------------------- layout


def test_h5_layout_matches_lagrangebench(tmp_path):
    meta = _write_rotating(tmp_path)
    for split, count in (("train", 2), ("valid", 1), ("test", 1)):
        with h5py.File(tmp_path / f"{split}.h5", "r") as f:
            assert list(f.keys()) == [f"{i:05d}" for i in range(count)]
            assert dict(f.attrs) == {}  # LagrangeBench files carry no attributes
            for name in f:
                group = f[name]
                assert set(group.keys()) == {"position", "particle_type"}
                assert dict(group.attrs) == {}
                position, ptype = group["position"], group["particle_type"]
                assert position.dtype == np.float32 and position.shape == (126, 6, 2)
                assert position.compression == "gzip"
                assert ptype.dtype == np.int32 and ptype.shape == (6,)
                assert ptype[()].tolist() == [0, 0, 0, 0, 1, 2]
    written = json.loads((tmp_path / "metadata.json").read_text())
    assert set(LAGRANGEBENCH_READ_KEYS) <= set(written)
    assert written["num_particles_max"] == 6
    assert written["sequence_length_train"] == 126 and written["sequence_length_test"] == 126
    assert written["num_trajs_train"] == 2 and written["num_trajs_test"] == 1
    assert written["sequence_length"] == 125
    assert written["periodic_boundary_conditions"] == [True, True, True]
    assert "per-frame" in written["description"]
    assert read_metadata(tmp_path) == meta


def test_written_positions_are_the_float32_input(tmp_path):
    _write_rotating(tmp_path)
    data = read_lagrangebench(tmp_path)
    for trajectory, phase in zip(data.train + data.valid + data.test, (0.0, 0.3, 0.6, 0.9)):
        position, kinds = make_tiny.rotating_trajectory(phase)
        np.testing.assert_array_equal(trajectory.position, _as_stored(position))
        np.testing.assert_array_equal(kind_from_lagrangebench_type(trajectory.particle_type), kinds)


@pytest.mark.parametrize(("rule", "splits"), [(None, ("train",)), (("train",), ("train",)),
                                             (("train", "valid", "test"), ("train", "valid", "test"))])
def test_metadata_statistics_are_those_of_the_stored_fluid_positions(tmp_path, rule, splits):
    meta = _write_rotating(tmp_path, statistics_splits=rule)
    assert meta.statistics_splits == splits  # the training split unless the metadata says otherwise
    data = read_lagrangebench(tmp_path)
    pooled = [(t.position, t.particle_type) for split in splits for t in getattr(data, split)]
    again = frame_statistics(pooled, periodic_box=(1.0, 1.0))
    assert (meta.vel_mean, meta.vel_std, meta.acc_mean, meta.acc_std) == (
        again.vel_mean, again.vel_std, again.acc_mean, again.acc_std,
    )
    # The fixture drifts by DRIFT * 0.04 s per frame and rotates about a mean-free ring, so
    # vel_mean is the drift; float32 storage of positions ~1 bounds the error at ~1e-7/frame.
    np.testing.assert_allclose(meta.vel_mean, np.array(make_tiny.DRIFT) * 0.04, atol=1e-7)


def test_shipped_fixture_equals_a_fresh_regeneration(tmp_path):
    fresh = make_tiny.write_tiny_dataset(tmp_path)
    shipped = read_lagrangebench(TINY)
    _assert_same_metadata(shipped.metadata, fresh)
    regenerated = read_lagrangebench(tmp_path)
    for split in ("train", "valid", "test"):
        ours, theirs = getattr(shipped, split), getattr(regenerated, split)
        assert len(ours) == len(theirs) == len(make_tiny.SPLIT_PHASES[split])
        for a, b in zip(ours, theirs):
            np.testing.assert_array_equal(a.position, b.position)
            np.testing.assert_array_equal(a.particle_type, b.particle_type)
    total = sum(p.stat().st_size for p in TINY.iterdir())
    assert total < 64_000  # stays a small fixture


# ---------------------------------------------------------------- type codes and walls


def test_particle_type_mapping_and_unknown_codes():
    np.testing.assert_array_equal(lagrangebench_particle_type(torch.tensor([0, 1, 2, 0])), [0, 1, 2, 0])
    assert lagrangebench_particle_type(np.array([0, 2])).dtype == np.int32
    with pytest.raises(ValueError, match=r"ParticleKind code\(s\) \[3\]; allowed codes are \[0, 1, 2\]"):
        lagrangebench_particle_type(np.array([0, 3]))
    with pytest.raises(ValueError, match=r"LagrangeBench code\(s\) \[-1\]"):
        kind_from_lagrangebench_type(np.array([0, -1]))  # padding is not a particle kind
    with pytest.raises(ValueError, match="integer"):
        lagrangebench_particle_type(np.array([0.0, 1.0]))


def _walled_box(n_fluid: int, dim: int, layers: int = 3, jitter: float = 0.0, seed: int = 0):
    """Fluid lattice cells 0..n-1 (centres at (i + 0.5) dx) inside `layers` wall layers."""
    dx = 0.1
    cells = np.array(list(itertools.product(range(-layers, n_fluid + layers), repeat=dim)))
    position = (cells + 0.5) * dx
    inside = ((cells >= 0) & (cells < n_fluid)).all(axis=1)
    kinds = np.where(inside, 0, 1)
    layer = np.where(inside, 0, np.maximum(-cells, cells - n_fluid + 1).max(axis=1))
    rng = np.random.default_rng(seed)
    position[inside] += rng.uniform(-jitter, jitter, size=(int(inside.sum()), dim)) * dx
    return position, kinds, layer, dx


@pytest.mark.parametrize(("dim", "n_fluid"), [(2, 4), (3, 3)])
@pytest.mark.parametrize("jitter", [0.0, 0.25])
def test_innermost_wall_layer_keeps_exactly_the_first_layer(dim, n_fluid, jitter):
    position, kinds, layer, dx = _walled_box(n_fluid, dim, jitter=jitter)
    keep = innermost_wall_layer(torch.from_numpy(position)[None].repeat(2, 1, 1), torch.from_numpy(kinds), dx)
    assert keep.dtype == torch.bool
    np.testing.assert_array_equal(keep.numpy(), layer <= 1)
    # 2D: (4 + 2)^2 - 4^2 = 20 wall particles; 3D: 5^3 - 3^3 = 98, corners included.
    assert int((keep.numpy() & (kinds == 1)).sum()) == (n_fluid + 2) ** dim - n_fluid**dim


def test_innermost_wall_layer_rejects_bad_input():
    position, kinds, _, dx = _walled_box(2, 2)
    with pytest.raises(ValueError, match="spacing"):
        innermost_wall_layer(position, kinds, 0.0)
    with pytest.raises(ValueError, match="tolerance"):
        innermost_wall_layer(position, kinds, dx, tolerance=1.0)
    with pytest.raises(ValueError, match="fluid"):
        innermost_wall_layer(position, np.ones_like(kinds), dx)
    with pytest.raises(ValueError, match=r"ParticleKind code\(s\) \[7\]"):
        innermost_wall_layer(position, np.full_like(kinds, 7), dx)


def test_keep_mask_trims_walls_and_protects_fluid(tmp_path):
    position, kinds, layer, dx = _walled_box(4, 2)
    trajectory = np.repeat(position[None], 5, axis=0)
    meta = _metadata(bounds=((-0.3, 0.7), (-0.3, 0.7)), periodic_boundary_conditions=(False, False, False))
    writer = LagrangeBenchWriter(tmp_path, meta)
    keep = innermost_wall_layer(trajectory, kinds, dx)
    writer.append("train", trajectory, kinds, keep=keep)
    with h5py.File(tmp_path / "train.h5", "r") as f:
        assert f["00000/position"].shape == (5, 16 + 20, 2)
        np.testing.assert_array_equal(f["00000/particle_type"][()], kinds[layer <= 1])
    drop_fluid = keep.clone()
    drop_fluid[int(np.argmax(kinds == 0))] = False
    with pytest.raises(ValueError, match=r"drops 1 fluid particle"):
        writer.append("train", trajectory, kinds, keep=drop_fluid)
    with pytest.raises(ValueError, match="bool mask"):
        writer.append("train", trajectory, kinds, keep=keep.to(torch.int64))


# ---------------------------------------------------------------- validation


def test_append_validates_input(tmp_path):
    writer = LagrangeBenchWriter(tmp_path, _metadata())
    position, kinds = make_tiny.rotating_trajectory(0.0)
    with pytest.raises(ValueError, match=r"split must be one of 'train', 'valid', 'test'"):
        writer.append("training", position, kinds)
    with pytest.raises(ValueError, match=r"d = metadata.dim = 2"):
        writer.append("train", position[..., :1], kinds)
    with pytest.raises(ValueError, match="T >= 3"):
        writer.append("train", position[:2], kinds)
    with pytest.raises(ValueError, match=r"particle_type must have shape \[N\]"):
        writer.append("train", position, kinds[:-1])
    bad = position.copy()
    bad[3, 1, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        writer.append("train", bad, kinds)
    outside = position.copy()
    outside[7, 2, 1] = 1.25
    with pytest.raises(ValueError, match=r"position\[7, 2, 1\] = 1.25 lies outside \[0, 1.0\)"):
        writer.append("train", outside, kinds)
    assert not (tmp_path / "train.h5").exists()  # nothing was written for rejected input


def test_float32_rounding_up_to_the_box_edge_is_wrapped_to_zero(tmp_path):
    position, kinds = make_tiny.rotating_trajectory(0.0)
    position[4, 0, 0] = 1.0 - 1e-12  # a valid float64 position in [0, 1) that rounds to 1.0f
    writer = LagrangeBenchWriter(tmp_path, _metadata())
    writer.append("train", position, kinds)
    with h5py.File(tmp_path / "train.h5", "r") as f:
        assert f["00000/position"][4, 0, 0] == 0.0


def test_every_trajectory_of_a_split_has_the_same_length(tmp_path):
    writer = LagrangeBenchWriter(tmp_path, _metadata())
    position, kinds = make_tiny.rotating_trajectory(0.0)
    writer.append("valid", position, kinds)
    with pytest.raises(ValueError, match=r"same T .* valid has T = 126, got T = 100"):
        writer.append("valid", position[:100], kinds)
    writer.append("train", position[:100], kinds)  # other splits may differ
    assert writer.num_trajectories("valid") == 1 and writer.num_trajectories("train") == 1


def test_finalize_needs_every_split(tmp_path):
    writer = LagrangeBenchWriter(tmp_path, _metadata())
    writer.append("train", *make_tiny.rotating_trajectory(0.0))
    with pytest.raises(ValueError, match=r"empty or missing: \['valid', 'test'\]"):
        writer.finalize()
    assert not (tmp_path / "metadata.json").exists()


# ---------------------------------------------------------------- atomicity and resume


def test_interrupted_append_keeps_finished_trajectories_and_resume_continues(tmp_path, monkeypatch):
    writer = LagrangeBenchWriter(tmp_path, _metadata())
    first, kinds = make_tiny.rotating_trajectory(0.0)
    writer.append("train", first, kinds)
    before = (tmp_path / "train.h5").read_bytes()

    original = h5py.Group.create_dataset

    def crash_on_particle_type(self, name, *args, **kwargs):
        if name == "particle_type":  # position already written to the temporary copy
            raise KeyboardInterrupt("simulated kill mid-append")
        return original(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", crash_on_particle_type)
    with pytest.raises(KeyboardInterrupt):
        writer.append("train", *make_tiny.rotating_trajectory(0.3))
    monkeypatch.setattr(h5py.Group, "create_dataset", original)

    assert (tmp_path / "train.h5").read_bytes() == before  # the finished file is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["train.h5"]  # no temporary left behind

    resumed = LagrangeBenchWriter(tmp_path, _metadata())
    assert resumed.num_trajectories("train") == 1
    second, _ = make_tiny.rotating_trajectory(0.3)
    assert resumed.append("train", second, kinds) == 1
    with h5py.File(tmp_path / "train.h5", "r") as f:
        assert list(f.keys()) == ["00000", "00001"]
        np.testing.assert_array_equal(f["00000/position"][()], _as_stored(first))
        np.testing.assert_array_equal(f["00001/position"][()], _as_stored(second))


# ---------------------------------------------------------------- force.py


def _load_force_module(path: Path, monkeypatch):
    """Import a generated force.py with numpy standing in for jax.numpy (same API subset)."""
    fake_jax = types.ModuleType("jax")
    fake_jax.numpy = np
    monkeypatch.setitem(sys.modules, "jax", fake_jax)
    monkeypatch.setitem(sys.modules, "jax.numpy", np)
    spec = importlib.util.spec_from_file_location("force_module", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_name_inference_matches_lagrangebench():
    assert lagrangebench_name("/data/2D_TGV_2500_10kevery100/") == "tgv2d"
    assert lagrangebench_name("3D_RPF_8000_10kevery100") == "rpf3d"
    assert lagrangebench_name("2D_DB_5740_20kevery100") is None
    assert lagrangebench_name("tiny_lagrangebench") is None


def test_rpf_dataset_requires_and_gets_a_force_py(tmp_path, monkeypatch):
    directory = tmp_path / "2D_RPF_6_1kevery40"
    with pytest.raises(ValueError, match="force.py for dataset 'rpf2d'"):
        _write_rotating(directory)
    assert not (directory / "metadata.json").exists()

    writer = LagrangeBenchWriter(directory, _metadata(), body_force=ReversePoiseuilleAcceleration(dim=2))
    writer.finalize()
    force = _load_force_module(directory / "force.py", monkeypatch)
    np.testing.assert_array_equal(force.force_fn(np.array([0.3, 1.5])), [-1.0, 0.0])
    np.testing.assert_array_equal(force.force_fn(np.array([0.3, 0.5])), [1.0, 0.0])
    np.testing.assert_array_equal(force.force_fn(np.array([0.3, 1.0])), [1.0, 0.0])  # y > 1 is strict


def test_constant_force_py(tmp_path, monkeypatch):
    directory = tmp_path / "2D_DAM_6_1kevery40"
    phases = {"train": (0.0,), "valid": (0.6,), "test": (0.9,)}
    writer = LagrangeBenchWriter(directory, _metadata(), body_force=ConstantAcceleration((0.0, -1.0)))
    for split, values in phases.items():
        for phase in values:
            writer.append(split, *make_tiny.rotating_trajectory(phase))
    writer.finalize()
    force = _load_force_module(directory / "force.py", monkeypatch)
    np.testing.assert_array_equal(force.force_fn(np.array([0.2, 0.7], dtype=np.float32)), [0.0, -1.0])
    with pytest.raises(ValueError, match="body_force has dim 3"):
        LagrangeBenchWriter(tmp_path / "x", _metadata(), body_force=ConstantAcceleration((0.0, 0.0, -1.0)))
    with pytest.raises(ValueError, match="ConstantAcceleration.acceleration must be 2 or 3 finite"):
        force_py_source(ConstantAcceleration((0.0,)))


@pytest.mark.parametrize("force", [ConstantAcceleration((0.0, -9.81)), ConstantAcceleration((0.5, 0.0, -1.0)),
                                   ReversePoiseuilleAcceleration(2, 0.25, 0.5),
                                   ReversePoiseuilleAcceleration(3, 1.0, 1.0)], ids=repr)
def test_force_py_is_the_force_the_step_evaluates(force, tmp_path, monkeypatch):
    """One description: the step's ``force(position)`` and the exported ``force_fn`` agree at every particle."""
    write_force_py(tmp_path, force)
    force_fn = _load_force_module(tmp_path / "force.py", monkeypatch).force_fn
    position = torch.rand(64, force.dim, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) * 2.0
    position[:3, 1] = torch.tensor([0.5, 1.0, 0.25], dtype=torch.float64)  # on the RPF interfaces (strict >)
    exported = np.stack([np.asarray(force_fn(r), dtype=np.float64) for r in position.numpy()])
    np.testing.assert_array_equal(exported, force(position).numpy())


def test_trajectory_writer_streams_the_same_group_as_append(tmp_path):
    from torchsph.trajectory import Frame, FrameWriter

    position, kinds = make_tiny.rotating_trajectory(0.3)
    LagrangeBenchWriter(tmp_path / "whole", _metadata()).append("train", position, kinds)
    writer = LagrangeBenchWriter(tmp_path / "streamed", _metadata()).trajectory("train", kinds)
    assert isinstance(writer, FrameWriter)
    for t, p in enumerate(torch.as_tensor(np.asarray(position))):
        writer.append(Frame(time=0.04 * t, step=t, position=p, velocity=torch.zeros_like(p),
                            pressure=torch.zeros(p.shape[0]), density=torch.ones(p.shape[0])))
    assert not (tmp_path / "streamed" / "train.h5").exists()  # nothing at the target before close
    assert writer.close() == 0
    with h5py.File(tmp_path / "whole" / "train.h5", "r") as a, h5py.File(tmp_path / "streamed" / "train.h5") as b:
        np.testing.assert_array_equal(a["00000/position"][()], b["00000/position"][()])
        np.testing.assert_array_equal(a["00000/particle_type"][()], b["00000/particle_type"][()])
    short = LagrangeBenchWriter(tmp_path / "short", _metadata()).trajectory("train", kinds)
    short.append_position(np.asarray(position)[0])
    with pytest.raises(ValueError, match="T >= 3"):
        short.close()
    assert sorted(p.name for p in (tmp_path / "short").iterdir()) == []
