"""What a run produces, below the integrators and the file formats: frames, counters, the loop
checkpoint, the blow-up error, the writer interface and the atomic commit of finished files.

Nothing here imports ``torchsph.integrate`` or ``torchsph.io``: the loop hands these types out and
the writers in ``torchsph.io`` and ``torchsph.datasets`` take them in.
"""

from __future__ import annotations

from torchsph.trajectory.atomic import atomic_write_text, building, commit_temporary
from torchsph.trajectory.checkpoint import LoopCheckpoint
from torchsph.trajectory.frame import Frame, frame_of
from torchsph.trajectory.stats import RunStats, SimulationError
from torchsph.trajectory.writer import FrameWriter

__all__ = ["Frame", "frame_of", "RunStats", "SimulationError", "LoopCheckpoint", "FrameWriter", "building",
           "commit_temporary", "atomic_write_text"]
