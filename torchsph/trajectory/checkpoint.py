"""The loop checkpoint: what continues a run bitwise as if it had not stopped, and its file."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from torchsph.particles.state import ParticleState
from torchsph.trajectory.atomic import building
from torchsph.trajectory.stats import RunStats

__all__ = ["LoopCheckpoint"]

#: version of the on-disk layout written by ``LoopCheckpoint.save``
_CHECKPOINT_FORMAT = 1
_STATE_TENSORS = ("position", "velocity", "mass", "density", "pressure", "kind", "particle_id")


@dataclass(frozen=True)
class LoopCheckpoint:
    """What ``simulate`` needs to continue a run bitwise as if it had not stopped.

    ``simulate`` hands one out right after each frame has been consumed (written); passing it back
    as ``resume_from`` continues from there. The particles stay in the loop's cell order and the
    neighbour list is rebuilt from exactly the positions it was built at, so the pair lists, the
    rebuild schedule and every later step are the same as in the uninterrupted run.

    Attributes:
        state: the particles at the frame, in the loop's (cell) order, full precision; ``state.time`` [s].
        step: steps taken so far.
        next_frame_time: time of the next frame [s].
        verlet_reference_position: ``[N, d]`` positions [m] the current neighbour list was built at, rows
            as in ``state``; ``None`` before the first build.
        t_end: the run's end time [s]; a resume must ask for the same.
        frame_interval: the run's time between frames [s]; a resume must ask for the same.
        stats: the run's counters so far (``stats.frames`` frames handed out, ``stats.wall_time`` [s]).
        spilled: the fluid taken out of the run over an open tank's walls, frozen where it left; ``None``
            while there is none. ``state`` and ``spilled`` together hold every particle of the scene.
    """

    state: ParticleState
    step: int
    next_frame_time: float
    verlet_reference_position: torch.Tensor | None
    t_end: float
    frame_interval: float
    stats: RunStats
    spilled: ParticleState | None = None

    @property
    def frames(self) -> int:
        """Frames handed out before this checkpoint."""
        return self.stats.frames

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write to ``path`` atomically: a temporary file beside it, fsync, ``os.replace``.

        A crash leaves at ``path`` the complete old checkpoint or the complete new one.
        """
        path = Path(path)
        s = self.state
        payload = {
            "format": _CHECKPOINT_FORMAT,
            "state": _state_payload(s),
            "state_time": float(s.time),
            "state_batch": None if s.batch is None else s.batch.cpu(),
            "step": int(self.step),
            "next_frame_time": float(self.next_frame_time),
            "verlet_reference_position": (None if self.verlet_reference_position is None
                                          else self.verlet_reference_position.detach().cpu()),
            "t_end": float(self.t_end),
            "frame_interval": float(self.frame_interval),
            "stats": dataclasses.asdict(self.stats),
            "spilled": None if self.spilled is None else _state_payload(self.spilled),
        }
        with building(path) as temporary:
            torch.save(payload, temporary)

    @classmethod
    def load(cls, path: str | os.PathLike[str], device: torch.device | str | None = None) -> "LoopCheckpoint":
        """Read a checkpoint written by ``save`` (tensors onto ``device``; default CPU).

        Raises:
            ValueError: the file is not a checkpoint of this format (names the file and what is wrong).
        """
        try:
            payload = torch.load(Path(path), map_location=device or "cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same clear message
            raise ValueError(f"{path}: not a readable torchsph loop checkpoint ({exc})") from exc
        if not isinstance(payload, dict) or payload.get("format") != _CHECKPOINT_FORMAT:
            found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
            raise ValueError(f"{path}: loop checkpoint format must be {_CHECKPOINT_FORMAT}, got {found!r}")
        state = ParticleState(**payload["state"], time=payload["state_time"], batch=payload["state_batch"])
        spilled = payload.get("spilled")  # absent from checkpoints written before spills were taken out
        if spilled is not None:
            spilled = ParticleState(**spilled, time=payload["state_time"])
        return cls(state=state, step=payload["step"], next_frame_time=payload["next_frame_time"],
                   verlet_reference_position=payload["verlet_reference_position"],
                   t_end=payload["t_end"], frame_interval=payload["frame_interval"],
                   stats=RunStats(**payload["stats"]), spilled=spilled)


def _state_payload(state: ParticleState) -> dict[str, torch.Tensor]:
    return {name: getattr(state, name).detach().cpu() for name in _STATE_TENSORS}
