"""The one interface every trajectory writer implements: frames in, one committed file out."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from torchsph.trajectory.frame import Frame

__all__ = ["FrameWriter"]


@runtime_checkable
class FrameWriter(Protocol):
    """Frames stream in one at a time; nothing reaches the target path before ``close``.

    Implemented by the run file (``torchsph.io.RunFileWriter``) and the dataset writers
    (``torchsph.datasets``): a caller that only needs to store a trajectory is written once against
    this protocol. A writer holds O(1) frames: each ``append`` stores its frame before returning.

    ``append(frame)`` stores one frame (rows in ``particle_id`` order) or raises ``ValueError``
    naming what is wrong; ``sync()`` makes the frames appended so far survive a crash of the machine
    (a resume continues after them); ``close()`` commits the file atomically; ``abort()`` discards it
    and leaves the target untouched; ``num_frames`` counts the frames appended.
    """

    @property
    def num_frames(self) -> int: ...

    def append(self, frame: Frame) -> None: ...

    def sync(self) -> None: ...

    def close(self) -> None: ...

    def abort(self) -> None: ...
