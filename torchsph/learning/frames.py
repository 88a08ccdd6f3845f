"""Frame units: LagrangeBench's "dt = 1 per frame" convention mapped to our SI state.

LagrangeBench (and DeepMind's GNS) learn in frame units: with the frame interval
``Δt_f = metadata["dt"] * metadata["write_every"]`` [s], the velocity is ``v_t = x_t - x_{t-1}``
[m/frame], the target acceleration ``a_t = v_{t+1} - v_t`` [m/frame^2], and a learned step is
semi-implicit Euler in those units, ``v_{t+1} = v_t + a_t``, ``x_{t+1} = x_t + v_{t+1}`` (see
``torchsph.loader.kinematics``). In SI,

.. math::

    u = v / Δt_f \\;[m/s], \\qquad \\dot u = a / Δt_f^2 \\;[m/s^2].

``FrameUnits`` converts; ``PerFrameAcceleration`` wraps a model that predicts per-frame
accelerations as the SI ``learned_acceleration`` of an ``EISPHStep`` (solver-in-the-loop, applied
at every solver substep of a frame); ``FrameStep`` makes such a model a whole step on a
``ParticleState``, one frame per call, so a learned simulator rolls out with ``rollout`` like the
solver does. Positions are metres in both conventions.

References:
    Toshev, Galletti, Fritz, Adami & Adams (2023), LagrangeBench: a Lagrangian fluid mechanics
    benchmarking suite, NeurIPS Datasets and Benchmarks, arXiv:2309.16342; Sanchez-Gonzalez et al.
    (2020), Learning to simulate complex physics with graph networks, ICML, arXiv:2002.09405.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from torch import Tensor, nn

from torchsph.backend import where_rows
from torchsph.neighbours.pairs import NeighbourPairs
from torchsph.particles.state import ParticleState

__all__ = ["FrameUnits", "PerFrameAcceleration", "FrameStep", "FrameStepResult"]


@dataclass(frozen=True)
class FrameUnits:
    """The frame interval and the conversions between frame units and SI.

    Attributes:
        frame_interval: Δt_f [s], the time between two stored frames.
    """

    frame_interval: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.frame_interval) and self.frame_interval > 0):
            raise ValueError(f"FrameUnits.frame_interval must be a finite value > 0, got {self.frame_interval!r}")

    @classmethod
    def from_metadata(cls, dt: float, write_every: int) -> "FrameUnits":
        """From a dataset's ``dt`` (solver step) [s] and ``write_every`` [steps], as LagrangeBench."""
        return cls(float(dt) * int(write_every))

    def velocity_to_si(self, velocity: Tensor) -> Tensor:
        """[m/frame] -> [m/s]."""
        return velocity / self.frame_interval

    def velocity_to_frame(self, velocity: Tensor) -> Tensor:
        """[m/s] -> [m/frame]."""
        return velocity * self.frame_interval

    def acceleration_to_si(self, acceleration: Tensor) -> Tensor:
        """[m/frame^2] -> [m/s^2]."""
        return acceleration / (self.frame_interval * self.frame_interval)

    def acceleration_to_frame(self, acceleration: Tensor) -> Tensor:
        """[m/s^2] -> [m/frame^2]."""
        return acceleration * (self.frame_interval * self.frame_interval)

    def state_to_frame(self, state: ParticleState) -> ParticleState:
        """The state with velocities in [m/frame] (positions and the rest unchanged)."""
        return state.replace(velocity=self.velocity_to_frame(state.velocity))


class PerFrameAcceleration(nn.Module):
    """A per-frame model as an SI ``learned_acceleration``: ``(state, pairs) -> [N, d]`` [m/s^2].

    The wrapped ``model(frame_state, pairs)`` sees the state with velocities in [m/frame] and
    returns accelerations in [m/frame^2]; they are divided by Δt_f^2. Added at every solver substep
    of size dt, it changes the velocity over one frame by ``model output`` [m/frame], as a
    LagrangeBench step would.
    """

    def __init__(self, model: nn.Module, units: FrameUnits) -> None:
        super().__init__()
        self.model = model
        self.units = units

    def forward(self, state: ParticleState, pairs: NeighbourPairs) -> Tensor:
        return self.units.acceleration_to_si(self.model(self.units.state_to_frame(state), pairs))


@dataclass(frozen=True)
class FrameStepResult:
    """The state one frame later and the model's raw output (frame units)."""

    state: ParticleState
    output: Tensor
    dt: float


class FrameStep(nn.Module):
    """A learned simulator in frame units as a step on our SI state: one frame per call.

    ``model(frame_state, pairs) -> [N, d]`` predicts, with ``predicts="acceleration"`` (LagrangeBench,
    GNS), ``a_t`` [m/frame^2], or with ``predicts="velocity"``, ``v_{t+1}`` [m/frame]. Then
    ``v_{t+1} = v_t + a_t`` and ``x_{t+1} = x_t + v_{t+1}`` in frame units, the state's velocity
    becomes ``v_{t+1} / Δt_f`` [m/s] (the backward difference of positions, as stored in our frames),
    walls keep their position and velocity, periodic axes of ``pairs.domain`` wrap, and the time
    advances by Δt_f.

    ``forward(state, pairs, dt=None)``: ``dt``, if given (``rollout`` passes it), must be Δt_f.
    """

    def __init__(self, model: nn.Module, units: FrameUnits, *, predicts: str = "acceleration") -> None:
        super().__init__()
        if predicts not in ("acceleration", "velocity"):
            raise ValueError(f"FrameStep.predicts must be 'acceleration' or 'velocity', got {predicts!r}")
        self.model = model
        self.units = units
        self.predicts = predicts

    def forward(self, state: ParticleState, pairs: NeighbourPairs, dt: float | None = None) -> FrameStepResult:
        interval = self.units.frame_interval
        if dt is not None and abs(dt - interval) > 1e-12 * interval:
            raise ValueError(f"FrameStep advances one frame of {interval!r} s, got dt = {dt!r}")
        frame_state = self.units.state_to_frame(state)
        output = self.model(frame_state, pairs)
        if output.shape != state.position.shape:
            raise ValueError(f"the model must return [N, d] = {list(state.position.shape)}, got {list(output.shape)}")
        velocity = frame_state.velocity + output if self.predicts == "acceleration" else output
        position = where_rows(state.is_fluid, state.position + velocity, state.position)
        if pairs.domain is not None:
            position = pairs.domain.wrap(position)
        velocity_si = where_rows(state.is_fluid, self.units.velocity_to_si(velocity), state.velocity)
        new_state = state.replace(position=position, velocity=velocity_si, time=state.time + interval)
        return FrameStepResult(state=new_state, output=output, dt=interval)
