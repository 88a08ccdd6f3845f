"""Tests of TrajectoryDataset windows, the replay integrator and DataLoader workers."""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from torchsph.datasets import DatasetMetadata, LagrangeBenchWriter, read_lagrangebench, read_metadata, write_gns_split
from torchsph.loader import (
    FileLayout,
    GNSWindow,
    TrajectoryDataset,
    TrajectoryWindow,
    WindowMode,
    gns_window_spans,
    lagrangebench_window_spans,
    rollout_accelerations,
    semi_implicit_euler_frame_step,
    target_acceleration,
    window_accelerations,
)

DATA = Path(__file__).resolve().parents[1] / "data"
TINY = DATA / "tiny_lagrangebench"

#: Replay tolerance [m].  The replay runs in float64 on float32 data, so its own round-off
#: is ~1e-15 per step (~1e-13 after 125 steps); 1e-6 (about 8 float32 ulps at |x| ~ 1) is
#: the project's stated bound and still 1e4 times smaller than one frame's displacement
#: in the fixture (~1e-2 m), so any off-by-one frame or a missing periodic wrap fails it.
REPLAY_ATOL = 1e-6


_STATISTICS = ("vel_mean", "vel_std", "acc_mean", "acc_std")


def _assert_same_metadata(a: DatasetMetadata, b: DatasetMetadata) -> None:
    """Equal metadata; statistics to 1e-12 relative, because float64 summation order (SIMD
    width) may differ between the machine that wrote the fixture and the one testing it."""
    blank = dict.fromkeys(_STATISTICS)
    assert dataclasses.replace(a, **blank) == dataclasses.replace(b, **blank)
    for name in _STATISTICS:
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=0)


def _stored(split: str) -> list[np.ndarray]:
    with h5py.File(TINY / f"{split}.h5", "r") as f:
        return [f[k]["position"][()] for k in f]


# ---------------------------------------------------------------- window rules


def test_window_counts_follow_lagrangebench():
    # datasets.md: T = 126, isl = 6, extra = 3 -> 117 train windows per trajectory.
    train = lagrangebench_window_spans([126, 126], "train", input_seq_length=6, extra_seq_length=3)
    assert len(train) == 2 * 117
    assert {s.stop - s.start for s in train} == {10}
    assert [s.start for s in train if s.trajectory == 1] == list(range(117))
    # valid/test with 20 rollout steps: 126 // 26 = 4 non-overlapping chunks of 26 frames.
    valid = lagrangebench_window_spans([126], "valid", input_seq_length=6, extra_seq_length=20)
    assert [(s.start, s.stop) for s in valid] == [(0, 26), (26, 52), (52, 78), (78, 104)]
    # One chunk only (126 // 106 = 1): LagrangeBench returns the whole trajectory.
    (whole,) = lagrangebench_window_spans([126], "test", input_seq_length=6, extra_seq_length=100)
    assert (whole.start, whole.stop) == (0, 126)
    # The DAM2D valid shape from datasets.md: T = 401 -> 15 chunks.
    assert len(lagrangebench_window_spans([401], "valid", input_seq_length=6, extra_seq_length=20)) == 15
    # gns: T - 6 samples of 6 inputs + 1 target.
    gns = gns_window_spans([126, 30], input_seq_length=6)
    assert len(gns) == 120 + 24 and {s.stop - s.start for s in gns} == {7}


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(sequence_lengths=[126], split="valid", extra_seq_length=0), "rollout steps"),
        (dict(sequence_lengths=[9], split="train", extra_seq_length=3), "fewer than one training window"),
        (dict(sequence_lengths=[20], split="test", extra_seq_length=20), "fewer than one evaluation chunk"),
        (dict(sequence_lengths=[126], split="train", input_seq_length=1), "input_seq_length must be an int >= 2"),
        (dict(sequence_lengths=[126], split="train", extra_seq_length=-1), "extra_seq_length must be an int >= 0"),
        (dict(sequence_lengths=[126], split="rollout"), "split must be one of"),
    ],
)
def test_bad_window_parameters_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        lagrangebench_window_spans(**kwargs)


def test_dataset_windows_are_the_stored_frames_transposed():
    stored = _stored("train")
    data = TrajectoryDataset(TINY, "train", input_seq_length=6, extra_seq_length=3)
    assert data.layout is FileLayout.LAGRANGEBENCH_H5
    assert len(data) == 2 * 117 and data.sequence_lengths == (126, 126)
    assert data.periodic_box == (1.0, 1.0)
    for index in (0, 1, 116, 117, 233, -1):
        sample = data[index]
        assert isinstance(sample, TrajectoryWindow)
        assert sample.position.shape == (6, 10, 2) and sample.position.dtype == torch.float32
        assert sample.particle_type.dtype == torch.int64
        assert sample.particle_type.tolist() == [0, 0, 0, 0, 1, 2]
        window = stored[sample.trajectory][sample.start : sample.start + 10]
        np.testing.assert_array_equal(sample.position.numpy(), window.transpose(1, 0, 2))
    assert (data[117].trajectory, data[117].start) == (1, 0)
    with pytest.raises(IndexError):
        data[234]


def test_valid_chunks_and_gns_mode():
    stored = _stored("valid")[0]
    valid = TrajectoryDataset(TINY, "valid", input_seq_length=6, extra_seq_length=20)
    assert len(valid) == 4
    assert [valid[i].start for i in range(4)] == [0, 26, 52, 78]
    np.testing.assert_array_equal(valid[3].position.numpy(), stored[78:104].transpose(1, 0, 2))

    gns = TrajectoryDataset(TINY, "valid", input_seq_length=6, mode="gns")
    assert len(gns) == 120
    sample = gns[10]
    assert isinstance(sample, GNSWindow)
    assert sample.position.shape == (6, 6, 2) and sample.target.shape == (6, 2)
    np.testing.assert_array_equal(sample.position.numpy(), stored[10:16].transpose(1, 0, 2))
    np.testing.assert_array_equal(sample.target.numpy(), stored[16])
    with pytest.raises(ValueError, match="mode must be one of"):
        TrajectoryDataset(TINY, "valid", mode="deepmind")
    with pytest.raises(ValueError, match="rollout steps"):
        TrajectoryDataset(TINY, "test")  # extra_seq_length defaults to 0, as in LagrangeBench


def test_reads_gns_npz_in_both_modes(tmp_path):
    rng = np.random.default_rng(3)
    trajectories = [
        (rng.uniform(size=(40, 4, 3)), np.array([0, 0, 1, 0])),
        (rng.uniform(size=(30, 2, 3)), np.zeros(2, int)),
    ]
    write_gns_split(tmp_path, "train", trajectories)
    gns = TrajectoryDataset(tmp_path, "train", mode=WindowMode.GNS)
    assert gns.layout is FileLayout.GNS_NPZ and gns.metadata is None and gns.periodic_box is None
    assert len(gns) == 34 + 24
    last = gns[len(gns) - 1]
    assert (last.trajectory, last.start) == (1, 23)
    np.testing.assert_array_equal(last.target.numpy(), trajectories[1][0][29].astype(np.float32))
    assert last.particle_type.tolist() == [5, 5]  # gns coding is returned as stored
    lb = TrajectoryDataset(tmp_path, "train", input_seq_length=6, extra_seq_length=3)
    assert len(lb) == (40 - 10 + 1) + (30 - 10 + 1)


def test_layout_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no train.h5 or train.npz"):
        TrajectoryDataset(tmp_path, "train")
    write_gns_split(tmp_path, "train", [(np.zeros((10, 2, 2)), np.zeros(2, int))])
    (tmp_path / "train.h5").write_bytes((TINY / "train.h5").read_bytes())
    with pytest.raises(ValueError, match="both train.h5 and train.npz"):
        TrajectoryDataset(tmp_path, "train")


def test_unequal_lengths_in_an_h5_split_are_rejected(tmp_path):
    (tmp_path / "metadata.json").write_text((TINY / "metadata.json").read_text())
    with h5py.File(tmp_path / "train.h5", "w") as f:
        for name, num_frames in (("00000", 20), ("00001", 25)):
            f.create_dataset(f"{name}/position", data=np.zeros((num_frames, 2, 2), np.float32))
            f.create_dataset(f"{name}/particle_type", data=np.zeros(2, np.int32))
    with pytest.raises(ValueError, match=r"same T .* got T in \[20, 25\]"):
        TrajectoryDataset(tmp_path, "train")


# ---------------------------------------------------------------- round trip


def test_writer_loader_writer_round_trip(tmp_path):
    """Rebuild every trajectory from the loader's windows, write it again, compare files."""
    original = read_lagrangebench(TINY)
    writer = LagrangeBenchWriter(tmp_path, read_metadata(TINY))
    train = TrajectoryDataset(TINY, "train", input_seq_length=6, extra_seq_length=3)
    for trajectory in range(train.num_trajectories):
        windows = [train[i] for i, s in enumerate(train.spans) if s.trajectory == trajectory]
        # Stride-1 windows: the first window plus the last frame of each later one.
        frames = [windows[0].position] + [w.position[:, -1:] for w in windows[1:]]
        rebuilt = torch.cat(frames, dim=1).transpose(0, 1)  # [T, N, d]
        writer.append("train", rebuilt, windows[0].particle_type)
    for split in ("valid", "test"):
        data = TrajectoryDataset(TINY, split, input_seq_length=6, extra_seq_length=20)
        for trajectory in range(data.num_trajectories):
            writer.append(split, *data.trajectory(trajectory))
    rewritten = writer.finalize()

    _assert_same_metadata(rewritten, original.metadata)
    assert read_metadata(tmp_path) == rewritten  # what was written is what finalize returned
    again = read_lagrangebench(tmp_path)
    for split in ("train", "valid", "test"):
        for a, b in zip(getattr(original, split), getattr(again, split), strict=True):
            np.testing.assert_array_equal(a.position, b.position)
            np.testing.assert_array_equal(a.particle_type, b.particle_type)
            assert a.particle_type.dtype == b.particle_type.dtype == np.int32


# ---------------------------------------------------------------- replay


def test_stored_trajectory_crosses_the_periodic_faces():
    # Guards the replay tests below: without wrap-around they would not test the minimum image.
    raw_jumps = np.abs(np.diff(_stored("test")[0].astype(np.float64), axis=0))
    assert raw_jumps.max() > 0.5


@pytest.mark.parametrize("split", ["train", "valid", "test"])
def test_replaying_finite_difference_accelerations_reproduces_the_trajectory(split):
    data = TrajectoryDataset(TINY, split, input_seq_length=6, extra_seq_length=20 if split != "train" else 0)
    for index in range(data.num_trajectories):
        position, _ = data.trajectory(index)
        window = position.transpose(0, 1).to(torch.float64)  # [N, T, d]
        acceleration = window_accelerations(window, data.periodic_box)  # [N, T-2, d]
        replay = rollout_accelerations(window[:, :2], acceleration, data.periodic_box)
        # All 124 frames after the seed, chained: errors would accumulate if the convention were off.
        torch.testing.assert_close(replay, window[:, 2:], rtol=0.0, atol=REPLAY_ATOL)


def test_replay_over_loader_windows_and_chunks():
    train = TrajectoryDataset(TINY, "train", input_seq_length=6, extra_seq_length=3)
    valid = TrajectoryDataset(TINY, "valid", input_seq_length=6, extra_seq_length=20)
    for sample in [train[0], train[57], train[233]] + [valid[i] for i in range(len(valid))]:
        window = sample.position.to(torch.float64)
        acceleration = window_accelerations(window, train.periodic_box)[:, 4:]  # targets after 6 inputs
        replay = rollout_accelerations(window[:, :6], acceleration, train.periodic_box)
        torch.testing.assert_close(replay, window[:, 6:], rtol=0.0, atol=REPLAY_ATOL)


def test_replay_needs_the_periodic_box():
    # The replay tests above can fail: the physical (minimum-image) accelerations are small,
    # and integrating them without the wrap leaves the box instead of reproducing the data.
    data = TrajectoryDataset(TINY, "test", 6, 20)
    position, _ = data.trajectory(0)
    window = position.transpose(0, 1).to(torch.float64)
    acceleration = window_accelerations(window, data.periodic_box)
    assert acceleration.abs().max() < 0.01  # ~ omega^2 r dt^2; a naive difference jumps by ~1
    assert window_accelerations(window).abs().max() > 0.5
    replay = rollout_accelerations(window[:, :2], acceleration, None)
    assert (replay - window[:, 2:]).abs().max() > 0.5


def test_target_acceleration_uses_lagrangebench_frames():
    sample = TrajectoryDataset(TINY, "train", input_seq_length=6, extra_seq_length=3)[40]
    window = sample.position.to(torch.float64)
    box = (1.0, 1.0)
    for unroll in range(4):
        a = target_acceleration(window, 6, unroll=unroll, periodic_box=box)
        # Frames [isl-2+u, isl-1+u, isl+u]: one step from frame isl-1+u must land on isl+u.
        nxt = semi_implicit_euler_frame_step(window[:, 4 + unroll : 6 + unroll], a, box)
        torch.testing.assert_close(nxt, window[:, 6 + unroll], rtol=0.0, atol=REPLAY_ATOL)
    with pytest.raises(ValueError, match="L >= 11"):
        target_acceleration(window, 6, unroll=4, periodic_box=box)


# ---------------------------------------------------------------- workers


def _batches(dataset, num_workers: int) -> list:
    loader = DataLoader(dataset, batch_size=16, shuffle=False, num_workers=num_workers)
    return list(loader)


def _assert_same_batches(a: list, b: list) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert type(x) is type(y)
        for field_x, field_y in zip(x, y):
            torch.testing.assert_close(field_x, field_y, rtol=0, atol=0)


def test_dataloader_workers_return_the_same_windows():
    dataset = TrajectoryDataset(TINY, "train", input_seq_length=6, extra_seq_length=3)
    assert dataset._file is None  # not opened in __init__
    serial = _batches(dataset, 0)
    assert isinstance(serial[0], TrajectoryWindow)
    assert serial[0].position.shape == (16, 6, 10, 2)
    assert serial[0].trajectory.dtype == torch.int64
    # The parent now holds an open handle; forked workers must reopen their own.
    assert dataset._file is not None
    _assert_same_batches(serial, _batches(dataset, 2))
    assert torch.cat([b.start for b in serial]).tolist() == list(range(117)) * 2
    restored = pickle.loads(pickle.dumps(dataset))  # spawn-style transfer drops the handle
    assert restored._file is None
    torch.testing.assert_close(restored[5].position, dataset[5].position, rtol=0, atol=0)
    dataset.close()


def test_dataloader_workers_gns_npz(tmp_path):
    rng = np.random.default_rng(5)
    write_gns_split(tmp_path, "valid", [(rng.uniform(size=(20, 3, 2)), np.array([0, 1, 0]))])
    dataset = TrajectoryDataset(tmp_path, "valid", mode=WindowMode.GNS)
    _assert_same_batches(_batches(dataset, 0), _batches(dataset, 2))


def test_tiny_metadata_is_lagrangebench_complete():
    written = json.loads((TINY / "metadata.json").read_text())
    assert written["periodic_boundary_conditions"] == [True, True, True]
    assert written["bounds"] == [[0.0, 1.0], [0.0, 1.0]]
    assert written["dt"] * written["write_every"] == pytest.approx(0.04, rel=1e-12)
