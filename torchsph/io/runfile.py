"""Run files: the HDF5 record of one simulation, written atomically.

Layout (all at the HDF5 root)::

    time           [T]        float64   simulated time of each frame [s]
    step           [T]        int64     solver step of each frame
    position       [T, N, d]  float32*  particle positions [m]
    velocity       [T, N, d]  float32*  particle velocities [m/s]
    pressure       [T, N]     float32*  pressure [Pa]
    density        [T, N]     float32*  density [kg/m^3]
    particle_type  [N]        int64     0 = fluid, anything else = boundary/wall

    attrs: config            JSON string of the full resolved config
           torchsph_version  package version that wrote the file
           dim               spatial dimension d
           num_particles     N
           summary           optional JSON string, set at close

``*`` float32 by default, float64 on request.  Rows are in ``particle_id``
order in every frame.

Atomicity: :class:`RunFileWriter` streams frames into ``<path>.partial``
in the same directory and only :meth:`RunFileWriter.close` moves it onto
``path`` with :func:`os.replace` (atomic on POSIX and Windows when both are
on one filesystem).  A crash or exception therefore leaves at ``path``
either the complete old file or nothing, never a partial file.  The partial
file has a stable name and holds every frame flushed so far, so an
interrupted run can continue it (:meth:`RunFileWriter.reopen`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import h5py
import numpy as np
import torch
from torch import Tensor

from torchsph._version import __version__
from torchsph.io.h5frames import FrameStore, partial_path
from torchsph.trajectory import Frame, SimulationError

__all__ = ["Frame", "RunFile", "RunFileFrames", "RunFileWriter", "partial_path", "read_run_file"]

logger = logging.getLogger(__name__)

#: Fields stored per frame with the float storage dtype, with their rank per frame.
_FIELD_NDIM: dict[str, int] = {"position": 2, "velocity": 2, "pressure": 1, "density": 1}


@dataclass(frozen=True, eq=False)
class RunFile:
    """A run file read back into memory (see :func:`read_run_file`).

    Attributes:
        time: Frame times [T] float64 in [s].
        position: Positions [T, N, d] in [m].
        velocity: Velocities [T, N, d] in [m/s].
        pressure: Pressure [T, N] in [Pa].
        density: Density [T, N] in [kg/m^3].
        particle_type: Particle types [N] int64 (0 = fluid).
        config: The full resolved config the run was made with.
        summary: Optional run summary set by the writer, else ``None``.
        step: Solver step of each frame [T] int64, or ``None`` for files
            written without it.
    """

    time: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    pressure: np.ndarray
    density: np.ndarray
    particle_type: np.ndarray
    config: dict
    summary: dict | None
    step: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        """Number of frames T."""
        return int(self.time.shape[0])

    @property
    def num_particles(self) -> int:
        """Number of particles N."""
        return int(self.particle_type.shape[0])

    @property
    def dim(self) -> int:
        """Spatial dimension d."""
        return int(self.position.shape[2])

    def frame(self, index: int) -> Frame:
        """Return frame ``index`` (negative indices count from the end) as tensors.

        Args:
            index: Frame index in ``[-T, T)``.

        Returns:
            The :class:`Frame`, fields as CPU tensors of the stored dtype.

        Raises:
            IndexError: If ``index`` is out of range.
        """
        t = self.num_frames
        if not -t <= index < t:
            raise IndexError(f"frame index {index} out of range for a run file with {t} frames")
        step = int(self.step[index]) if self.step is not None else -1
        return Frame(
            time=float(self.time[index]),
            step=step,
            position=torch.from_numpy(np.array(self.position[index])),
            velocity=torch.from_numpy(np.array(self.velocity[index])),
            pressure=torch.from_numpy(np.array(self.pressure[index])),
            density=torch.from_numpy(np.array(self.density[index])),
        )


def _json_default(obj: Any) -> Any:
    """Convert the non-JSON types a resolved config may hold."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Tensor):
        return obj.detach().cpu().tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def _to_json(obj: dict, what: str) -> str:
    if not isinstance(obj, dict):
        raise TypeError(f"{what} must be a dict, got {type(obj).__name__}")
    try:
        return json.dumps(obj, sort_keys=True, default=_json_default, allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not JSON serialisable: {exc}") from exc


def _as_numpy(value: Any) -> np.ndarray:
    if isinstance(value, Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


class RunFileFrames(Sequence):
    """The frames of a run file as a sequence that reads each frame from the file when asked.

    Holds no frame: iterating over a long run keeps one frame in memory at a time (metrics and
    pictures of a streamed run are computed this way). Indexing accepts negative indices.

    Args:
        source: a run file path, or an open ``h5py.File`` (e.g. a writer's partial file, which must
            stay open while the view is used).
        num_frames: frames to expose (default: all in the file).
        like: convert the fields to this tensor's dtype and device (default: the storage dtype, CPU).
    """

    def __init__(self, source: str | os.PathLike[str] | h5py.File, *, num_frames: int | None = None,
                 like: Tensor | None = None) -> None:
        self._source = source
        self._like = like
        if num_frames is None:
            with self._open() as f:
                num_frames = int(f["time"].shape[0])
        self._num_frames = int(num_frames)

    @contextlib.contextmanager
    def _open(self) -> Iterator[h5py.File]:
        if isinstance(self._source, h5py.File):
            yield self._source
        else:
            with h5py.File(self._source, "r") as f:
                yield f

    def __len__(self) -> int:
        return self._num_frames

    @staticmethod
    def _datasets(f: h5py.File) -> dict[str, h5py.Dataset]:
        """The per-frame datasets by name, looked up once (h5py resolves a name afresh on every lookup)."""
        return {name: f[name] for name in (*_FIELD_NDIM, "time", "step") if name in f}

    def _read(self, datasets: dict[str, h5py.Dataset], index: int) -> Frame:
        fields = {name: torch.from_numpy(np.asarray(datasets[name][index])) for name in _FIELD_NDIM}
        if self._like is not None:
            fields = {name: value.to(self._like) for name, value in fields.items()}
        step = int(datasets["step"][index]) if "step" in datasets else -1
        return Frame(time=float(datasets["time"][index]), step=step, **fields)

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(self._num_frames))]
        t = self._num_frames
        if not -t <= index < t:
            raise IndexError(f"frame index {index} out of range for a run file with {t} frames")
        with self._open() as f:
            return self._read(self._datasets(f), index % t)

    def __iter__(self) -> Iterator[Frame]:
        with self._open() as f:
            datasets = self._datasets(f)
            for index in range(self._num_frames):
                yield self._read(datasets, index)


class RunFileWriter:
    """Writes a run file (HDF5, root level), atomically; a ``torchsph.trajectory.FrameWriter``.

    Datasets: ``time`` [T] float64, ``step`` [T] int64, ``position`` and
    ``velocity`` [T, N, d], ``pressure`` and ``density`` [T, N] (float32 by
    default, or float64), ``particle_type`` [N] int64; root attributes
    ``config`` (JSON string of the full resolved config),
    ``torchsph_version``, ``dim``, ``num_particles`` and, if
    :meth:`set_summary` was called, ``summary`` (JSON string, written at
    close).

    Frames stream into ``<path>.partial`` in the same directory through
    :class:`torchsph.io.h5frames.FrameStore` (one frame per gzip chunk,
    flushed after every frame; an earlier partial file there is replaced);
    :meth:`close` renames it onto ``path`` atomically.  A crash or exception
    leaves at ``path`` either the complete old file or none, never a partial
    one.  :meth:`abort` deletes the partial file, :meth:`suspend` keeps it for
    :meth:`reopen`.  As a context manager, an exception in the ``with`` block
    removes the partial file and writes nothing at ``path``; a clean exit
    calls :meth:`close`.

    Args:
        path: Target file path; its directory must exist.
        particle_type: Particle types [N], integer (0 = fluid).
        config: Full resolved config; must be JSON serialisable (numpy
            scalars/arrays, tensors and paths are converted).
        dtype: Storage dtype of the float fields, ``np.float32`` or
            ``np.float64``.

    Raises:
        ValueError: If ``particle_type`` is not a 1-D integer array, the
            config is not JSON serialisable or ``dtype`` is not float32/64.
        TypeError: If ``config`` is not a dict.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        particle_type: Tensor,
        config: dict,
        dtype: Any = np.float32,
    ) -> None:
        self._setup(path, particle_type, dtype)
        config_json = _to_json(config, "config")
        if self.tmp_path.exists():
            logger.info("replacing the partial run file %s left by an earlier, unfinished run", self.tmp_path)
        self._store = FrameStore.create(self.path)
        try:
            self._store.reserve(len(config_json) + self._particle_type.nbytes, "the run file's header")
            f = self._store.file
            f.attrs["config"] = config_json
            f.attrs["torchsph_version"] = __version__
            f.attrs["num_particles"] = self._n
            f.create_dataset("particle_type", data=self._particle_type)
            self._store.add_series("time", np.float64)
            self._store.add_series("step", np.int64)
            self._store.flush("the run file's header")
        except BaseException:
            self.abort()
            raise
        logger.debug("writing run file %s via %s (N=%d, %s)", self.path, self.tmp_path, self._n, self._dtype)

    def _setup(self, path: str | os.PathLike[str], particle_type: Tensor, dtype: Any) -> None:
        self.path = Path(path)
        self.tmp_path = partial_path(self.path)

        self._dtype = np.dtype(dtype)
        if self._dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"dtype must be float32 or float64, got {self._dtype}")

        ptype = _as_numpy(particle_type)
        if ptype.ndim != 1:
            raise ValueError(f"particle_type must have shape [N], got {tuple(ptype.shape)}")
        if not (np.issubdtype(ptype.dtype, np.integer) or np.issubdtype(ptype.dtype, np.bool_)):
            raise ValueError(f"particle_type must be an integer array, got dtype {ptype.dtype}")
        self._particle_type = ptype.astype(np.int64)
        self._n = int(ptype.shape[0])

        self._summary_json: str | None = None
        self._dim: int | None = None
        self._store: FrameStore | None = None

    @classmethod
    def reopen(
        cls,
        path: str | os.PathLike[str],
        *,
        particle_type: Tensor,
        config: dict,
        num_frames: int,
    ) -> RunFileWriter:
        """Continue the partial file ``<path>.partial`` of an interrupted run after frame ``num_frames - 1``.

        Frames beyond the first ``num_frames`` (written after the run's last
        checkpoint) are dropped.  The storage dtype is the file's.

        Args:
            path: Target file path, as given to the writer that was interrupted.
            particle_type: Particle types [N] of the run being continued.
            config: Full resolved config of the run being continued; must
                equal the one stored in the partial file.
            num_frames: Frames to keep, in ``[0, frames in the file]``.

        Raises:
            FileNotFoundError: If there is no partial file.
            ValueError: If the partial file is not a readable run file, was
                written with another config (the message names the keys that
                differ) or other particle types, or holds fewer than
                ``num_frames`` frames.
        """
        writer = cls.__new__(cls)
        writer._setup(path, particle_type, np.float32)
        partial = writer.tmp_path
        store = FrameStore.reopen(writer.path, what="run file")
        try:
            f = store.file
            if "config" not in f.attrs or "time" not in f or "particle_type" not in f:
                raise ValueError(f"{partial} is not a torchsph run file (no config, time or particle_type)")
            stored = json.loads(_attr_str(f.attrs["config"]))
            wanted = json.loads(_to_json(config, "config"))
            if stored != wanted:
                raise ValueError(f"the partial run file {partial} was written with another config "
                                 f"({_config_difference(stored, wanted)}); rerun without resuming to start over, "
                                 f"or resume with the config it was started with")
            if not np.array_equal(np.asarray(f["particle_type"][()]), writer._particle_type):
                raise ValueError(f"the partial run file {partial} holds other particle types than this run")
            have = store.frames_in_file("time")
            if not 0 <= num_frames <= have:
                raise ValueError(f"num_frames must be in [0, {have}] (the frames in {partial}), got {num_frames}")
            if "position" in f:
                writer._dtype = np.dtype(f["position"].dtype)
                writer._dim = int(f["position"].shape[2])
            if have > num_frames:
                logger.info("dropping %d frame(s) of %s written after the last checkpoint", have - num_frames,
                            partial)
            store.keep(num_frames)
        except BaseException:
            store.refuse()  # never delete the partial file of a refused resume
            raise
        writer._store = store
        logger.info("continuing run file %s after frame %d (%s)", writer.path, num_frames, partial)
        return writer

    # ------------------------------------------------------------------ API

    @property
    def num_frames(self) -> int:
        """Number of frames appended so far."""
        return 0 if self._store is None else self._store.num_frames

    def append(self, frame: Frame) -> None:
        """Validate and append one frame, then flush it to the temporary file.

        The first frame fixes ``d``; every frame must have ``position`` and
        ``velocity`` of shape [N, d] and ``pressure`` and ``density`` of
        shape [N], with N = ``len(particle_type)``.  Nothing is written for
        a rejected frame.

        Args:
            frame: The frame to store.

        Raises:
            ValueError: On a wrong shape or a non-finite time.
            SimulationError: On a non-finite field value (also after conversion
                to the storage dtype): a blow-up; the message names the field,
                the step and the frame time.
            WriteError: The disk had no room for the frame (the partial file is
                as after the previous frame) or HDF5 failed to write it (the
                partial file is removed); an ``OSError``.
            RuntimeError: If the writer is closed.
        """
        self._check_open()
        time = float(frame.time)
        step = int(frame.step)
        if not math.isfinite(time):
            raise ValueError(f"frame at step {step}: field 'time' is non-finite ({time!r})")

        arrays: dict[str, np.ndarray] = {}
        dim = self._dim
        for name, ndim in _FIELD_NDIM.items():
            arr = _as_numpy(getattr(frame, name))
            if arr.ndim != ndim or arr.shape[0] != self._n:
                want = "[N, d]" if ndim == 2 else "[N]"
                raise ValueError(
                    f"frame at t={time:.6g} s: field '{name}' must have shape {want} with N={self._n}, "
                    f"got {tuple(arr.shape)}"
                )
            if ndim == 2:
                if dim is None:
                    if arr.shape[1] < 1:
                        raise ValueError(f"frame at t={time:.6g} s: field '{name}' has d=0")
                    dim = int(arr.shape[1])
                elif arr.shape[1] != dim:
                    raise ValueError(
                        f"frame at t={time:.6g} s: field '{name}' must have shape [N, d]=({self._n}, {dim}), "
                        f"got {tuple(arr.shape)}"
                    )
            if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
                raise ValueError(f"frame at t={time:.6g} s: field '{name}' has unsupported dtype {arr.dtype}")
            with np.errstate(over="ignore", invalid="ignore"):
                stored = arr.astype(self._dtype, copy=False)
            finite = np.isfinite(stored)
            if not finite.all():
                bad = int(finite.size - np.count_nonzero(finite))
                # A blow-up (finite in the run's dtype, perhaps, but not in the file's): reported as one,
                # so the run discards its partial file instead of keeping it to resume.
                raise SimulationError(step, time, f"field '{name}' has {bad} non-finite value(s) as {self._dtype}; "
                                      "refusing to write a blown-up state")
            arrays[name] = stored

        assert dim is not None
        assert self._store is not None
        if self._dim is None:
            try:
                for name, ndim in _FIELD_NDIM.items():
                    self._store.add_field(name, (self._n, dim) if ndim == 2 else (self._n,), self._dtype)
                self._store.file.attrs["dim"] = dim
            except Exception:
                logger.error("declaring the fields of %s failed; discarding the run file", self.tmp_path)
                self.abort()
                raise
            self._dim = dim
        # A WriteError leaves the partial file as it was after the last frame (no room for this one:
        # the caller may keep it for a resume) or removes it (HDF5 failed midway). A KeyboardInterrupt
        # or SystemExit mid-write is an interruption: the caller decides between abort() and suspend()
        # (a resume drops the half-written frame).
        self._store.append({"time": time, "step": step, **arrays})

    def read_frames(self) -> list[Frame]:
        """The frames in the file so far, as CPU tensors of the storage dtype (e.g. after :meth:`reopen`).

        Raises:
            RuntimeError: If the writer is closed.
        """
        return list(self.frames())

    def frame(self, index: int) -> Frame:
        """Frame ``index`` as stored (negative indices count from the end), CPU tensors of the storage dtype."""
        return self.frames()[index]

    def last_frame_matches(self, frame: Frame) -> bool:
        """Whether the last frame in the file is ``frame`` at the storage precision (a resume's check:
        appending can rewrite the chunk of the previous frames, and a crash then leaves them damaged)."""
        if self.num_frames == 0:
            return False
        stored = self.frame(-1)
        return stored.time == float(frame.time) and stored.step == int(frame.step) and all(
            torch.equal(getattr(stored, name), getattr(frame, name).detach().cpu().to(getattr(stored, name).dtype))
            for name in _FIELD_NDIM)

    def frames(self, *, like: Tensor | None = None) -> RunFileFrames:
        """The frames appended so far, read back from the file one at a time on access (none kept).

        Args:
            like: convert the fields to this tensor's dtype and device (default: the storage dtype, CPU).

        Raises:
            RuntimeError: If the writer is closed (the view is good only while the writer is open).
        """
        self._check_open()
        assert self._store is not None
        return RunFileFrames(self._store.file, num_frames=self._store.num_frames, like=like)

    def sync(self) -> None:
        """Flush and ``fsync`` the partial file: the frames appended so far survive a crash of the machine.

        Raises:
            RuntimeError: If the writer is closed.
        """
        self._check_open()
        assert self._store is not None
        self._store.sync()

    def suspend(self) -> None:
        """Close the file but keep ``<path>.partial`` for :meth:`reopen` (an interrupted run); ``path`` is untouched.

        Safe to call on a closed writer (it does nothing then).
        """
        if self._store is None or self._store.closed:
            return
        self._store.suspend()
        logger.info("kept the partial run file %s (%d frames)", self.tmp_path, self.num_frames)

    def set_summary(self, summary: dict) -> None:
        """Set the ``summary`` attribute (JSON), written at :meth:`close`.

        Args:
            summary: JSON-serialisable dict; replaces any earlier summary.

        Raises:
            ValueError: If it is not JSON serialisable.
            TypeError: If it is not a dict.
            RuntimeError: If the writer is closed.
        """
        self._check_open()
        self._summary_json = _to_json(summary, "summary")

    def close(self) -> None:
        """Finish the file and move it onto ``path`` atomically.

        Idempotent once it has succeeded.

        Raises:
            ValueError: If no frame was appended (the temporary file is
                removed and nothing is written at ``path``).
            OSError: If the rename fails; the complete temporary file is
                then left in place (and logged) so no data is lost.
        """
        if self._store is None or self._store.closed:
            return
        if self.num_frames == 0:
            self.abort()
            raise ValueError(f"run file {self.path}: no frames appended; nothing written")
        try:
            if self._summary_json is not None:
                self._store.file.attrs["summary"] = self._summary_json
        except BaseException:
            self.abort()
            raise
        self._store.commit()
        logger.info("wrote run file %s (%d frames, N=%d, d=%d)", self.path, self.num_frames, self._n, self._dim)

    def abort(self) -> None:
        """Discard the run: close and delete the temporary file; ``path`` is untouched.

        Safe to call more than once and after a failed :meth:`close`.
        """
        if self._store is not None:
            self._store.abort()

    def __enter__(self) -> RunFileWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            logger.debug("exception inside RunFileWriter block; discarding %s", self.tmp_path)
            self.abort()
        else:
            self.close()

    # ------------------------------------------------------------ internals

    def _check_open(self) -> None:
        if self._store is None or self._store.closed:
            raise RuntimeError(f"run file writer for {self.path} is closed")


def _config_difference(stored: Any, wanted: Any, prefix: str = "") -> str:
    """The keys where two JSON configs differ, e.g. ``solver.cfl: 0.1 in the file, 0.2 now``."""
    if isinstance(stored, dict) and isinstance(wanted, dict):
        parts = []
        for key in sorted(set(stored) | set(wanted)):
            name = f"{prefix}{key}"
            if key not in stored:
                parts.append(f"{name}: absent in the file, {wanted[key]!r} now")
            elif key not in wanted:
                parts.append(f"{name}: {stored[key]!r} in the file, absent now")
            elif stored[key] != wanted[key]:
                parts.append(_config_difference(stored[key], wanted[key], f"{name}."))
        return "; ".join(parts)
    return f"{prefix.rstrip('.')}: {stored!r} in the file, {wanted!r} now"


def read_run_file(path: str | os.PathLike[str], *, frames: slice | None = None) -> RunFile:
    """Read a run file into memory: every frame, or those of ``frames``.

    Args:
        path: A file written by :class:`RunFileWriter`.
        frames: the frames to read, e.g. ``slice(-1, None)`` for the last one only; default all.

    Returns:
        The :class:`RunFile`: ``time`` [T], ``position``/``velocity``
        [T, N, d], ``pressure``/``density`` [T, N] in the stored dtype,
        ``particle_type`` [N] int64, the parsed ``config`` and ``summary``.

    Raises:
        FileNotFoundError: If ``path`` does not exist.
        ValueError: If a required dataset or the ``config`` attribute is
            missing, or the shapes are inconsistent.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"run file not found: {path}")
    with h5py.File(path, "r") as f:
        required = ("time", "particle_type", *_FIELD_NDIM)
        missing = [name for name in required if name not in f]
        if missing or "config" not in f.attrs:
            what = missing + ([] if "config" in f.attrs else ["attr 'config'"])
            raise ValueError(f"{path} is not a torchsph run file (missing {', '.join(what)})")
        pick = slice(None) if frames is None else slice(*frames.indices(int(f["time"].shape[0])))
        data = {name: np.asarray(f[name][()] if name == "particle_type" else f[name][pick]) for name in required}
        step = np.asarray(f["step"][pick], dtype=np.int64) if "step" in f else None
        config = json.loads(_attr_str(f.attrs["config"]))
        summary = json.loads(_attr_str(f.attrs["summary"])) if "summary" in f.attrs else None

    t = data["time"].shape[0]
    n = data["particle_type"].shape[0]
    pos = data["position"]
    if pos.ndim != 3 or pos.shape[:2] != (t, n):
        raise ValueError(f"{path}: position has shape {pos.shape}, expected [T={t}, N={n}, d]")
    expected = {"velocity": pos.shape, "pressure": (t, n), "density": (t, n)}
    for name, shape in expected.items():
        if data[name].shape != shape:
            raise ValueError(f"{path}: {name} has shape {data[name].shape}, expected {shape}")
    return RunFile(
        time=data["time"].astype(np.float64, copy=False),
        position=pos,
        velocity=data["velocity"],
        pressure=data["pressure"],
        density=data["density"],
        particle_type=data["particle_type"].astype(np.int64, copy=False),
        config=config,
        summary=summary,
        step=step,
    )


def _attr_str(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)
