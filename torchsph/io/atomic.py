"""Durable renames: flush a file or a directory to disk (best effort)."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

__all__ = ["fsync_path"]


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
