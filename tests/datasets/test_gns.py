"""Tests of the gns npz writer/reader and the DeepMind-style metadata."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from torchsph.datasets import (
    GNS_KINEMATIC,
    GNS_WATER,
    DatasetMetadata,
    GNSMetadata,
    gns_metadata,
    gns_particle_type,
    kind_from_gns_type,
    read_gns_metadata,
    read_gns_split,
    write_gns_metadata,
    write_gns_split,
)


def _trajectories(seed: int = 0):
    rng = np.random.default_rng(seed)
    # Ragged on purpose: gns allows different T and N per trajectory.
    return [
        (rng.uniform(0.1, 0.9, size=(12, 5, 2)), np.array([0, 0, 1, 2, 0])),
        (
            torch.rand(9, 3, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)),
            torch.tensor([0, 1, 0]),
        ),
    ]


def _wall_metadata(**override) -> DatasetMetadata:
    fields = dict(
        dim=2, dx=0.02, dt=3e-4, write_every=100, bounds=((0.0, 5.486), (0.0, 2.12)),
        default_connectivity_radius=0.029, periodic_boundary_conditions=(False, False, False),
        num_particles_max=5, vel_mean=(1e-4, -2e-4), vel_std=(1e-3, 2e-3), acc_mean=(0.0, -1e-6),
        acc_std=(1e-4, 1e-4), sequence_length=400,
    )
    fields.update(override)
    return DatasetMetadata(**fields)


def test_npz_layout_is_a_single_gns_data_object_array(tmp_path):
    path = write_gns_split(tmp_path, "train", _trajectories())
    assert path == tmp_path / "train.npz"
    with np.load(path, allow_pickle=True) as data:
        assert data.files == ["gns_data"]
        items = data["gns_data"]
        assert items.dtype == object and items.shape == (2,)
        positions, types = items[0]
        assert positions.dtype == np.float32 and positions.shape == (12, 5, 2)
        assert types.dtype == np.int64
        # DeepMind/gns coding: water 5, every wall or lid kinematic 3.
        assert types.tolist() == [GNS_WATER, GNS_WATER, GNS_KINEMATIC, GNS_KINEMATIC, GNS_WATER]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["train.npz"]  # no temporary left


def test_round_trip(tmp_path):
    trajectories = _trajectories()
    write_gns_split(tmp_path, "valid", trajectories)
    back = read_gns_split(tmp_path, "valid")
    assert len(back) == 2
    for (position, kinds), record in zip(trajectories, back):
        want = position.numpy() if isinstance(position, torch.Tensor) else position
        np.testing.assert_array_equal(record.position, want.astype(np.float32))
        kinds = np.asarray(kinds)
        # Lossy by design: moving walls come back as fixed walls (both kinematic 3).
        np.testing.assert_array_equal(kind_from_gns_type(record.particle_type), np.where(kinds == 2, 1, kinds))
        assert record.material_property is None


def test_material_property_round_trip(tmp_path):
    trajectories = _trajectories()
    materials = [np.linspace(0, 1, 5), np.array([0.5, 0.5, 0.5])]
    write_gns_split(tmp_path, "test", trajectories, material_property=materials)
    back = read_gns_split(tmp_path, "test")
    for material, record in zip(materials, back):
        np.testing.assert_array_equal(record.material_property, material)
    with pytest.raises(ValueError, match="one entry per trajectory"):
        write_gns_split(tmp_path, "test", trajectories, material_property=materials[:1])


def test_reads_the_legacy_layout_with_scalar_particle_type(tmp_path):
    positions = np.random.default_rng(1).uniform(size=(7, 4, 3)).astype(np.float64)
    legacy = np.empty(2, dtype=object)
    legacy[0], legacy[1] = positions, np.int64(6)  # a scalar type means "every particle"
    np.savez_compressed(tmp_path / "train.npz", simulation_0=legacy)
    (record,) = read_gns_split(tmp_path, "train")
    assert record.position.dtype == np.float32 and record.position.shape == (7, 4, 3)
    np.testing.assert_array_equal(record.particle_type, [6, 6, 6, 6])
    with pytest.raises(ValueError, match=r"gns code\(s\) \[6\]"):
        kind_from_gns_type(record.particle_type)  # sand is not one of our kinds


def test_write_rejects_bad_input_and_keeps_the_old_file(tmp_path):
    write_gns_split(tmp_path, "train", _trajectories(0))
    before = (tmp_path / "train.npz").read_bytes()
    good = _trajectories(1)
    with pytest.raises(ValueError, match=r"trajectory 1: particle_type must have shape \[N\]"):
        write_gns_split(tmp_path, "train", [good[0], (good[1][0], torch.tensor([0, 1]))])
    with pytest.raises(ValueError, match=r"ParticleKind code\(s\) \[9\]"):
        write_gns_split(tmp_path, "train", [(good[0][0], np.full(5, 9))])
    with pytest.raises(ValueError, match="non-finite"):
        write_gns_split(tmp_path, "train", [(np.full((3, 2, 2), np.inf), np.zeros(2, dtype=int))])
    with pytest.raises(ValueError, match=r"split must be one of"):
        write_gns_split(tmp_path, "rollout", good)
    assert (tmp_path / "train.npz").read_bytes() == before
    np.testing.assert_array_equal(gns_particle_type(np.array([0, 1, 2])), [5, 3, 3])


def test_metadata_uses_the_frame_interval_as_dt(tmp_path):
    meta = gns_metadata(_wall_metadata())
    assert meta.dt == pytest.approx(0.03, rel=1e-12)  # dt * write_every, DeepMind's frame spacing
    assert meta.sequence_length == 400
    write_gns_metadata(tmp_path, meta)
    written = json.loads((tmp_path / "metadata.json").read_text())
    assert set(written) == {
        "bounds", "sequence_length", "default_connectivity_radius", "dim", "dt",
        "vel_mean", "vel_std", "acc_mean", "acc_std",
    }
    assert read_gns_metadata(tmp_path) == meta


def test_metadata_refuses_periodic_and_incomplete_datasets():
    with pytest.raises(ValueError, match="no periodic boundaries"):
        gns_metadata(_wall_metadata(periodic_boundary_conditions=(True, True, True)))
    with pytest.raises(ValueError, match=r"lacks \['sequence_length'\]"):
        gns_metadata(_wall_metadata(sequence_length=None))


def test_metadata_json_validation():
    base = json.loads(gns_metadata(_wall_metadata()).to_json())
    split = {"train": base, "rollout": dict(base, sequence_length=100)}
    assert GNSMetadata.from_json(json.dumps(split), section="rollout").sequence_length == 100
    with pytest.raises(ValueError, match=r"unknown gns metadata key\(s\) \['periodic'\]; valid keys are"):
        GNSMetadata.from_json(json.dumps(dict(base, periodic=True)))
    missing = {k: v for k, v in base.items() if k != "dt"}
    with pytest.raises(ValueError, match=r"missing gns metadata key\(s\) \['dt'\]"):
        GNSMetadata.from_json(json.dumps(missing))
    with pytest.raises(ValueError, match=r"GNSMetadata.vel_std must be > 0"):
        GNSMetadata.from_json(json.dumps(dict(base, vel_std=[0.0, 1.0])))
    with pytest.raises(ValueError, match=r"GNSMetadata.dim must be an int"):
        GNSMetadata.from_json(json.dumps(dict(base, dim="2")))


def test_split_writer_streams_frames_into_the_same_npz(tmp_path) -> None:
    from torchsph.datasets import GNSSplitWriter
    from torchsph.trajectory import Frame, FrameWriter

    trajectories = _trajectories()
    write_gns_split(tmp_path / "whole", "train", trajectories)
    split = GNSSplitWriter(tmp_path / "streamed", "train")
    for position, kinds in trajectories:
        writer = split.trajectory(kinds)
        assert isinstance(writer, FrameWriter)
        for t, p in enumerate(torch.as_tensor(position)):
            writer.append(Frame(time=0.1 * t, step=t, position=p, velocity=torch.zeros_like(p),
                                pressure=torch.zeros(p.shape[0]), density=torch.ones(p.shape[0])))
        writer.close()
    split.close()
    whole, streamed = read_gns_split(tmp_path / "whole", "train"), read_gns_split(tmp_path / "streamed", "train")
    assert len(whole) == len(streamed) == 2
    for a, b in zip(whole, streamed):
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.particle_type, b.particle_type)
