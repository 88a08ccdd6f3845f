"""Counters of a run and the error a blow-up raises."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = ["RunStats", "SimulationError"]


class SimulationError(RuntimeError):
    """The run blew up; the message names the step, the time and the cause."""

    def __init__(self, step: int, time: float, cause: str) -> None:
        super().__init__(f"simulation failed at step {step} (t = {time:.6g} s): {cause}")
        self.step = step
        self.time = time
        self.cause = cause


@dataclass
class RunStats:
    """Counters of a run, filled in while ``simulate`` iterates."""

    steps: int = 0
    rebuilds: int = 0
    frames: int = 0
    wall_time: float = 0.0
    num_particles: int = 0
    min_dt: float = math.inf
    max_dt: float = 0.0
    limiting: dict[str, int] = field(default_factory=dict)
    #: fluid particles taken out of the run over an open tank's walls (``Scene.spill_height``)
    spilled: int = 0

    @property
    def particle_steps_per_second(self) -> float:
        return self.steps * self.num_particles / self.wall_time if self.wall_time > 0 else 0.0
