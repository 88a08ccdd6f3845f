"""The one HDF5 writing path of trajectories: frames appended to a file under a partial name.

Run files (:mod:`torchsph.io.runfile`) and dataset trajectory files (``torchsph.datasets.bulk``)
both stream through :class:`FrameStore`: resizable datasets with the frame axis first, one frame
per compressed chunk (large frames split along the particle axis), flushed after every frame, in
``<path>.partial`` beside the target; :meth:`FrameStore.commit` moves the finished file onto the
target atomically (``torchsph.trajectory.atomic.commit_temporary``). Appending a frame writes new
chunks only: a chunk shared by several frames would be rewritten, compressed, at every append, and
a process killed during that write would damage frames already flushed. The partial file has a
stable name, so an interrupted writer can continue it (:meth:`FrameStore.reopen`).

A failed write: HDF5 cannot survive one (its superblock already points past the end of the file,
which then no longer opens, and the next close of the file may crash the process). So before each
frame (and before the commit) the room it needs is reserved and released
(``torchsph.trajectory.atomic.reserve_space``): a full disk is found before HDF5 writes anything, the
partial file stays as last flushed, and :class:`WriteError` says so (the caller keeps it for a
resume). Should HDF5 fail all the same, the file is detached from its descriptor before it is
closed (nothing more reaches the disk, nothing crashes) and, damaged, removed.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
from pathlib import Path
from typing import Any, Iterator, Mapping

import h5py
import numpy as np

from torchsph.trajectory.atomic import NO_ROOM, WriteError, commit_temporary, failure_reason, reserve_space

__all__ = ["FrameStore", "WriteError", "partial_path", "detach_and_close", "new_file"]

logger = logging.getLogger(__name__)

_GZIP_LEVEL = 4
_CHUNK_BYTES_MAX = 1024 * 1024
_SERIES_CHUNK = 1024
#: Room reserved beyond a frame's raw bytes (gzip's worst case adds well under 1 %): chunk headers, index
#: nodes and heap growth of one append.
_RESERVE_MARGIN = 16 * 1024


def _vfd_handle(file: h5py.File) -> int | None:
    """The POSIX file descriptor under ``file`` (the default driver), else ``None``."""
    try:
        handle = file.id.get_vfd_handle()
    except Exception:  # noqa: BLE001 - another driver, or a file HDF5 has given up on
        return None
    return handle if isinstance(handle, int) and os.name == "posix" else None


def detach_and_close(file: h5py.File) -> None:
    """Close ``file`` without writing anything more to it: its descriptor is pointed at ``os.devnull``
    first, so HDF5's last flush goes nowhere. For a file that is to be deleted, or that a failed write
    has damaged (closing that one normally may crash the process)."""
    handle = _vfd_handle(file)
    if handle is not None:
        null = os.open(os.devnull, os.O_RDWR)
        try:
            os.dup2(null, handle)
        finally:
            os.close(null)
    try:
        file.close()
    except Exception:  # noqa: BLE001 - nothing of it reaches the disk any more
        logger.debug("closing a detached HDF5 file failed", exc_info=True)


def partial_path(path: str | os.PathLike[str]) -> Path:
    """Where a :class:`FrameStore` streams the file ``path`` until it is complete: ``<path>.partial``."""
    path = Path(path)
    return path.with_name(f"{path.name}.partial")


@contextlib.contextmanager
def new_file(path: str | os.PathLike[str], *, reserve: int = 0,
             name: str | os.PathLike[str] | None = None) -> Iterator[h5py.File]:
    """A new HDF5 file at ``path`` written in the block, for a file built whole (e.g. a temporary sibling
    that is then committed): ``reserve`` bytes are checked to fit on the disk first, and on an
    exception in the block the file is closed without a last flush (``detach_and_close``). ``name``:
    the file in messages (the target a temporary is built for), default ``path``.

    Raises:
        WriteError: no room for ``reserve`` bytes (nothing written), or HDF5 failed to write.
    """
    path = Path(path)
    name = path if name is None else name
    try:
        with open(path, "wb") as fh:
            reserve_space(fh.fileno(), int(reserve) + int(reserve) // 64 + _RESERVE_MARGIN)
    except OSError as exc:
        reason, number = failure_reason(exc)
        raise WriteError(f"could not write {name}: {reason}", number) from exc
    file = h5py.File(path, "w")
    try:
        yield file
        file.flush()
    except BaseException as exc:
        detach_and_close(file)
        if isinstance(exc, Exception) and not isinstance(exc, (ValueError, WriteError)):
            reason, number = failure_reason(exc)
            raise WriteError(f"could not write {name}: {reason}", number) from exc
        raise
    file.close()


class FrameStore:
    """An HDF5 file being written frame by frame under ``partial_path(path)``.

    Use :meth:`create` or :meth:`reopen`; declare the per-frame datasets with :meth:`add_series`
    (one value per frame) and :meth:`add_field` (an array per frame), write other datasets and
    attributes through :attr:`file`, then :meth:`append` frames and end with :meth:`commit`,
    :meth:`suspend` (keep the partial file) or :meth:`abort` (delete it).
    """

    def __init__(self, path: Path, file: h5py.File, num_frames: int, group: str | None = None) -> None:
        self.path = Path(path)
        self.tmp_path = partial_path(self.path)
        self._file: h5py.File | None = file
        self._group = group
        self._num_frames = num_frames
        self._closed = False
        # Per-frame datasets by name, looked up once: h5py resolves a name afresh on every lookup.
        self._datasets: dict[str, h5py.Dataset] = {}

    @classmethod
    def create(cls, path: str | os.PathLike[str], *, base: str | os.PathLike[str] | None = None,
               group: str | None = None) -> "FrameStore":
        """A new partial file (an earlier one at that name is replaced).

        Args:
            path: the target.
            base: start from a byte copy of this file (e.g. the target itself, to add a group to it).
            group: write the per-frame datasets into this new group instead of the root.
        """
        partial = partial_path(path)
        try:
            if base is not None:
                shutil.copyfile(base, partial)
            file = h5py.File(partial, "a" if base is not None else "w")
        except OSError as exc:
            reason, number = failure_reason(exc)
            if number not in NO_ROOM:  # e.g. locked by another writer: its file is not ours to delete
                raise
            partial.unlink(missing_ok=True)  # a full disk during the copy, or no room for the superblock
            raise WriteError(f"could not write {partial}: {reason}", number) from exc
        try:
            if group is not None:
                file.create_group(group)
        except BaseException:
            detach_and_close(file)
            partial.unlink(missing_ok=True)
            raise
        return cls(Path(path), file, 0, group)

    @classmethod
    def reopen(cls, path: str | os.PathLike[str], *, what: str = "file") -> "FrameStore":
        """The partial file of an interrupted writer, open for appending; call :meth:`keep` next.

        Raises:
            FileNotFoundError: there is no partial file.
            ValueError: it cannot be opened (damaged).
        """
        partial = partial_path(path)
        if not partial.exists():
            raise FileNotFoundError(f"no partial {what} {partial} to resume")
        try:
            file = h5py.File(partial, "r+")
        except OSError as exc:
            raise ValueError(f"partial {what} {partial} cannot be opened ({exc}); rerun without resuming") from exc
        return cls(Path(path), file, 0)

    @property
    def file(self) -> h5py.File:
        """The open HDF5 file (root group)."""
        if self._closed or self._file is None:
            raise RuntimeError(f"writer for {self.path} is closed")
        return self._file

    @property
    def root(self) -> h5py.Group:
        """The group the per-frame datasets live in (the root unless ``create(group=...)``)."""
        return self.file if self._group is None else self.file[self._group]

    @property
    def num_frames(self) -> int:
        return self._num_frames

    @property
    def closed(self) -> bool:
        return self._closed

    def frames_in_file(self, name: str) -> int:
        """Frames stored in the per-frame dataset ``name`` (after :meth:`reopen`)."""
        return int(self.root[name].shape[0])

    def keep(self, num_frames: int) -> None:
        """Drop every frame after the first ``num_frames`` from each per-frame dataset (those resizable
        along the frame axis) and continue after them."""
        self.reserve(0, "the kept frames")
        try:
            for name, dataset in self.root.items():
                if isinstance(dataset, h5py.Dataset) and dataset.maxshape and dataset.maxshape[0] is None \
                        and dataset.shape[0] > num_frames:
                    dataset.resize(num_frames, axis=0)
            self.file.flush()
        except Exception as exc:  # noqa: BLE001 - HDF5 failed to write
            raise self._damaged(exc, "the kept frames") from exc
        self._num_frames = num_frames

    def add_series(self, name: str, dtype: Any) -> None:
        """A per-frame scalar dataset ``[T]``."""
        self.root.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(_SERIES_CHUNK,))

    def add_field(self, name: str, row_shape: tuple[int, ...], dtype: Any, *, frames_per_chunk: int = 1) -> None:
        """A per-frame array dataset ``[T, *row_shape]`` (``row_shape[0]`` = N), gzip with shuffle, one
        frame per chunk (at most about 1 MiB, split along the particle axis).

        ``frames_per_chunk > 1`` packs small frames together, for files that are committed whole and
        never continued (a crash while a shared chunk is rewritten would damage its earlier frames).
        """
        dtype = np.dtype(dtype)
        n, row = row_shape[0], tuple(row_shape[1:])
        row_bytes = dtype.itemsize * int(np.prod(row, dtype=np.int64))
        rows_per_chunk = max(1, min(n, _CHUNK_BYTES_MAX // max(1, row_bytes)))
        self.root.create_dataset(name, shape=(0, n, *row), maxshape=(None, n, *row), dtype=dtype,
                                 chunks=(max(1, int(frames_per_chunk)), rows_per_chunk, *row), compression="gzip",
                                 compression_opts=_GZIP_LEVEL, shuffle=True)

    def append(self, values: Mapping[str, Any]) -> None:
        """Write one frame: ``values[name]`` goes to row ``num_frames`` of the per-frame dataset ``name``;
        then flush."""
        t = self._num_frames
        arrays = {name: np.asarray(value) for name, value in values.items()}
        datasets = [self._dataset(name) for name in arrays]
        self.reserve(sum(a.nbytes for a in arrays.values()), f"frame {t}")
        try:
            for dataset in datasets:
                dataset.resize(t + 1, axis=0)
            for dataset, value in zip(datasets, arrays.values()):
                dataset[t] = value
            self.file.flush()
        except Exception as exc:  # HDF5 failed midway; a KeyboardInterrupt lands between its calls
            raise self._damaged(exc, f"frame {t}") from exc
        self._num_frames = t + 1

    def _dataset(self, name: str) -> h5py.Dataset:
        """The per-frame dataset ``name`` of the open file."""
        root = self.root  # raises once the writer is closed
        dataset = self._datasets.get(name)
        if dataset is None:
            dataset = self._datasets[name] = root[name]
        return dataset

    def flush(self, what: str = "the file") -> None:
        """Flush what was written through :attr:`file` (after :meth:`reserve` for it).

        Raises:
            WriteError: HDF5 failed to write; the partial file is removed (damaged).
        """
        try:
            self.file.flush()
        except Exception as exc:  # noqa: BLE001 - HDF5 failed to write
            raise self._damaged(exc, what) from exc

    def reserve(self, nbytes: int, what: str = "the file") -> None:
        """Check that ``nbytes`` (plus a margin for HDF5's own structures) fit on the disk before they are
        written, writing nothing.

        Raises:
            WriteError: no room (full disk, quota, file size limit); the file is as last flushed.
        """
        handle = _vfd_handle(self.file)
        if handle is None:
            return
        try:
            reserve_space(handle, int(nbytes) + int(nbytes) // 64 + _RESERVE_MARGIN)
        except OSError as exc:
            reason, number = failure_reason(exc)
            raise WriteError(f"could not write {what} to {self.tmp_path}: {reason}", number) from exc

    def _damaged(self, exc: BaseException, what: str) -> WriteError:
        """After HDF5 itself failed to write: close the file without touching the disk, delete it (it no
        longer opens as written), and the error saying so."""
        reason, number = failure_reason(exc)
        if self._file is not None:
            detach_and_close(self._file)
            self._file = None
        self._closed = True
        with contextlib.suppress(OSError):
            os.remove(self.tmp_path)
        return WriteError(f"could not write {what} to {self.tmp_path}: {reason}; the partial file was "
                          f"damaged by the failed write and is removed", number)

    def sync(self) -> None:
        """Flush and ``fsync``: the frames appended so far survive a crash of the machine."""
        f = self.file
        try:
            f.flush()
        except Exception as exc:  # noqa: BLE001 - nothing is dirty after append's flush, yet HDF5 failed
            raise self._damaged(exc, "the frames") from exc
        handle = f.id.get_vfd_handle()
        if isinstance(handle, int):  # the POSIX driver's file descriptor; other drivers: flush only
            try:
                os.fsync(handle)
            except OSError as exc:
                reason, number = failure_reason(exc)
                raise WriteError(f"could not make {self.tmp_path} durable: {reason}", number) from exc

    def suspend(self) -> None:
        """Close the file but keep the partial file for :meth:`reopen`; the target is untouched.

        Nothing more is written: the file stays as last flushed (after the last complete frame),
        which is what a resume continues; a half-appended frame or attributes set since are dropped
        (a resume drops the frames after its checkpoint anyway), and a disk with no room cannot fail
        the close.
        """
        if self._closed:
            return
        if self._file is not None:
            detach_and_close(self._file)
            self._file = None
        self._closed = True

    def refuse(self) -> None:
        """Close a reopened file that is not to be continued, keeping it as it is (nothing more is written)."""
        if self._file is not None:
            detach_and_close(self._file)
            self._file = None
        self._closed = True

    def commit(self) -> None:
        """Close the file and move it onto the target atomically.

        Raises:
            WriteError: no room for the last changes (the file is left open, as last flushed) or HDF5
                failed to write them (the partial file is removed).
            OSError: the rename failed; the complete partial file is then left in place (and logged).
        """
        if self._closed:
            return
        # The attributes set since the last frame: room first, then a flush whose failure is a damaged
        # file; a KeyboardInterrupt leaves the file open for the caller (suspend keeps it as last flushed).
        self.reserve(0, "the file's last changes")
        self.flush("the file's last changes")
        try:
            self.file.close()
        except BaseException:
            self.abort()
            raise
        self._file = None
        self._closed = True
        try:
            commit_temporary(self.tmp_path, self.path)
        except OSError:
            logger.error("could not move %s onto %s; the complete file is left at the temporary path",
                         self.tmp_path, self.path)
            raise

    def abort(self) -> None:
        """Close and delete the partial file; the target is untouched. Safe to call more than once."""
        if self._file is not None:
            detach_and_close(self._file)  # a file about to be deleted gets no last flush
            self._file = None
        if not self._closed:
            try:
                os.remove(self.tmp_path)
            except FileNotFoundError:
                pass
            except OSError:
                logger.warning("could not remove temporary file %s", self.tmp_path, exc_info=True)
        self._closed = True
