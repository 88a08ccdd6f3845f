"""Atomic file replacement: the one way finished files (run files, checkpoints, datasets, tables) reach
their path.

A writer builds the new file under a temporary name in the *same directory* (so the final
:func:`os.replace` is a rename on one filesystem, which POSIX and Windows perform atomically),
flushes it with :func:`os.fsync`, renames it onto the target and fsyncs the directory so the
rename itself survives a power cut. A crash at any point leaves at the target either the complete
old file or the complete new one, never a mix.
"""

from __future__ import annotations

import contextlib
import errno
import glob
import os
import re
import socket
from pathlib import Path
from typing import Iterator

__all__ = ["fsync_path", "temporary_sibling", "commit_temporary", "building", "atomic_write_text",
           "remove_dead_temporaries", "remove_dead_temporaries_in", "WriteError", "reserve_space",
           "failure_reason"]

#: The errors of a disk that has no room for a write (full, over quota, or over the process's file size limit).
NO_ROOM = (errno.ENOSPC, errno.EFBIG, getattr(errno, "EDQUOT", errno.ENOSPC))


class WriteError(OSError):
    """A file could not be written; ``str()`` is the one-line message for the user (what, where, why, and
    what was kept), ``errno`` the cause's error number when known."""

    def __init__(self, message: str, errno_: int | None = None) -> None:
        super().__init__(message)
        self.errno = errno_


def failure_reason(exc: BaseException) -> tuple[str, int | None]:
    """Why a write failed, in a few words, and its error number: ``("File too large", 27)``.

    HDF5's messages carry the reason inside a long text (``... errno = 27, error message = 'File too
    large', buf = 0x...``); ``OSError`` has it as ``strerror``; anything else is its text on one line.
    """
    number = getattr(exc, "errno", None)
    has_strerror = isinstance(exc, OSError) and bool(exc.strerror) and not isinstance(exc, WriteError)
    text = " ".join(str(exc.strerror if has_strerror else exc).split())
    found = re.search(r"errno = (\d+)", text)
    if number is None and found:
        number = int(found.group(1))
    said = re.search(r"error message = '([^']*)'", text)
    if said:
        return said.group(1), number
    if has_strerror:
        return text, number
    if number is not None:
        return os.strerror(number), number
    return text[:200] or type(exc).__name__, number


def reserve_space(fd: int, nbytes: int) -> None:
    """Check that the file open as ``fd`` can grow by ``nbytes``, leaving it as it was.

    The room is allocated past the end (``posix_fallocate``; where that is missing, the size is
    extended, which finds a size limit but not a full disk) and released again. A writer that cannot
    survive a failed write (HDF5: its superblock then points past the end of the file, and a later
    close may crash the process) calls this first, so a full disk is found before it writes anything.
    Another process filling the disk in between is not covered.

    Raises:
        OSError: ``ENOSPC``, ``EFBIG`` or ``EDQUOT``: there is no room. Other errors of the probe
            (a filesystem without ``fallocate``) are ignored: the write itself then tells.
    """
    size = os.fstat(fd).st_size
    try:
        if hasattr(os, "posix_fallocate"):
            os.posix_fallocate(fd, size, max(1, int(nbytes)))
        else:
            os.ftruncate(fd, size + max(1, int(nbytes)))
    except OSError as exc:
        if exc.errno in NO_ROOM:
            raise
    finally:
        os.ftruncate(fd, size)


def fsync_path(path: str | os.PathLike[str]) -> None:
    """``fsync`` a closed file or a directory, so that a rename onto or inside it survives a crash.

    Best effort: where the platform cannot open the path for it (directories on Windows), skip.
    """
    try:
        fd = os.open(Path(path), os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


def _host() -> str:
    """This machine's name as it appears in temporary names (characters other than ``[A-Za-z0-9._]`` as ``_``)."""
    return re.sub(r"[^A-Za-z0-9._]", "_", socket.gethostname()) or "host"


def temporary_sibling(target: Path) -> Path:
    """Return the temporary path used while ``target`` is being rebuilt.

    The name starts with a dot and carries the host name and the process id, so two processes
    never share a temporary file, also on a filesystem shared by several machines, and a leftover
    (from a killed process) is recognisable: ``.train.h5.tmp-node07-1234`` can be deleted by hand,
    it never holds the only copy of finished data.
    """
    return target.with_name(f".{target.name}.tmp-{_host()}-{os.getpid()}")


def _remove_dead(directory: Path, pattern: str) -> None:
    """Delete the temporaries matching ``pattern`` in ``directory`` whose process of this machine no
    longer runs. Names are ``.<target>.tmp-<host>-<pid>``, or ``...tmp-<pid>`` from older versions
    (taken as this machine's); other machines' temporaries are never judged."""
    host = _host()
    for leftover in Path(directory).glob(pattern):
        owner, _, pid = leftover.name[leftover.name.rindex(".tmp-") + len(".tmp-"):].rpartition("-")
        if (owner in (host, "") and pid.isdigit() and int(pid) != os.getpid() and not _process_alive(int(pid))
                and leftover.is_file()):
            leftover.unlink(missing_ok=True)


def remove_dead_temporaries(target: Path) -> None:
    """Delete the temporary siblings of ``target`` (``temporary_sibling``) whose process no longer runs.

    A process killed between writing a temporary and renaming it leaves the file behind; it never
    holds the only copy of anything (``target`` is the complete old version or absent). Those of
    running processes, this one included, are kept, and so are those of other machines (a shared
    filesystem under a multi-node launch): their processes cannot be checked from here.
    """
    target = Path(target)
    _remove_dead(target.parent, f"{glob.escape(f'.{target.name}.tmp-')}*")


def remove_dead_temporaries_in(directory: Path) -> None:
    """``remove_dead_temporaries`` for every target in ``directory`` (not its subdirectories)."""
    _remove_dead(Path(directory), ".*.tmp-*")


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as fh:
        os.fsync(fh.fileno())


def commit_temporary(temporary: Path, target: Path) -> None:
    """fsync ``temporary``, rename it onto ``target`` and fsync the directory."""
    _fsync_file(temporary)
    os.replace(temporary, target)
    fsync_path(target.parent)


@contextlib.contextmanager
def building(target: Path) -> Iterator[Path]:
    """Context manager yielding a temporary sibling of ``target`` to write into.

    On a clean exit the temporary file is committed onto ``target``; on an
    exception it is removed and ``target`` is left untouched (an ``OSError`` comes out as a
    :class:`WriteError` naming ``target``).
    """
    temporary = temporary_sibling(target)
    try:
        yield temporary
        commit_temporary(temporary, target)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            temporary.unlink()
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            reason, number = failure_reason(exc)
            raise WriteError(f"could not write {target}: {reason}", number) from exc
        raise


def atomic_write_text(target: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``target`` atomically."""
    with building(Path(target)) as temporary:
        with open(temporary, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
