"""Training windows over stored trajectories, exactly as LagrangeBench (or gns) cuts them.

Window rules (LagrangeBench v0.2.0 ``H5Dataset``), with ``isl = input_seq_length``
and ``extra = extra_seq_length``:

* **train**: every window of ``isl + 1 + extra`` consecutive frames, stride 1, so
  ``T - (isl + 1 + extra) + 1`` per trajectory (T = 126, isl = 6, extra = 3 -> 117).
  ``isl`` frames are inputs, the next one gives the target acceleration, and
  ``extra`` more feed pushforward unrolls.
* **valid / test**: ``extra`` is the number of rollout steps (> 0).  Each trajectory
  is cut into ``T // (isl + extra)`` **non-overlapping** chunks of ``isl + extra``
  frames starting at frame 0 (T = 126, isl = 6, extra = 20 -> 4 chunks of 26; the
  last 22 frames are unused).  If only one chunk fits, the *whole* trajectory is
  the sample.

gns mode (``WindowMode.GNS``) follows ``geoelements/gns``: for every split,
``positions[t - isl : t]`` as input and ``positions[t]`` as target, for every
``t >= isl``: ``T - isl`` samples per trajectory.

Samples are particle-major like LagrangeBench's: position ``[N, L, d]``; this is the
one place the project's time-major ``[T, N, d]`` is transposed.

Both file layouts are read: LagrangeBench ``<split>.h5`` (+ ``metadata.json``,
required) and gns ``<split>.npz`` (+ optional DeepMind ``metadata.json``).
Particle types are returned in the file's own coding (LagrangeBench: 0 fluid,
1 wall, 2 moving wall; gns: 5 water, 3 kinematic).

Workers: the HDF5 file is opened lazily on first access *in the process that reads*
and reopened if the process id changes, never in ``__init__`` (an h5py handle
shared across ``fork`` corrupts reads), so the dataset works with
``DataLoader(num_workers > 0)``.  npz splits are small enough to load whole.
"""

from __future__ import annotations

import enum
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import h5py
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from torchsph.checks import fail, one_of, require
from torchsph.datasets.gns import GNSMetadata, GNSTrajectory, gns_split_path, read_gns_metadata, read_gns_split
from torchsph.datasets.lagrangebench import SPLITS, split_path
from torchsph.datasets.metadata import METADATA_FILENAME, DatasetMetadata, read_metadata

__all__ = [
    "WindowMode",
    "FileLayout",
    "WindowSpan",
    "TrajectoryWindow",
    "GNSWindow",
    "TrajectoryDataset",
    "lagrangebench_window_spans",
    "gns_window_spans",
]


class WindowMode(enum.Enum):
    """How trajectories are cut into samples (see module docstring)."""

    LAGRANGEBENCH = "lagrangebench"
    GNS = "gns"


class FileLayout(enum.Enum):
    """On-disk layout of a split."""

    LAGRANGEBENCH_H5 = "h5"
    GNS_NPZ = "npz"


@dataclass(frozen=True)
class WindowSpan:
    """Frames ``[start, stop)`` of trajectory ``trajectory`` form one sample."""

    trajectory: int
    start: int
    stop: int


class TrajectoryWindow(NamedTuple):
    """One LagrangeBench sample.  (A NamedTuple, not a dataclass, so ``default_collate`` batches it.)

    Attributes:
        position: [N, L, d] [m], float32 as stored; batches become [B, N, L, d].
        particle_type: [N] int64, file coding.
        trajectory: Index of the trajectory in the split.
        start: Index of the window's first frame in that trajectory.
    """

    position: Tensor
    particle_type: Tensor
    trajectory: int
    start: int


class GNSWindow(NamedTuple):
    """One gns sample: ``isl`` input frames and the next frame as target.

    Attributes:
        position: Inputs [N, isl, d] [m].
        target: Frame ``start + isl``, [N, d] [m].
        particle_type: [N] int64, file coding.
        trajectory: Index of the trajectory in the split.
        start: Index of the first input frame.
    """

    position: Tensor
    target: Tensor
    particle_type: Tensor
    trajectory: int
    start: int


def _check_lengths(input_seq_length: int, extra_seq_length: int) -> None:
    require(isinstance(input_seq_length, int) and input_seq_length >= 2, "input_seq_length",
            "an int >= 2 (one past velocity)", input_seq_length)
    require(isinstance(extra_seq_length, int) and extra_seq_length >= 0, "extra_seq_length", "an int >= 0",
            extra_seq_length)


def lagrangebench_window_spans(
    sequence_lengths: Sequence[int],
    split: str,
    *,
    input_seq_length: int = 6,
    extra_seq_length: int = 0,
) -> tuple[WindowSpan, ...]:
    """LagrangeBench's samples for trajectories of the given lengths (see module docstring).

    Args:
        sequence_lengths: T of each trajectory.
        split: ``"train"`` (stride-1 windows) or ``"valid"``/``"test"`` (chunks).
        input_seq_length: Input frames, >= 2.
        extra_seq_length: Pushforward unrolls (train) or rollout steps (> 0, valid/test).

    Raises:
        ValueError: On a bad split or length, or a trajectory shorter than one sample
            (LagrangeBench asserts the same).
    """
    one_of("split", split, SPLITS)
    _check_lengths(input_seq_length, extra_seq_length)
    spans: list[WindowSpan] = []
    if split == "train":
        length = input_seq_length + 1 + extra_seq_length
        for trajectory, num_frames in enumerate(sequence_lengths):
            if num_frames < length:
                raise ValueError(
                    f"trajectory {trajectory} has T = {num_frames} frames, fewer than one training window of "
                    f"input_seq_length + 1 + extra_seq_length = {length}"
                )
            spans.extend(WindowSpan(trajectory, s, s + length) for s in range(num_frames - length + 1))
        return tuple(spans)
    if extra_seq_length < 1:
        fail(f"extra_seq_length (rollout steps) for split {split!r}", ">= 1", extra_seq_length)
    length = input_seq_length + extra_seq_length
    for trajectory, num_frames in enumerate(sequence_lengths):
        chunks = num_frames // length
        if chunks == 0:
            raise ValueError(
                f"trajectory {trajectory} has T = {num_frames} frames, fewer than one evaluation chunk of "
                f"input_seq_length + extra_seq_length = {length}"
            )
        if chunks == 1:
            spans.append(WindowSpan(trajectory, 0, num_frames))  # LagrangeBench returns the whole trajectory
        else:
            spans.extend(WindowSpan(trajectory, k * length, (k + 1) * length) for k in range(chunks))
    return tuple(spans)


def gns_window_spans(sequence_lengths: Sequence[int], *, input_seq_length: int = 6) -> tuple[WindowSpan, ...]:
    """gns samples: ``isl`` inputs + 1 target, stride 1, ``T - isl`` per trajectory."""
    _check_lengths(input_seq_length, 0)
    spans: list[WindowSpan] = []
    for trajectory, num_frames in enumerate(sequence_lengths):
        if num_frames <= input_seq_length:
            raise ValueError(
                f"trajectory {trajectory} has T = {num_frames} frames; gns needs more than input_seq_length = "
                f"{input_seq_length}"
            )
        spans.extend(WindowSpan(trajectory, s, s + input_seq_length + 1) for s in range(num_frames - input_seq_length))
    return tuple(spans)


def _detect_layout(directory: Path, split: str) -> FileLayout:
    h5 = split_path(directory, split)
    npz = gns_split_path(directory, split)
    if h5.exists() and npz.exists():
        raise ValueError(f"{directory} holds both {h5.name} and {npz.name}; keep one layout per directory")
    if h5.exists():
        return FileLayout.LAGRANGEBENCH_H5
    if npz.exists():
        return FileLayout.GNS_NPZ
    raise FileNotFoundError(f"no {h5.name} or {npz.name} in {directory}")


class TrajectoryDataset(Dataset):
    """Windows over one split of a LagrangeBench (h5) or gns (npz) dataset.

    Args:
        path: Dataset directory.
        split: ``"train"``, ``"valid"`` or ``"test"``.
        input_seq_length: Input frames (LagrangeBench and gns default 6: 5 past velocities).
        extra_seq_length: LagrangeBench mode: pushforward unrolls for ``train`` (default
            0), rollout steps for ``valid``/``test`` (must be >= 1, LagrangeBench's
            default is 20).  Unused in gns mode.
        mode: :class:`WindowMode` (or its value string).

    Attributes:
        layout: The detected :class:`FileLayout`.
        metadata: :class:`DatasetMetadata` (h5), :class:`GNSMetadata` (npz with a
            ``metadata.json``) or ``None``.
        periodic_box: Box lengths [d] [m] if the dataset is periodic, else ``None``;
            pass it to :mod:`torchsph.loader.kinematics`.
        sequence_lengths: T of each trajectory.
        spans: The :class:`WindowSpan` of every sample, in index order.

    Raises:
        FileNotFoundError: If the split file (or an h5 dataset's metadata.json) is missing.
        ValueError: On bad lengths, unequal T within an h5 split, or a trajectory too
            short for one sample.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        split: str,
        input_seq_length: int = 6,
        extra_seq_length: int = 0,
        *,
        mode: WindowMode | str = WindowMode.LAGRANGEBENCH,
    ) -> None:
        one_of("split", split, SPLITS)
        self.mode = one_of("mode", mode, WindowMode)
        self.directory = Path(path)
        self.split = split
        self.input_seq_length = input_seq_length
        self.extra_seq_length = extra_seq_length
        self.layout = _detect_layout(self.directory, split)

        self.metadata: DatasetMetadata | GNSMetadata | None
        self._trajectories: tuple[GNSTrajectory, ...] | None = None
        self._keys: tuple[str, ...] = ()
        if self.layout is FileLayout.LAGRANGEBENCH_H5:
            self.metadata = read_metadata(self.directory)
            self.periodic_box = self.metadata.periodic_box
            self._keys, self.sequence_lengths = self._scan_h5()
        else:
            has_metadata = (self.directory / METADATA_FILENAME).exists()
            self.metadata = read_gns_metadata(self.directory) if has_metadata else None
            self.periodic_box = None  # gns has no periodic boundaries
            self._trajectories = read_gns_split(self.directory, split)
            self.sequence_lengths = tuple(int(t.position.shape[0]) for t in self._trajectories)

        if self.mode is WindowMode.LAGRANGEBENCH:
            self.spans = lagrangebench_window_spans(
                self.sequence_lengths,
                split,
                input_seq_length=input_seq_length,
                extra_seq_length=extra_seq_length,
            )
        else:
            self.spans = gns_window_spans(self.sequence_lengths, input_seq_length=input_seq_length)

        # Opened lazily per process; see the module docstring.
        self._file: h5py.File | None = None
        self._file_pid: int | None = None

    # ------------------------------------------------------------ file access

    def _scan_h5(self) -> tuple[tuple[str, ...], tuple[int, ...]]:
        path = split_path(self.directory, self.split)
        with h5py.File(path, "r") as f:
            keys = tuple(f.keys())  # h5py lists names sorted, as LagrangeBench relies on
            lengths = tuple(int(f[k]["position"].shape[0]) for k in keys)
        if not keys:
            raise ValueError(f"{path} holds no trajectories")
        if len(set(lengths)) != 1:
            raise ValueError(
                f"{path}: every trajectory of a split must have the same T (LagrangeBench reads T from "
                f"{keys[0]} only), got T in {sorted(set(lengths))}"
            )
        return keys, lengths

    def _h5(self) -> h5py.File:
        pid = os.getpid()
        if self._file is None or self._file_pid != pid:
            # A handle inherited through fork must not be used; open our own.
            self._file = h5py.File(split_path(self.directory, self.split), "r")
            self._file_pid = pid
        return self._file

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_file"] = None  # h5py handles do not pickle (spawn workers)
        state["_file_pid"] = None
        return state

    def close(self) -> None:
        """Close this process's HDF5 handle (it reopens on the next access)."""
        if self._file is not None and self._file_pid == os.getpid():
            self._file.close()
        self._file = None
        self._file_pid = None

    def _frames(self, trajectory: int, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """Frames ``[start, stop)`` [t, N, d] and the particle types [N] of one trajectory."""
        if self._trajectories is not None:
            record = self._trajectories[trajectory]
            return record.position[start:stop], record.particle_type
        group = self._h5()[self._keys[trajectory]]
        return group["position"][start:stop], group["particle_type"][()]

    # ------------------------------------------------------------ Dataset API

    @property
    def num_trajectories(self) -> int:
        return len(self.sequence_lengths)

    def __len__(self) -> int:
        return len(self.spans)

    def __getitem__(self, index: int) -> TrajectoryWindow | GNSWindow:
        if not -len(self.spans) <= index < len(self.spans):
            raise IndexError(f"window index {index} out of range for {len(self.spans)} windows")
        span = self.spans[index]
        frames, particle_type = self._frames(span.trajectory, span.start, span.stop)
        position = torch.from_numpy(np.ascontiguousarray(np.asarray(frames).transpose(1, 0, 2)))
        types = torch.from_numpy(np.asarray(particle_type).astype(np.int64))
        if self.mode is WindowMode.GNS:
            return GNSWindow(
                position=position[:, :-1].contiguous(),
                target=position[:, -1].contiguous(),
                particle_type=types,
                trajectory=span.trajectory,
                start=span.start,
            )
        return TrajectoryWindow(position=position, particle_type=types, trajectory=span.trajectory, start=span.start)

    def trajectory(self, index: int) -> tuple[Tensor, Tensor]:
        """Whole trajectory ``index``: position [T, N, d] (time-major, as stored) and particle_type [N] int64."""
        if not 0 <= index < self.num_trajectories:
            raise IndexError(f"trajectory index {index} out of range for {self.num_trajectories} trajectories")
        frames, particle_type = self._frames(index, 0, self.sequence_lengths[index])
        return (
            torch.from_numpy(np.ascontiguousarray(frames)),
            torch.from_numpy(np.asarray(particle_type).astype(np.int64)),
        )
