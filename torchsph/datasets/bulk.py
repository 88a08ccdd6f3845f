"""Bulk LagrangeBench writing for dataset generation: one file per trajectory, one merge per split.

:meth:`LagrangeBenchWriter.append <torchsph.datasets.lagrangebench.LagrangeBenchWriter.append>`
copies the whole split file per trajectory, which is quadratic in the split size. Generation instead

1. commits every finished trajectory as its own small HDF5 file (:func:`write_trajectory_file`:
   ``position`` float32 ``[T, N, d]`` gzip and ``particle_type`` int32 ``[N]`` at the root, the
   LagrangeBench group layout, plus provenance attributes), atomically (temporary sibling, fsync,
   ``os.replace``), so an interrupted run leaves only complete files; then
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
from typing import Any, Sequence, Union

import h5py
import numpy as np

from torchsph.trajectory.atomic import building
from torchsph.datasets.lagrangebench import lagrangebench_particle_type, split_path

__all__ = ["prepare_positions", "write_trajectory_file", "read_trajectory_attrs", "FrameSegments",
           "write_lagrangebench_split"]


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
    path.parent.mkdir(parents=True, exist_ok=True)
    with building(path) as temporary:
        with h5py.File(temporary, "w") as f:
            f.create_dataset("position", data=position, compression="gzip")
            f.create_dataset("particle_type", data=codes.astype(np.int32))
            for key, value in (attrs or {}).items():
                f.attrs[key] = value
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
    num_frames = None
    with building(target) as temporary:
        with h5py.File(temporary, "w") as f:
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
    return target
