"""One writer per output: a lock file beside it, ``<out>.lock``, holding the writer's process id.

The lock is an ``fcntl.flock`` on that file, so the kernel releases it when its holder ends in any
way (``kill -9`` included): a lock file left behind by a dead run is taken over by the next one
without asking. The process id in it is only there to name the holder in the refusal.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no advisory locks, outputs go unguarded
    fcntl = None  # type: ignore[assignment]

__all__ = ["OutputLocked", "lock_path", "output_lock"]


class OutputLocked(ValueError):
    """Another live process holds the lock of this output; ``pid`` is its process id (``None``: not yet written)."""

    def __init__(self, path: Path, pid: int | None) -> None:
        self.path = Path(path)
        self.pid = pid
        holder = f"pid {pid}" if pid is not None else "its pid not yet written"
        super().__init__(f"{path} is locked by another run ({holder}); wait for it to end or write elsewhere")


def lock_path(out: str | os.PathLike[str]) -> Path:
    """The lock file of the output ``out``: ``<out>.lock`` beside it."""
    out = Path(out)
    return out.with_name(f"{out.name}.lock")


def _holder(fd: int) -> int | None:
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 64).decode("ascii", "replace").strip()
    return int(text) if text.isdigit() else None


@contextlib.contextmanager
def output_lock(out: str | os.PathLike[str]) -> Iterator[Path]:
    """Hold the lock of ``out`` for the ``with`` block (its folder must exist); removed at the end.

    Raises:
        OutputLocked: a live process holds it (nothing is waited for).
    """
    path = lock_path(out)
    if fcntl is None:  # pragma: no cover
        yield path
        return
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _holder(fd)
            os.close(fd)
            raise OutputLocked(Path(out), pid) from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        # The holder removed the file between our open and our lock: the lock is on a file nobody
        # else will open again; take the one the path names now.
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode("ascii"))
        yield path
    finally:
        # Unlinked while still locked: a process that opened it meanwhile finds it replaced (above).
        path.unlink(missing_ok=True)
        os.close(fd)
