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
import glob
import os
import re
import socket
from pathlib import Path
from typing import Iterator

__all__ = ["fsync_path", "temporary_sibling", "commit_temporary", "building", "atomic_write_text",
           "remove_dead_temporaries", "remove_dead_temporaries_in"]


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
    exception it is removed and ``target`` is left untouched.
    """
    temporary = temporary_sibling(target)
    try:
        yield temporary
        commit_temporary(temporary, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            temporary.unlink()
        raise


def atomic_write_text(target: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``target`` atomically."""
    with building(Path(target)) as temporary:
        with open(temporary, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
