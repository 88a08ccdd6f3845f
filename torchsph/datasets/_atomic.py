"""Atomic file replacement: the one way dataset files reach their final path.

Every writer in :mod:`torchsph.datasets` builds the new file under a temporary
name in the *same directory* (so the final :func:`os.replace` is a rename on one
filesystem, which POSIX and Windows perform atomically), flushes it to disk with
:func:`os.fsync`, renames it onto the target and finally fsyncs the directory so
the rename itself survives a power cut.  A crash at any point therefore leaves at
the target either the complete old file or the complete new one, never a mix.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

from torchsph.io.atomic import fsync_path as _fsync_directory

__all__ = ["temporary_sibling", "commit_temporary", "building", "atomic_write_text"]


def temporary_sibling(target: Path) -> Path:
    """Return the temporary path used while ``target`` is being rebuilt.

    The name starts with a dot and carries the process id, so two processes never
    share a temporary file and a leftover (from a killed process) is recognisable:
    ``.train.h5.tmp-1234`` can be deleted by hand, it never holds the only copy of
    finished data.
    """
    return target.with_name(f".{target.name}.tmp-{os.getpid()}")


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as fh:
        os.fsync(fh.fileno())


def commit_temporary(temporary: Path, target: Path) -> None:
    """fsync ``temporary``, rename it onto ``target`` and fsync the directory."""
    _fsync_file(temporary)
    os.replace(temporary, target)
    _fsync_directory(target.parent)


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


def atomic_write_text(target: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``target`` atomically."""
    with building(target) as temporary:
        with open(temporary, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
