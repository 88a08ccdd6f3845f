"""LagrangeBench dataset layout: writer, reader, wall trimming and ``force.py``.

A dataset is a directory::

    <root>/{2D|3D}_{ABC}_{num_particles_max}_{N}kevery{write_every}/
        metadata.json           see torchsph.datasets.metadata
        train.h5  valid.h5  test.h5
        force.py                only for cases with an external body force (RPF, DAM)

Each split file holds one HDF5 group per trajectory, named with a 5-digit
zero-padded index starting at ``00000`` in every split (h5py lists keys sorted by
name, so the padding keeps trajectory order).  A group holds exactly two
datasets and the file carries no attributes:

``position``       float32 ``[T, N, d]`` [m], time first, gzip-compressed
``particle_type``  int32 ``[N]``: 0 fluid, 1 solid wall, 2 moving wall (LagrangeBench
                   ``NodeType``; its 3 is a *non-kinematic* rigid body and -1 padding,
                   neither of which this writer produces)

Every trajectory of a split must have the same T: LagrangeBench reads T from
``00000/position`` only.  Only positions are stored; velocities and accelerations
are rebuilt from finite differences (:mod:`torchsph.datasets.frames`).

Resume and atomicity: :meth:`LagrangeBenchWriter.append` (or the frame-by-frame
:meth:`LagrangeBenchWriter.trajectory`, a ``torchsph.trajectory.FrameWriter``) rebuilds
the split file as a whole — copy the current ``<split>.h5`` byte for byte to
``<split>.h5.partial``, stream the new group there (:mod:`torchsph.io.h5frames`, the
writing path of run files too), fsync, and :func:`os.replace` it onto ``<split>.h5``.
An interrupted append therefore leaves the previous file, with every earlier
trajectory, intact (at worst a ``<split>.h5.partial`` leftover that may be deleted).  To
resume, construct a new writer on the same directory, ask
:meth:`LagrangeBenchWriter.num_trajectories` how many trajectories each split already holds, and skip those; new ones are appended with the next index.  The cost
is one raw file copy (and fsync) per append, O(n²) bytes over a split -- about
12 GB of sequential copying for a 100-trajectory, 250 MB TGV-2D train split, small
next to the simulations themselves -- paid for never leaving a half-written HDF5
file, which h5py cannot repair.  ``metadata.json`` (and ``force.py``) are written last, by
:meth:`LagrangeBenchWriter.finalize`, because the derived keys need every split.

:func:`restate_metadata` recomputes the statistics of a finished directory under another rule
(``statistics_splits``: the training split, or all three) and rewrites ``metadata.json`` alone; the
split files are only read.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import torch
from torch import Tensor

from torchsph.checks import one_of
from torchsph.io.h5frames import FrameStore
from torchsph.trajectory import Frame
from torchsph.trajectory.atomic import atomic_write_text
from torchsph.datasets._fields import as_numpy, map_codes
from torchsph.datasets.frames import frame_displacement
from torchsph.datasets.metadata import (
    SPLITS,
    DatasetMetadata,
    FrameStatistics,
    frame_statistics,
    is_default_description,
    read_metadata,
    statistics_description,
    statistics_splits,
    write_metadata,
)
from torchsph.eisph.forces import ConstantAcceleration, ReversePoiseuilleAcceleration
from torchsph.particles.kinds import ParticleKind

__all__ = [
    "SPLITS",
    "LAGRANGEBENCH_FLUID",
    "LAGRANGEBENCH_SOLID_WALL",
    "LAGRANGEBENCH_MOVING_WALL",
    "LAGRANGEBENCH_PAD",
    "LagrangeBenchTrajectory",
    "LagrangeBenchData",
    "LagrangeBenchWriter",
    "LagrangeBenchTrajectoryWriter",
    "lagrangebench_particle_type",
    "kind_from_lagrangebench_type",
    "innermost_wall_layer",
    "lagrangebench_name",
    "split_path",
    "force_py_source",
    "write_force_py",
    "read_lagrangebench_split",
    "read_lagrangebench",
    "restate_metadata",
    "split_statistics",
]

#: LagrangeBench ``NodeType`` codes (``lagrangebench/utils.py``).
LAGRANGEBENCH_PAD = -1
LAGRANGEBENCH_FLUID = 0
LAGRANGEBENCH_SOLID_WALL = 1
LAGRANGEBENCH_MOVING_WALL = 2

#: Our particle kinds -> LagrangeBench codes.  Identical values today, but spelled out
#: because the code 3 means three different things across the ecosystem.
_KIND_TO_LAGRANGEBENCH: dict[int, int] = {
    int(ParticleKind.FLUID): LAGRANGEBENCH_FLUID,
    int(ParticleKind.WALL): LAGRANGEBENCH_SOLID_WALL,
    int(ParticleKind.MOVING_WALL): LAGRANGEBENCH_MOVING_WALL,
}
_LAGRANGEBENCH_TO_KIND: dict[int, int] = {v: k for k, v in _KIND_TO_LAGRANGEBENCH.items()}

#: Group names have 5 digits; a 100000th trajectory would break h5py's name order.
_MAX_TRAJECTORIES = 100_000

#: LagrangeBench raises FileNotFoundError for these names without a force.py.
_NAMES_NEEDING_FORCE = ("dam2d", "rpf2d", "rpf3d")


# ---------------------------------------------------------------- helpers




def _check_split(split: str) -> None:
    one_of("split", split, SPLITS)


def split_path(directory: str | os.PathLike[str], split: str) -> Path:
    """``<directory>/<split>.h5`` for ``split`` in ``train``, ``valid``, ``test``."""
    _check_split(split)
    return Path(directory) / f"{split}.h5"


def lagrangebench_particle_type(kind: Tensor | np.ndarray) -> np.ndarray:
    """Map our :class:`~torchsph.particles.kinds.ParticleKind` codes [N] to LagrangeBench codes, int32 [N].

    FLUID -> 0, WALL -> 1 (``SOLID_WALL``), MOVING_WALL -> 2.  Both wall kinds are
    kinematic in LagrangeBench (excluded from the loss, reset to the ground truth in
    rollouts).

    Raises:
        ValueError: On a code that is not a ParticleKind.
    """
    return map_codes(as_numpy(kind), _KIND_TO_LAGRANGEBENCH, "ParticleKind", np.int32)


def kind_from_lagrangebench_type(code: Tensor | np.ndarray) -> np.ndarray:
    """Map LagrangeBench codes [N] back to ParticleKind codes, int64 [N].

    Raises:
        ValueError: On padding (-1), rigid bodies (3) or any other code we do not export.
    """
    return map_codes(as_numpy(code), _LAGRANGEBENCH_TO_KIND, "LagrangeBench")


def lagrangebench_name(directory: str | os.PathLike[str]) -> str | None:
    """The dataset name LagrangeBench infers from a directory (``2D_TGV_...`` -> ``tgv2d``), or ``None``.

    Same regex as ``lagrangebench.data.data.get_dataset_name_from_path``:
    ``(?:2D|3D)_[A-Z]{3}`` on the directory's base name.
    """
    base = os.path.basename(os.path.normpath(os.fspath(directory)))
    match = re.search(r"(?:2D|3D)_[A-Z]{3}", base)
    if match is None:
        return None
    dim, case = match.group(0).split("_")
    return f"{case}{dim}".lower()


def innermost_wall_layer(
    position: Tensor | np.ndarray,
    particle_type: Tensor | np.ndarray,
    spacing: float,
    *,
    periodic_box: Sequence[float] | None = None,
    tolerance: float = 0.5,
) -> Tensor:
    """Keep-mask [N] selecting all fluid particles and the innermost layer of wall particles.

    LagrangeBench datasets keep only the wall layer next to the fluid (of the 3 SPH
    layers).  A wall or moving-wall particle is kept if, at frame 0, some fluid
    particle lies within ``(1 + tolerance) * spacing`` in the **Chebyshev** (max-
    norm) distance.  On an axis-aligned wall lattice that distance is exactly one
    spacing for every particle of the innermost layer *including its corners* (which
    are √2 or √3 spacings away in the Euclidean norm) and two spacings for the next
    layer, so the default tolerance leaves half a spacing of margin for relaxed,
    jittered fluid.  Walls that are not axis-aligned lattices need a hand-made mask.

    Note: jax-sph's LDC export trims by coordinates and keeps the lid row
    (moving wall) across the *full* box width, two particles per side wider than this
    rule keeps (2708 particles in 2D LDC versus 2704 here); build the mask by
    coordinates to reproduce that count exactly.

    Args:
        position: Positions [T, N, d] (frame 0 is used) or [N, d] [m].
        particle_type: ParticleKind codes [N].
        spacing: Wall lattice spacing [m] (> 0), normally ``dx``.
        periodic_box: Box lengths [d] [m] for minimum-image distances, or ``None``.
        tolerance: Margin in spacings, in (0, 1).

    Returns:
        Bool tensor [N]: True for every fluid particle and every innermost wall particle;
        pass it as ``keep`` to :meth:`LagrangeBenchWriter.append`.

    Raises:
        ValueError: On bad shapes, unknown kinds, no fluid particles, ``spacing <= 0``
            or ``tolerance`` outside (0, 1).
    """
    pos = torch.as_tensor(as_numpy(position))
    if pos.ndim == 3:
        pos = pos[0]
    if pos.ndim != 2:
        raise ValueError(f"position must have shape [T, N, d] or [N, d], got {tuple(pos.shape)}")
    kinds = torch.as_tensor(as_numpy(particle_type).astype(np.int64))
    if kinds.shape != (pos.shape[0],):
        raise ValueError(f"particle_type must have shape [N] = ({pos.shape[0]},), got {tuple(kinds.shape)}")
    lagrangebench_particle_type(kinds)  # raises on unknown kinds
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be > 0 [m], got {spacing!r}")
    if not 0.0 < tolerance < 1.0:
        raise ValueError(f"tolerance must be in (0, 1) spacings, got {tolerance!r}")

    fluid = kinds == int(ParticleKind.FLUID)
    if not bool(fluid.any()):
        raise ValueError("innermost_wall_layer needs at least one fluid particle")
    keep = fluid.clone()
    wall_index = torch.nonzero(~fluid).flatten()
    fluid_position = pos[fluid].to(torch.float64)
    cutoff = (1.0 + tolerance) * spacing
    # Bound the [chunk, N_fluid, d] temporary to ~32 MB of float64.
    chunk = max(1, (1 << 22) // max(1, fluid_position.numel()))
    for start in range(0, wall_index.numel(), chunk):
        index = wall_index[start : start + chunk]
        gap = frame_displacement(pos[index].to(torch.float64)[:, None, :], fluid_position[None], periodic_box)
        nearest = gap.abs().amax(dim=-1).amin(dim=1)
        keep[index[nearest < cutoff]] = True
    return keep


# ---------------------------------------------------------------- force.py


def force_py_source(force: ConstantAcceleration | ReversePoiseuilleAcceleration) -> str:
    """Source text of a LagrangeBench ``force.py`` defining ``force_fn(r: (d,)) -> (d,)``.

    LagrangeBench imports the file with ``importlib`` and vmaps ``force_fn`` over particles, so it
    must be JAX-traceable; the function itself is the force's ``force_fn_source``, the same
    description the step evaluates (``torchsph.eisph.forces``). LagrangeBench uses ``force_fn``
    only as a node feature, so the units are those of the generating run (``g_ext_magnitude`` in
    the metadata).
    """
    header = '"""External body force for LagrangeBench, written by torchsph."""\n\nimport jax.numpy as jnp\n\n\n'
    if not isinstance(force, (ConstantAcceleration, ReversePoiseuilleAcceleration)):
        raise ValueError(f"force must be a ConstantAcceleration or ReversePoiseuilleAcceleration, got {force!r}")
    return header + force.force_fn_source()


def write_force_py(directory: str | os.PathLike[str],
                   force: ConstantAcceleration | ReversePoiseuilleAcceleration) -> Path:
    """Write ``<directory>/force.py`` atomically and return its path."""
    path = Path(directory) / "force.py"
    atomic_write_text(path, force_py_source(force))
    return path


# ---------------------------------------------------------------- reading


@dataclass(frozen=True, eq=False)
class LagrangeBenchTrajectory:
    """One trajectory as stored.

    Attributes:
        position: float32 [T, N, d] [m].
        particle_type: LagrangeBench codes [N] (as stored; int32 from this writer).
    """

    position: np.ndarray
    particle_type: np.ndarray


@dataclass(frozen=True, eq=False)
class LagrangeBenchData:
    """A whole dataset directory read into memory."""

    metadata: DatasetMetadata
    train: tuple[LagrangeBenchTrajectory, ...]
    valid: tuple[LagrangeBenchTrajectory, ...]
    test: tuple[LagrangeBenchTrajectory, ...]


def _group_names(f: h5py.File, path: Path) -> list[str]:
    names = list(f.keys())
    expected = [f"{i:05d}" for i in range(len(names))]
    if names != expected:
        shown = names if len(names) <= 6 else names[:3] + ["..."] + names[-2:]
        raise ValueError(f"{path}: groups must be named 00000, 00001, ... consecutively, got {shown}")
    for name in names:
        members = set(f[name].keys())
        if not {"position", "particle_type"} <= members:
            raise ValueError(f"{path}: group {name} must hold 'position' and 'particle_type', has {sorted(members)}")
    return names


def read_lagrangebench_split(directory: str | os.PathLike[str], split: str) -> tuple[LagrangeBenchTrajectory, ...]:
    """Read every trajectory of ``<directory>/<split>.h5`` into memory, in group order.

    Raises:
        FileNotFoundError: If the split file does not exist.
        ValueError: If the group layout is not LagrangeBench's.
    """
    path = split_path(directory, split)
    with h5py.File(path, "r") as f:
        return tuple(
            LagrangeBenchTrajectory(
                position=np.asarray(f[name]["position"][()]),
                particle_type=np.asarray(f[name]["particle_type"][()]),
            )
            for name in _group_names(f, path)
        )


def read_lagrangebench(directory: str | os.PathLike[str]) -> LagrangeBenchData:
    """Read ``metadata.json`` and all three splits of a dataset directory."""
    return LagrangeBenchData(
        metadata=read_metadata(directory),
        train=read_lagrangebench_split(directory, "train"),
        valid=read_lagrangebench_split(directory, "valid"),
        test=read_lagrangebench_split(directory, "test"),
    )


# ---------------------------------------------------------------- writing


@dataclass(frozen=True)
class _SplitSummary:
    num_trajectories: int
    num_frames: int | None  # T of group 00000, None for an empty split
    dim: int | None
    max_particles: int


def _split_summary(path: Path) -> _SplitSummary:
    if not path.exists():
        return _SplitSummary(0, None, None, 0)
    with h5py.File(path, "r") as f:
        names = _group_names(f, path)
        if not names:
            return _SplitSummary(0, None, None, 0)
        shape = f["00000/position"].shape
        max_particles = max(int(f[name]["position"].shape[1]) for name in names)
        return _SplitSummary(len(names), int(shape[0]), int(shape[2]), max_particles)


class _SplitTrajectories(Sequence):
    """Lazy ``(position h5py.Dataset, particle_type ndarray)`` pairs over open split files."""

    def __init__(self, files: Sequence[h5py.File]) -> None:
        self._items = [(f[name]["position"], f[name]["particle_type"][()]) for f in files for name in sorted(f.keys())]

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, index):  # type: ignore[override]
        return self._items[index]


class LagrangeBenchWriter:
    """Writes a LagrangeBench dataset directory, one trajectory at a time, atomically.

    Usage::

        writer = LagrangeBenchWriter(directory, metadata, body_force=None)
        for position, kind in runs:                       # [T, N, d], [N]
            keep = innermost_wall_layer(position, kind, metadata.dx)
            writer.append("train", position, kind, keep=keep)
        ...                                              # valid, test
        final = writer.finalize()                        # metadata.json (+ force.py)

    ``metadata`` provides the run's fixed keys (``dim``, ``dx``, ``dt``,
    ``write_every``, ``bounds``, ``periodic_boundary_conditions``,
    ``default_connectivity_radius`` and any informational ones).  The derived keys
    ``num_particles_max``, ``vel_*``/``acc_*``, ``sequence_length_train``/``_test``,
    ``num_trajs_train``/``_test`` and ``sequence_length`` are always recomputed from
    the written files by :meth:`finalize`, whatever ``metadata`` says; the statistics over
    ``metadata.statistics_splits`` (default: the training split only).

    See the module docstring for how an interrupted run resumes.

    Args:
        directory: Dataset directory; created if missing.  Existing split files are
            appended to (resume).
        metadata: The dataset's fixed metadata.
        body_force: Written as ``force.py`` by :meth:`finalize`; required if the
            directory name makes LagrangeBench expect one (``2D_DAM``, ``2D_RPF``,
            ``3D_RPF``).

    Raises:
        ValueError: If ``body_force`` has a different dimension than ``metadata``.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        metadata: DatasetMetadata,
        *,
        body_force: ConstantAcceleration | ReversePoiseuilleAcceleration | None = None,
    ) -> None:
        if not isinstance(metadata, DatasetMetadata):
            raise ValueError(f"metadata must be a DatasetMetadata, got {type(metadata).__name__}")
        if body_force is not None and body_force.dim != metadata.dim:
            raise ValueError(f"body_force has dim {body_force.dim} but metadata.dim is {metadata.dim}")
        self.directory = Path(directory)
        self.metadata = metadata
        self.body_force = body_force
        self.directory.mkdir(parents=True, exist_ok=True)

    def num_trajectories(self, split: str) -> int:
        """Trajectories already in ``<split>.h5`` (0 if it does not exist): the resume point."""
        return _split_summary(split_path(self.directory, split)).num_trajectories

    def trajectory(
        self,
        split: str,
        particle_type: Tensor | np.ndarray,
        *,
        keep: Tensor | np.ndarray | None = None,
    ) -> "LagrangeBenchTrajectoryWriter":
        """A ``FrameWriter`` that streams one trajectory into ``<split>.h5`` as its next group.

        Frames (``Frame`` or, with ``append_position``, ``[N, d]`` arrays) go into a copy of the split
        file, ``<split>.h5.partial``; ``close`` checks T and replaces the split file with it atomically.

        Args:
            split: ``"train"``, ``"valid"`` or ``"test"``.
            particle_type: ParticleKind codes [N] (0 fluid, 1 wall, 2 moving wall).
            keep: Optional bool mask [N] of particles to store (:func:`innermost_wall_layer`); it may
                drop wall particles only.

        Raises:
            ValueError: On a bad split name, kind code or mask, or a ``keep`` that drops a fluid particle.
        """
        return LagrangeBenchTrajectoryWriter(self, split, particle_type, keep=keep)

    def append(
        self,
        split: str,
        position: Tensor | np.ndarray,
        particle_type: Tensor | np.ndarray,
        *,
        keep: Tensor | np.ndarray | None = None,
    ) -> int:
        """Add one trajectory to ``<split>.h5`` as the next group; atomic at the file level.

        The whole-array form of :meth:`trajectory` (the same checks and writing path).

        Args:
            split: ``"train"``, ``"valid"`` or ``"test"``.
            position: Trajectory [T, N, d] [m], T >= 3 (one acceleration), rows in a
                fixed particle order; stored as float32.
            particle_type: ParticleKind codes [N] (0 fluid, 1 wall, 2 moving wall);
                mapped to LagrangeBench codes.
            keep: Optional bool mask [N] of particles to store, normally from
                :func:`innermost_wall_layer`; it may drop wall particles only.

        Returns:
            The trajectory's index in the split (its group name is ``f"{index:05d}"``).

        Raises:
            ValueError: On a bad split name, shape, kind code or mask; a ``keep`` that
                drops a fluid particle; non-finite positions; positions outside
                ``[0, L)`` of a periodic dataset; or a T different from the split's
                first trajectory.
        """
        _check_split(split)
        pos = as_numpy(position)
        if pos.ndim != 3 or pos.shape[2] != self.metadata.dim:
            raise ValueError(
                f"position must have shape [T, N, d] with d = metadata.dim = {self.metadata.dim}, "
                f"got {tuple(pos.shape)}"
            )
        if not np.issubdtype(pos.dtype, np.floating):
            raise ValueError(f"position must be a float array, got dtype {pos.dtype}")
        num_frames, num_particles, _ = (int(s) for s in pos.shape)
        if num_frames < 3:
            raise ValueError(f"position needs T >= 3 frames (one acceleration), got T = {num_frames}")
        kinds = as_numpy(particle_type)
        if kinds.shape != (num_particles,):
            raise ValueError(f"particle_type must have shape [N] = ({num_particles},), got {tuple(kinds.shape)}")
        writer = self.trajectory(split, kinds, keep=keep)
        try:
            writer.check_length(num_frames)
            for frame in pos:
                writer.append_position(frame)
            return writer.close()
        except BaseException:
            writer.abort()
            raise

    def finalize(self) -> DatasetMetadata:
        """Compute the derived keys from the files, write ``force.py`` and ``metadata.json``.

        Returns:
            The complete metadata as written.

        Raises:
            ValueError: If a split is missing or empty, dimensions disagree, or the
                directory name needs a ``force.py`` but no ``body_force`` was given.
        """
        summaries = {split: _split_summary(split_path(self.directory, split)) for split in SPLITS}
        empty = [split for split, s in summaries.items() if s.num_trajectories == 0]
        if empty:
            raise ValueError(f"finalize needs trajectories in every split; empty or missing: {empty}")
        dims = {s.dim for s in summaries.values()}
        if dims != {self.metadata.dim}:
            raise ValueError(f"split files have dimension(s) {sorted(dims)} but metadata.dim is {self.metadata.dim}")
        name = lagrangebench_name(self.directory)
        if self.body_force is None and name in _NAMES_NEEDING_FORCE:
            raise ValueError(f"LagrangeBench requires force.py for dataset '{name}'; pass body_force")

        rule = self.metadata.statistics_splits or ("train",)
        statistics = split_statistics(self.directory, rule, self.metadata.periodic_box)
        train, test = summaries["train"], summaries["test"]
        assert train.num_frames is not None and test.num_frames is not None
        metadata = dataclasses.replace(
            self.metadata,
            num_particles_max=max(s.max_particles for s in summaries.values()),
            sequence_length_train=train.num_frames,
            num_trajs_train=train.num_trajectories,
            sequence_length_test=test.num_frames,
            num_trajs_test=test.num_trajectories,
            # DeepMind/gns roll out sequence_length - 6 steps; the shortest split bounds it.
            sequence_length=min(s.num_frames for s in summaries.values() if s.num_frames is not None) - 1,
            statistics_splits=rule,
            description=(statistics_description(rule) if is_default_description(self.metadata.description)
                         else self.metadata.description),
        ).with_statistics(statistics)
        if self.body_force is not None:
            write_force_py(self.directory, self.body_force)
        write_metadata(self.directory, metadata)
        self.metadata = metadata
        return metadata


def split_statistics(directory: str | os.PathLike[str], splits: str | Sequence[str] = "train",
                     periodic_box: Sequence[float] | None = None) -> FrameStatistics:
    """:func:`frame_statistics <torchsph.datasets.metadata.frame_statistics>` over the trajectories of
    ``splits`` (``"train"``, ``"all"`` or split names) in ``directory``'s split files, read in chunks.

    Raises:
        ValueError: an unknown rule, or a named split file missing or without trajectories.
    """
    directory = Path(directory)
    names = statistics_splits(splits)
    missing = [split for split in names if _split_summary(split_path(directory, split)).num_trajectories == 0]
    if missing:
        raise ValueError(f"{directory}: the statistics need trajectories in {list(names)}; missing or empty: "
                         f"{missing}")
    files = [h5py.File(split_path(directory, split), "r") for split in names]
    try:
        return frame_statistics(_SplitTrajectories(files), periodic_box=periodic_box,
                                fluid_type=LAGRANGEBENCH_FLUID)
    finally:
        for f in files:
            f.close()


def restate_metadata(directory: str | os.PathLike[str], statistics: str | Sequence[str] = "train") -> DatasetMetadata:
    """Recompute the statistics of a finished dataset under the rule ``statistics`` and rewrite its
    ``metadata.json`` (atomically); the split files are only read, so their arrays stay as they are.

    ``statistics``: ``"train"`` (the training split only, the default), ``"all"`` (the three splits
    pooled, as the published LagrangeBench datasets) or split names.  Every other key is kept; a
    ``description`` this package wrote is replaced by the one of the new rule.

    Returns:
        The metadata written.

    Raises:
        ValueError: an unknown rule, no readable ``metadata.json``, or a split the rule needs missing.
    """
    directory = Path(directory)
    rule = statistics_splits(statistics)
    if not (directory / "metadata.json").is_file():
        raise ValueError(f"{directory} holds no metadata.json: restate_metadata needs a finished dataset")
    metadata = read_metadata(directory)
    restated = dataclasses.replace(
        metadata, statistics_splits=rule,
        description=statistics_description(rule) if is_default_description(metadata.description)
        else metadata.description,
    ).with_statistics(split_statistics(directory, rule, metadata.periodic_box))
    write_metadata(directory, restated)
    return restated


class LagrangeBenchTrajectoryWriter:
    """One trajectory streamed into a LagrangeBench split file; a ``torchsph.trajectory.FrameWriter``.

    Made by :meth:`LagrangeBenchWriter.trajectory`. Writes through
    :class:`torchsph.io.h5frames.FrameStore` into a byte copy of ``<split>.h5`` (group
    ``f"{index:05d}"``: ``position`` float32 ``[T, N, d]`` gzip, ``particle_type`` int32 ``[N]``);
    :meth:`close` replaces the split file with it atomically and returns the index.
    """

    def __init__(self, owner: LagrangeBenchWriter, split: str, particle_type: Tensor | np.ndarray, *,
                 keep: Tensor | np.ndarray | None = None) -> None:
        _check_split(split)
        kinds = as_numpy(particle_type)
        if kinds.ndim != 1:
            raise ValueError(f"particle_type must have shape [N], got {tuple(kinds.shape)}")
        num_particles = int(kinds.shape[0])
        codes = lagrangebench_particle_type(kinds)
        mask = None
        if keep is not None:
            mask = as_numpy(keep)
            if mask.dtype != np.bool_ or mask.shape != (num_particles,):
                raise ValueError(
                    f"keep must be a bool mask of shape [N] = ({num_particles},), got {mask.dtype} {tuple(mask.shape)}"
                )
            dropped_fluid = int(np.count_nonzero(~mask & (codes == LAGRANGEBENCH_FLUID)))
            if dropped_fluid:
                raise ValueError(f"keep may drop wall particles only, but it drops {dropped_fluid} fluid particle(s)")
            codes = codes[mask]
        if codes.shape[0] == 0:
            raise ValueError("no particles left to store")
        self.split = split
        self._dim = owner.metadata.dim
        self._box = owner.metadata.periodic_box
        self._num_particles = num_particles
        self._mask = mask
        self._target = split_path(owner.directory, split)
        summary = _split_summary(self._target)
        self._split_frames = summary.num_frames
        self.index = summary.num_trajectories
        if self.index >= _MAX_TRAJECTORIES:
            raise ValueError(f"a split holds at most {_MAX_TRAJECTORIES} trajectories (5-digit group names)")
        self._store = FrameStore.create(self._target, base=self._target if self._target.exists() else None,
                                        group=f"{self.index:05d}")
        try:
            self._store.root.create_dataset("particle_type", data=codes.astype(np.int32))
        except BaseException:
            self._store.abort()
            raise

    @property
    def num_frames(self) -> int:
        return self._store.num_frames

    def check_length(self, num_frames: int) -> None:
        """Raise ``ValueError`` unless a trajectory of ``num_frames`` frames fits the split."""
        if self._split_frames is not None and self._split_frames != num_frames:
            raise ValueError(
                f"every trajectory of a split must have the same T (LagrangeBench reads T from 00000 only): "
                f"{self.split} has T = {self._split_frames}, got T = {num_frames}"
            )

    def append(self, frame: Frame) -> None:
        """Store ``frame.position`` (rows in particle order; the mask applied)."""
        self.append_position(frame.position)

    def append_position(self, position: Tensor | np.ndarray) -> None:
        """Store one frame's positions ``[N, d]`` [m] as float32, checked finite and, when periodic,
        inside ``[0, L)``."""
        pos = as_numpy(position)
        if pos.shape != (self._num_particles, self._dim) or not np.issubdtype(pos.dtype, np.floating):
            raise ValueError(f"a frame's position must be a float [N, d] = ({self._num_particles}, {self._dim}) "
                             f"array, got {pos.dtype} {tuple(pos.shape)}")
        if self._mask is not None:
            pos = pos[self._mask]
        t = self.num_frames
        with np.errstate(over="ignore", invalid="ignore"):
            stored = np.ascontiguousarray(pos, dtype=np.float32)
        if not np.isfinite(stored).all():
            raise ValueError("position holds non-finite values (as float32); refusing to store a blown-up run")
        if self._box is not None:
            side = np.asarray(self._box, dtype=np.float32)
            # A position just below L, wrapped in float64, can round up to exactly L in float32;
            # jax-md's mod maps L to 0, so store that directly.
            stored = np.where(stored == side, np.float32(0.0), stored)
            outside = (stored < 0) | (stored >= side)
            if outside.any():
                i, axis = (int(v) for v in np.argwhere(outside)[0])
                raise ValueError(
                    f"position[{t}, {i}, {axis}] = {float(stored[i, axis])!r} lies outside [0, {self._box[axis]!r}); "
                    "a periodic LagrangeBench dataset needs positions wrapped into [0, L)"
                )
        if t == 0:  # a split file is committed whole: small frames share chunks of about 64 KiB
            frames_per_chunk = max(1, min(1024, 65536 // max(1, stored.nbytes)))
            self._store.add_field("position", tuple(stored.shape), np.float32, frames_per_chunk=frames_per_chunk)
        self._store.append({"position": stored})

    def sync(self) -> None:
        self._store.sync()

    def abort(self) -> None:
        self._store.abort()

    def close(self) -> int:
        """Check T and replace ``<split>.h5`` with the file holding the new group, atomically.

        Returns:
            The trajectory's index in the split.

        Raises:
            ValueError: T < 3, or a T different from the split's first trajectory (nothing is written).
        """
        if self._store.closed:
            return self.index
        try:
            if self.num_frames < 3:
                raise ValueError(f"position needs T >= 3 frames (one acceleration), got T = {self.num_frames}")
            self.check_length(self.num_frames)
        except ValueError:
            self.abort()
            raise
        self._store.commit()
        return self.index
