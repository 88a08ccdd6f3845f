"""Bulk LagrangeBench writing for dataset generation: one file per trajectory, one merge per split.

:meth:`LagrangeBenchWriter.append <torchsph.datasets.lagrangebench.LagrangeBenchWriter.append>`
copies the whole split file per trajectory, which is quadratic in the split size. Generation instead

1. streams every trajectory into its own small HDF5 file (:class:`TrajectoryFileWriter`, a
   ``torchsph.trajectory.FrameWriter``: ``position`` float32 ``[T, N, d]`` gzip and
   ``particle_type`` int32 ``[N]`` at the root, the LagrangeBench group layout, plus provenance
   attributes), committed atomically (``<path>.partial``, fsync, ``os.replace``), so an interrupted
   run leaves only complete files; then
2. builds each ``<split>.h5`` once (:func:`write_lagrangebench_split`), copying the trajectories'
   datasets into groups ``00000, 00001, ...`` of one temporary file that replaces the split file
   atomically; a long time-split run is streamed in from its segments (:class:`FrameSegments`).

The checks are those of ``LagrangeBenchWriter.append``: float32 positions, finite, inside
``[0, L)`` when periodic, LagrangeBench type codes, equal T within a split.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence, Union

import h5py
import numpy as np

from torchsph.io.h5frames import FrameStore, new_file
from torchsph.trajectory import Frame
from torchsph.trajectory.atomic import building
from torchsph.datasets.lagrangebench import lagrangebench_particle_type, split_path

__all__ = ["prepare_positions", "TrajectoryFileWriter", "write_trajectory_file", "read_trajectory_attrs", "FrameSegments",
           "write_lagrangebench_split", "build_lagrangebench_split"]


def prepare_positions(position: np.ndarray, periodic_box: Sequence[float] | None) -> np.ndarray:
    """float32 copy of ``position [T, N, d]`` [m], checked finite and, if periodic, inside ``[0, L)``.

    A value that rounds up to exactly ``L`` in float32 is stored as 0 (jax-md's ``mod``).

    Raises:
        ValueError: On non-finite values or a periodic position outside ``[0, L)``.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        stored = np.ascontiguousarray(position, dtype=np.float32)
    if not np.isfinite(stored).all():
        raise ValueError("position holds non-finite values (as float32); refusing to store a blown-up run")
    if periodic_box is not None:
        side = np.asarray(periodic_box, dtype=np.float32)
        stored = np.where(stored == side, np.float32(0.0), stored)
        outside = (stored < 0) | (stored >= side)
        if outside.any():
            t, i, axis = (int(v) for v in np.argwhere(outside)[0])
            raise ValueError(f"position[{t}, {i}, {axis}] = {float(stored[t, i, axis])!r} lies outside "
                             f"[0, {periodic_box[axis]!r}) of a periodic dataset")
    return stored


class TrajectoryFileWriter:
    """Streams one dataset trajectory into its own HDF5 file; a ``torchsph.trajectory.FrameWriter``.

    Each appended frame's positions go through ``transform`` (e.g. the shift to the dataset's bounds,
    the periodic wrap and the wall rows kept), then the checks of :func:`prepare_positions`, into
    ``position`` float32 ``[T, N, d]`` (gzip, one frame per chunk) beside ``particle_type`` int32
    ``[N]`` (LagrangeBench codes) at the root, through :class:`torchsph.io.h5frames.FrameStore`:
    ``<path>.partial`` until :meth:`close` commits it onto ``path`` atomically. O(1) frames in
    memory; :meth:`suspend` and :meth:`reopen` continue an interrupted trajectory
    (``torchsph.io.resume``).

    Args:
        path: target file.
        particle_type: ParticleKind codes ``[N]`` of the stored rows.
        transform: ``position [N_run, d] -> [N, d]`` numpy, the rows to store [m]; default as is.
        periodic_box: side lengths [m] of a periodic dataset (positions checked inside ``[0, L)``), or ``None``.
        resumable: one frame per chunk, so that a reopened file's earlier frames are never rewritten;
            otherwise small frames share chunks of about 64 KiB (a file committed whole).
    """

    def __init__(self, path: str | os.PathLike[str], particle_type: np.ndarray, *,
                 transform: Callable[[Any], np.ndarray] | None = None,
                 periodic_box: Sequence[float] | None = None, resumable: bool = False,
                 _store: FrameStore | None = None) -> None:
        self.path = Path(path)
        self._resumable = resumable
        self._codes = lagrangebench_particle_type(particle_type).astype(np.int32)
        self._transform = transform if transform is not None else (lambda position: np.asarray(position))
        self._box = periodic_box
        self._attrs: dict[str, Any] = {}
        if _store is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            _store = FrameStore.create(self.path)
            try:
                _store.file.create_dataset("particle_type", data=self._codes)
            except BaseException:
                _store.abort()
                raise
        self._store = _store

    @classmethod
    def reopen(cls, path: str | os.PathLike[str], particle_type: np.ndarray, *, num_frames: int,
               transform: Callable[[Any], np.ndarray] | None = None,
               periodic_box: Sequence[float] | None = None) -> "TrajectoryFileWriter":
        """Continue the partial file of an interrupted trajectory after its first ``num_frames`` frames.

        Raises:
            FileNotFoundError: no partial file. ValueError: it is damaged, holds other particle types or
                fewer than ``num_frames`` frames (the partial file is then kept).
        """
        store = FrameStore.reopen(path, what="trajectory")
        try:
            f = store.file
            codes = lagrangebench_particle_type(particle_type).astype(np.int32)
            if "particle_type" not in f or not np.array_equal(f["particle_type"][()], codes):
                raise ValueError(f"the partial trajectory {store.tmp_path} holds other particle types than this run")
            have = store.frames_in_file("position") if "position" in f else 0
            if not 0 <= num_frames <= have:
                raise ValueError(f"num_frames must be in [0, {have}] (the frames in {store.tmp_path}), "
                                 f"got {num_frames}")
            store.keep(num_frames)
        except BaseException:
            store.refuse()
            raise
        return cls(path, particle_type, transform=transform, periodic_box=periodic_box, resumable=True, _store=store)

    @property
    def num_frames(self) -> int:
        return self._store.num_frames

    def _stored(self, position: Any) -> np.ndarray:
        try:
            return prepare_positions(self._transform(position)[None], self._box)[0]
        except ValueError as exc:
            raise ValueError(f"{self.path}, frame {self.num_frames}: {exc}") from exc

    def append(self, frame: Frame) -> None:
        """Store ``frame.position`` (the other fields are rebuilt from positions by the loaders)."""
        self.append_position(self._stored(frame.position))

    def append_position(self, position: np.ndarray) -> None:
        """Store one frame's positions, float32 ``[N, d]`` already checked by :func:`prepare_positions`."""
        if position.dtype != np.float32 or position.ndim != 2 or position.shape[0] != self._codes.shape[0]:
            raise ValueError(f"position must be float32 [N, d] with N = {self._codes.shape[0]}, got "
                             f"{position.dtype} {position.shape}")
        if "position" not in self._store.file:
            packed = 1 if self._resumable else max(1, min(1024, 65536 // max(1, position.nbytes)))
            self._store.add_field("position", tuple(position.shape), np.float32, frames_per_chunk=packed)
        self._store.append({"position": position})

    def last_frame_matches(self, frame: Frame) -> bool:
        """Whether the last stored frame is ``frame`` as this writer stores it (a resume's check)."""
        if self.num_frames == 0:
            return False
        return bool(np.array_equal(self._store.file["position"][self.num_frames - 1], self._stored(frame.position)))

    def set_attrs(self, attrs: dict[str, Any]) -> None:
        """Root attributes (provenance: seed, steps, wall time, ...) written at :meth:`close`."""
        self._attrs.update(attrs)

    def sync(self) -> None:
        self._store.sync()

    def suspend(self) -> None:
        self._store.suspend()

    def abort(self) -> None:
        self._store.abort()

    def close(self) -> None:
        """Write the attributes and commit the file onto ``path`` atomically.

        Raises:
            ValueError: no frame was appended (the partial file is removed).
        """
        if self._store.closed:
            return
        if self.num_frames == 0:
            self.abort()
            raise ValueError(f"trajectory {self.path}: no frames appended; nothing written")
        for key, value in self._attrs.items():
            self._store.file.attrs[key] = value
        self._store.commit()


def write_trajectory_file(path: Path, position: np.ndarray, particle_type: np.ndarray, *,
                          attrs: dict[str, Any] | None = None) -> Path:
    """Commit one trajectory atomically: root datasets ``position`` (float32 gzip) and ``particle_type`` (int32).

    Args:
        path: target file.
        position: float32 ``[T, N, d]`` [m], already checked by :func:`prepare_positions`.
        particle_type: ParticleKind codes ``[N]`` (mapped to LagrangeBench codes here).
        attrs: provenance stored as root attributes (seed, steps, wall time, ...).
    """
    if position.dtype != np.float32 or position.ndim != 3:
        raise ValueError(f"position must be float32 [T, N, d], got {position.dtype} {position.shape}")
    codes = lagrangebench_particle_type(particle_type)
    if codes.shape != (position.shape[1],):
        raise ValueError(f"particle_type must have shape [N] = ({position.shape[1]},), got {codes.shape}")
    writer = TrajectoryFileWriter(path, particle_type)
    try:
        for frame in position:
            writer.append_position(frame)
        writer.set_attrs(attrs or {})
        writer.close()
    except BaseException:
        writer.abort()
        raise
    return path


def read_trajectory_attrs(path: Path) -> dict[str, Any]:
    """The root attributes of a trajectory file."""
    with h5py.File(path, "r") as f:
        return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}


@dataclass(frozen=True)
class FrameSegments:
    """Frames ``[start, stop)`` of a long run stored as consecutive segment files.

    Attributes:
        paths: segment files in order, each with ``position`` float32 ``[n_j, N, d]``,
            ``particle_type`` and the root attribute ``first_frame``.
        start: first global frame index wanted. stop: one past the last.
    """

    paths: tuple[Path, ...]
    start: int
    stop: int


TrajectorySource = Union[Path, FrameSegments]


def _segment_span(path: Path) -> tuple[int, int]:
    with h5py.File(path, "r") as f:
        first = int(f.attrs["first_frame"])
        return first, first + int(f["position"].shape[0])


def _copy_segments(source: FrameSegments, group: h5py.Group) -> int:
    num_frames = source.stop - source.start
    spans = [(p, *_segment_span(p)) for p in source.paths]
    covered = [(p, a, b) for p, a, b in spans if b > source.start and a < source.stop]
    if not covered or covered[0][1] > source.start or covered[-1][2] < source.stop:
        raise ValueError(f"segments do not cover frames [{source.start}, {source.stop})")
    with h5py.File(covered[0][0], "r") as f:
        _, n, d = f["position"].shape
        codes = f["particle_type"][()]
    out = group.create_dataset("position", shape=(num_frames, n, d), dtype=np.float32, compression="gzip",
                               chunks=(min(num_frames, max(1, 2**20 // (n * d))), n, d))
    group.create_dataset("particle_type", data=codes.astype(np.int32))
    for path, first, last in covered:
        a, b = max(first, source.start), min(last, source.stop)
        with h5py.File(path, "r") as f:
            out[a - source.start: b - source.start] = f["position"][a - first: b - first]
    return num_frames


def write_lagrangebench_split(directory: str | os.PathLike[str], split: str,
                              trajectories: Sequence[TrajectorySource]) -> Path:
    """Write ``<directory>/<split>.h5`` in one go from trajectory files or segments, atomically.

    Args:
        directory: dataset directory.
        split: ``train``, ``valid`` or ``test``.
        trajectories: per-trajectory files (:func:`write_trajectory_file`) or :class:`FrameSegments`,
            in group order.

    Raises:
        ValueError: On an empty list or unequal T (LagrangeBench reads T from ``00000`` only).
    """
    target = split_path(directory, split)
    if len(trajectories) == 0:
        raise ValueError(f"split {split!r} needs at least one trajectory")
    with building(target) as temporary:
        build_lagrangebench_split(temporary, split, trajectories, name=target)
    return target


def _stored_bytes(source: TrajectorySource) -> int:
    """About the bytes ``source`` takes in a split file (its compressed share of the files it is read from)."""
    if not isinstance(source, FrameSegments):
        return os.path.getsize(source)
    total = 0
    for path in source.paths:
        first, last = _segment_span(path)
        used = max(0, min(last, source.stop) - max(first, source.start))
        total += os.path.getsize(path) * used // max(1, last - first)
    return total


def build_lagrangebench_split(path: str | os.PathLike[str], split: str, trajectories: Sequence[TrajectorySource],
                              *, name: str | os.PathLike[str] | None = None) -> None:
    """Write the split file of :func:`write_lagrangebench_split` at ``path`` itself (a temporary that the
    caller commits; ``name``: the file in messages). The room it needs is checked first
    (``torchsph.io.h5frames.new_file``)."""
    if len(trajectories) == 0:
        raise ValueError(f"split {split!r} needs at least one trajectory")
    num_frames = None
    with new_file(path, reserve=sum(_stored_bytes(source) for source in trajectories), name=name) as f:
        for index, source in enumerate(trajectories):
            name = f"{index:05d}"
            if isinstance(source, FrameSegments):
                group = f.create_group(name)
                frames = _copy_segments(source, group)
            else:
                with h5py.File(source, "r") as src:
                    group = f.create_group(name)
                    src.copy(src["position"], group, "position")
                    src.copy(src["particle_type"], group, "particle_type")
                    frames = int(src["position"].shape[0])
            if num_frames is not None and frames != num_frames:
                raise ValueError(f"every trajectory of a split must have the same T: {split} has "
                                 f"T = {num_frames}, trajectory {index} has T = {frames}")
            num_frames = frames
