"""geoelements/gns (PyTorch GNS) npz layout: writer and reader.

A gns dataset directory holds ``train.npz``, ``valid.npz`` (optional in gns) and
``test.npz`` plus a DeepMind-style ``metadata.json``.  (gns builds paths as
``f"{data_path}train.npz"``, so pass it the directory *with* a trailing slash.)

Each npz holds one key, ``gns_data``: a 1-D ``dtype=object`` array whose elements
are per-trajectory tuples::

    (positions [T, N, d] float32, particle_type [N] int64 [, material_property [N] float])

gns also reads the legacy layout, one key per trajectory (``simulation_0``, ...,
in file order) holding the same tuple; :func:`read_gns_split` reads both, the
writer produces ``gns_data`` (the layout gns needs on Python >= 3.10).  Object
arrays are pickles, so reading needs ``allow_pickle=True``: only read npz files
you trust.

Particle types follow DeepMind: **3 is kinematic** (walls and lids, taken from the
ground truth and excluded from the loss) and 5 is water.  Our FLUID maps to 5 and
both WALL and MOVING_WALL to 3, so the wall/lid distinction is lost on export.

gns has no periodic boundaries (its wall-distance feature from ``bounds`` is always
on), so :func:`gns_metadata` refuses periodic datasets.  In the DeepMind
``metadata.json``, ``dt`` is the time between *stored frames*
(LagrangeBench's ``dt * write_every``), and ``sequence_length`` is frames − 1.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from torch import Tensor

from torchsph.checks import one_of
from torchsph.trajectory import Frame
from torchsph.trajectory.atomic import atomic_write_text, building
from torchsph.datasets._fields import (
    as_numpy,
    json_object,
    map_codes,
    normalise_fields,
    to_bounds,
    to_float,
    to_float_tuple,
    to_int,
)
from torchsph.datasets.metadata import METADATA_FILENAME, DatasetMetadata
from torchsph.particles.kinds import ParticleKind

__all__ = [
    "GNS_KINEMATIC",
    "GNS_WATER",
    "GNSTrajectory",
    "GNSSplitWriter",
    "GNSTrajectoryWriter",
    "GNSMetadata",
    "gns_particle_type",
    "kind_from_gns_type",
    "gns_split_path",
    "write_gns_split",
    "read_gns_split",
    "gns_metadata",
    "write_gns_metadata",
    "read_gns_metadata",
]

#: DeepMind/gns ``KINEMATIC_PARTICLE_ID``.
GNS_KINEMATIC = 3
#: DeepMind's water type (``render_rollout.py``: 5 water, 6 sand, 7 goop).
GNS_WATER = 5

_KIND_TO_GNS: dict[int, int] = {
    int(ParticleKind.FLUID): GNS_WATER,
    int(ParticleKind.WALL): GNS_KINEMATIC,
    int(ParticleKind.MOVING_WALL): GNS_KINEMATIC,
}
#: The way back is lossy: a kinematic particle becomes a (fixed) WALL.
_GNS_TO_KIND: dict[int, int] = {GNS_WATER: int(ParticleKind.FLUID), GNS_KINEMATIC: int(ParticleKind.WALL)}

_SPLITS = ("train", "valid", "test")




def gns_particle_type(kind: Tensor | np.ndarray) -> np.ndarray:
    """ParticleKind codes [N] -> gns codes int64 [N]: FLUID -> 5, WALL and MOVING_WALL -> 3."""
    return map_codes(as_numpy(kind), _KIND_TO_GNS, "ParticleKind")


def kind_from_gns_type(code: Tensor | np.ndarray) -> np.ndarray:
    """gns codes [N] -> ParticleKind codes int64 [N]: 5 -> FLUID, 3 -> WALL (lossy for lids).

    Raises:
        ValueError: On any other gns code (sand 6, goop 7, rigid 0, ...).
    """
    return map_codes(as_numpy(code), _GNS_TO_KIND, "gns")


def gns_split_path(directory: str | os.PathLike[str], split: str) -> Path:
    """``<directory>/<split>.npz``."""
    if split not in _SPLITS:
        one_of("split", split, _SPLITS)
    return Path(directory) / f"{split}.npz"


@dataclass(frozen=True, eq=False)
class GNSTrajectory:
    """One gns trajectory as stored.

    Attributes:
        position: float32 [T, N, d] [m].
        particle_type: gns codes int64 [N] (a stored scalar is expanded to [N], as gns does).
        material_property: float [N], or ``None`` if the tuple had none.
    """

    position: np.ndarray
    particle_type: np.ndarray
    material_property: np.ndarray | None = None


def write_gns_split(
    directory: str | os.PathLike[str],
    split: str,
    trajectories: Sequence[tuple[Tensor | np.ndarray, Tensor | np.ndarray]],
    *,
    material_property: Sequence[Tensor | np.ndarray] | None = None,
) -> Path:
    """Write ``<directory>/<split>.npz`` in the ``gns_data`` layout, atomically.

    npz files cannot be appended to, so a split is written whole: built in a
    temporary sibling, fsynced and renamed onto the target.  T and N may differ
    between trajectories (gns batches by concatenating particles).

    Args:
        directory: Output directory (created if missing).
        split: ``"train"``, ``"valid"`` or ``"test"``.
        trajectories: ``(position [T, N, d] [m], particle_type [N] ParticleKind)`` pairs.
        material_property: Optional per-trajectory [N] arrays (gns then needs
            ``material_feature_len`` in its metadata).

    Returns:
        The written path.

    Raises:
        ValueError: On bad shapes, unknown kinds, non-finite positions, or a
            ``material_property`` list of the wrong length.
    """
    target = gns_split_path(directory, split)
    if len(trajectories) == 0:
        raise ValueError("write_gns_split needs at least one trajectory")
    if material_property is not None and len(material_property) != len(trajectories):
        raise ValueError(
            f"material_property must have one entry per trajectory ({len(trajectories)}), got {len(material_property)}"
        )
    items = np.empty(len(trajectories), dtype=object)  # assigned one by one: np.array() would broadcast tuples
    dim = None
    for index, (position, particle_type) in enumerate(trajectories):
        pos = as_numpy(position)
        if pos.ndim != 3 or pos.shape[2] not in (2, 3) or pos.shape[0] < 2:
            raise ValueError(
                f"trajectory {index}: position must be [T, N, d] with T >= 2, d in (2, 3), got {pos.shape}"
            )
        if dim is not None and pos.shape[2] != dim:
            raise ValueError(f"trajectory {index}: d = {pos.shape[2]} differs from trajectory 0 (d = {dim})")
        dim = pos.shape[2]
        stored = np.ascontiguousarray(pos, dtype=np.float32)
        if not np.isfinite(stored).all():
            raise ValueError(f"trajectory {index}: position holds non-finite values (as float32)")
        kinds = as_numpy(particle_type)
        if kinds.shape != (pos.shape[1],):
            raise ValueError(
                f"trajectory {index}: particle_type must have shape [N] = ({pos.shape[1]},), got {kinds.shape}"
            )
        entry: tuple = (stored, gns_particle_type(kinds))
        if material_property is not None:
            material = as_numpy(material_property[index]).astype(np.float64)
            if material.shape != (pos.shape[1],):
                raise ValueError(
                    f"trajectory {index}: material_property must have shape [N] = ({pos.shape[1]},), "
                    f"got {material.shape}"
                )
            entry = entry + (material,)
        items[index] = entry
    target.parent.mkdir(parents=True, exist_ok=True)
    with building(target) as temporary:
        with open(temporary, "wb") as fh:  # a file object, so numpy does not append ".npz"
            np.savez_compressed(fh, gns_data=items)
    return target


class GNSSplitWriter:
    """The trajectories of one gns split, each streamed frame by frame through a
    ``torchsph.trajectory.FrameWriter`` (:meth:`trajectory`); :meth:`close` writes ``<split>.npz``.

    An npz split is one pickled object array and cannot be appended to, so the positions wait in
    memory (float32, as stored) until :meth:`close` writes the split whole through
    :func:`write_gns_split`, atomically.

    Usage::

        split = GNSSplitWriter(directory, "train")
        for scene in scenes:
            writer = split.trajectory(kinds)          # ParticleKind codes [N]
            # a fixed dt, frames every write_every steps: an adaptive run's frames are taken at
            # the first step past each frame time, not equally spaced
            for frame in torchsph.simulate(scene, dt=dt, frame_interval=write_every * dt):
                writer.append(frame)
            writer.close()
        split.close()
    """

    def __init__(self, directory: str | os.PathLike[str], split: str) -> None:
        self.path = gns_split_path(directory, split)
        self.directory = Path(directory)
        self.split = split
        self._trajectories: list[tuple[np.ndarray, np.ndarray]] = []
        self._materials: list[np.ndarray | None] = []

    @property
    def num_trajectories(self) -> int:
        """Trajectories closed so far."""
        return len(self._trajectories)

    def trajectory(self, particle_type: Tensor | np.ndarray, *,
                   material_property: Tensor | np.ndarray | None = None) -> "GNSTrajectoryWriter":
        """A writer for the split's next trajectory (``particle_type``: ParticleKind codes [N])."""
        return GNSTrajectoryWriter(self, particle_type, material_property)

    def _add(self, position: np.ndarray, particle_type: np.ndarray, material: np.ndarray | None) -> None:
        self._trajectories.append((position, particle_type))
        self._materials.append(material)

    def close(self) -> Path:
        """Write ``<split>.npz`` from the closed trajectories (:func:`write_gns_split`'s checks)."""
        materials = None
        if any(m is not None for m in self._materials):
            if not all(m is not None for m in self._materials):
                raise ValueError("give material_property for every trajectory of a split or for none")
            materials = self._materials
        return write_gns_split(self.directory, self.split, self._trajectories, material_property=materials)


class GNSTrajectoryWriter:
    """One gns trajectory, frames in; made by :meth:`GNSSplitWriter.trajectory`. A
    ``torchsph.trajectory.FrameWriter``: :meth:`close` hands the trajectory to its split."""

    def __init__(self, split: GNSSplitWriter, particle_type: Tensor | np.ndarray,
                 material_property: Tensor | np.ndarray | None) -> None:
        self._split = split
        self._kinds = as_numpy(particle_type)
        gns_particle_type(self._kinds)  # unknown kinds fail here, before any frame
        self._material = None if material_property is None else as_numpy(material_property)
        self._frames: list[np.ndarray] = []
        self._closed = False

    @property
    def num_frames(self) -> int:
        return len(self._frames)

    def append(self, frame: Frame) -> None:
        """Store ``frame.position`` ``[N, d]`` [m] as float32 (rows in particle order)."""
        if self._closed:
            raise RuntimeError("gns trajectory writer is closed")
        position = np.ascontiguousarray(as_numpy(frame.position), dtype=np.float32)
        if position.ndim != 2 or position.shape[0] != self._kinds.shape[0]:
            raise ValueError(f"a frame's position must be [N, d] with N = {self._kinds.shape[0]}, got "
                             f"{tuple(position.shape)}")
        if not np.isfinite(position).all():
            raise ValueError(f"frame {len(self._frames)}: position holds non-finite values (as float32)")
        self._frames.append(position)

    def sync(self) -> None:
        """Nothing to make durable: the split is written whole at its close."""

    def abort(self) -> None:
        self._frames = []
        self._closed = True

    def close(self) -> None:
        if self._closed:
            return
        if len(self._frames) < 2:
            raise ValueError(f"a gns trajectory needs T >= 2 frames, got {len(self._frames)}")
        self._split._add(np.stack(self._frames), self._kinds, self._material)
        self._frames = []
        self._closed = True


def _trajectory_from_tuple(entry: Any, where: str) -> GNSTrajectory:
    parts = list(entry)
    if len(parts) not in (2, 3):
        raise ValueError(f"{where}: expected (positions, particle_type[, material_property]), got {len(parts)} items")
    position = np.asarray(parts[0], dtype=np.float32)
    if position.ndim != 3:
        raise ValueError(f"{where}: positions must be [T, N, d], got shape {position.shape}")
    num_particles = position.shape[1]
    particle_type = np.asarray(parts[1])
    if particle_type.ndim == 0:
        # gns: a scalar type applies to every particle (np.full(N, value)).
        particle_type = np.full(num_particles, particle_type.item())
    particle_type = particle_type.astype(np.int64)
    if particle_type.shape != (num_particles,):
        raise ValueError(
            f"{where}: particle_type must be [N] = ({num_particles},) or a scalar, got {particle_type.shape}"
        )
    material = None
    if len(parts) == 3:
        material = np.asarray(parts[2], dtype=np.float64)
        if material.ndim == 0:
            material = np.full(num_particles, material.item())
    return GNSTrajectory(position=position, particle_type=particle_type, material_property=material)


def read_gns_split(directory: str | os.PathLike[str], split: str) -> tuple[GNSTrajectory, ...]:
    """Read ``<directory>/<split>.npz``, ``gns_data`` or legacy per-key layout.

    Uses ``allow_pickle=True`` (object arrays): read trusted files only.

    Raises:
        FileNotFoundError: If the file does not exist.
        ValueError: If the contents are not gns tuples.
    """
    path = gns_split_path(directory, split)
    with np.load(path, allow_pickle=True) as data:
        if "gns_data" in data.files:
            entries = [(f"{path}: gns_data[{i}]", e) for i, e in enumerate(data["gns_data"])]
        else:
            entries = [(f"{path}: {key}", data[key]) for key in data.files]
    return tuple(_trajectory_from_tuple(entry, where) for where, entry in entries)


# ---------------------------------------------------------------- metadata.json (DeepMind keys)

_REQUIRED = (
    "bounds",
    "sequence_length",
    "default_connectivity_radius",
    "dim",
    "dt",
    "vel_mean",
    "vel_std",
    "acc_mean",
    "acc_std",
)
_OPTIONAL = (
    "context_mean",
    "context_std",
    "material_feature_len",
    "nnode_in",
    "nedge_in",
    "nmessage_passing_steps",
    "boundary_augment",
)
_CONVERTERS: dict[str, Callable[[str, Any], Any]] = {
    "bounds": to_bounds,
    "sequence_length": to_int,
    "default_connectivity_radius": to_float,
    "dim": to_int,
    "dt": to_float,
    "vel_mean": to_float_tuple,
    "vel_std": to_float_tuple,
    "acc_mean": to_float_tuple,
    "acc_std": to_float_tuple,
    "context_mean": to_float_tuple,
    "context_std": to_float_tuple,
    "material_feature_len": to_int,
    "nnode_in": to_int,
    "nedge_in": to_int,
    "nmessage_passing_steps": to_int,
    "boundary_augment": to_float,
}


@dataclass(frozen=True)
class GNSMetadata:
    """DeepMind / gns ``metadata.json``.

    Args:
        bounds: ``[[lo, hi]] * dim`` [m]; gns always derives wall-distance features from it.
        sequence_length: Frames − 1; gns rolls out ``sequence_length - 6`` steps.
        default_connectivity_radius: Graph radius [m].
        dim: 2 or 3.
        dt: Time between stored frames [s] (unused by the models).
        vel_mean, vel_std, acc_mean, acc_std: [dim], per-frame units (m/frame, m/frame^2).
        context_mean, context_std, material_feature_len, nnode_in, nedge_in,
            nmessage_passing_steps, boundary_augment: optional gns keys.
    """

    bounds: tuple[tuple[float, float], ...]
    sequence_length: int
    default_connectivity_radius: float
    dim: int
    dt: float
    vel_mean: tuple[float, ...]
    vel_std: tuple[float, ...]
    acc_mean: tuple[float, ...]
    acc_std: tuple[float, ...]
    context_mean: tuple[float, ...] | None = None
    context_std: tuple[float, ...] | None = None
    material_feature_len: int | None = None
    nnode_in: int | None = None
    nedge_in: int | None = None
    nmessage_passing_steps: int | None = None
    boundary_augment: float | None = None

    def __post_init__(self) -> None:
        normalise_fields(self, _CONVERTERS)
        if self.dim not in (2, 3):
            raise ValueError(f"GNSMetadata.dim must be 2 or 3, got {self.dim!r}")
        if len(self.bounds) != self.dim or any(lo >= hi for lo, hi in self.bounds):
            raise ValueError(
                f"GNSMetadata.bounds must be dim = {self.dim} pairs [lo, hi] with lo < hi, got {self.bounds}"
            )
        for name in ("vel_mean", "vel_std", "acc_mean", "acc_std"):
            if len(getattr(self, name)) != self.dim:
                raise ValueError(f"GNSMetadata.{name} must have dim = {self.dim} entries, got {getattr(self, name)}")
        for name in ("vel_std", "acc_std"):
            if any(v <= 0 for v in getattr(self, name)):
                raise ValueError(f"GNSMetadata.{name} must be > 0 in every component, got {getattr(self, name)}")
        if self.sequence_length < 1:
            raise ValueError(f"GNSMetadata.sequence_length must be >= 1, got {self.sequence_length}")
        if self.default_connectivity_radius <= 0 or self.dt <= 0:
            raise ValueError(
                f"GNSMetadata.default_connectivity_radius and dt must be > 0, got "
                f"{self.default_connectivity_radius} and {self.dt}"
            )

    def to_json(self) -> str:
        """Serialise; ``None`` fields are omitted."""
        return json.dumps(json_object(self, _REQUIRED + _OPTIONAL), indent=2) + "\n"

    @classmethod
    def from_json(cls, text: str, *, section: str = "train") -> "GNSMetadata":
        """Parse; a gns file split into ``{"train": {...}, "rollout": {...}}`` yields ``section``.

        Raises:
            ValueError: On invalid JSON, unknown keys (listing the valid ones), missing
                keys or invalid values.
        """
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"metadata.json is not valid JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise ValueError(f"metadata.json must hold a JSON object, got {type(data).__name__}")
        if set(data) and set(data) <= {"train", "rollout"}:
            if section not in data:
                raise ValueError(f"metadata.json has sections {sorted(data)}, not {section!r}")
            data = data[section]
        valid = _REQUIRED + _OPTIONAL
        unknown = sorted(set(data) - set(valid))
        if unknown:
            raise ValueError(f"unknown gns metadata key(s) {unknown}; valid keys are {list(valid)}")
        missing = [k for k in _REQUIRED if data.get(k) is None]
        if missing:
            raise ValueError(f"missing gns metadata key(s) {missing}; required are {list(_REQUIRED)}")
        return cls(**{k: v for k, v in data.items() if v is not None})


def gns_metadata(metadata: DatasetMetadata) -> GNSMetadata:
    """The DeepMind/gns view of complete LagrangeBench metadata.

    ``dt`` becomes the frame interval ``dt * write_every``; ``sequence_length`` is taken
    as is (the LagrangeBench writer sets it to the shortest split's T − 1).

    Raises:
        ValueError: If the dataset is periodic (gns has no periodic boundaries) or the
            metadata lacks ``sequence_length`` or statistics.
    """
    if metadata.periodic_box is not None:
        raise ValueError(
            "gns has no periodic boundaries; periodic_boundary_conditions must be all false for a gns export"
        )
    needed = ("sequence_length", "vel_mean", "vel_std", "acc_mean", "acc_std")
    missing = [k for k in needed if getattr(metadata, k) is None]
    if missing:
        raise ValueError(f"metadata lacks {missing}; finalize the dataset (or fill them) first")
    return GNSMetadata(
        bounds=metadata.bounds,
        sequence_length=metadata.sequence_length,
        default_connectivity_radius=metadata.default_connectivity_radius,
        dim=metadata.dim,
        dt=metadata.frame_dt,
        vel_mean=metadata.vel_mean,
        vel_std=metadata.vel_std,
        acc_mean=metadata.acc_mean,
        acc_std=metadata.acc_std,
    )


def write_gns_metadata(directory: str | os.PathLike[str], metadata: GNSMetadata) -> Path:
    """Write ``<directory>/metadata.json`` (DeepMind keys) atomically and return its path."""
    path = Path(directory) / METADATA_FILENAME
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, metadata.to_json())
    return path


def read_gns_metadata(directory: str | os.PathLike[str], *, section: str = "train") -> GNSMetadata:
    """Read ``<directory>/metadata.json`` as gns metadata."""
    return GNSMetadata.from_json((Path(directory) / METADATA_FILENAME).read_text(encoding="utf-8"), section=section)
