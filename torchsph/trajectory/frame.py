"""One saved frame of a run: what the loop hands out and every writer takes."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from torchsph.particles.state import ParticleState

__all__ = ["Frame", "frame_of"]


@dataclass(frozen=True, eq=False)
class Frame:
    """One saved frame, rows in ``particle_id`` order.

    Attributes:
        time: Simulated time [s].
        step: Solver step index.
        position: Positions [N, d] in [m].
        velocity: Velocities [N, d] in [m/s].
        pressure: Pressure [N] in [Pa].
        density: Density [N] in [kg/m^3].
    """

    time: float
    step: int
    position: Tensor
    velocity: Tensor
    pressure: Tensor
    density: Tensor


def frame_of(state: ParticleState, spilled: ParticleState | None, step: int) -> Frame:
    """The frame of ``state`` joined with the fluid ``spilled`` out of the run, rows in id order."""
    ordered = (state if spilled is None else state.joined(spilled)).in_id_order()
    return Frame(time=state.time, step=step, position=ordered.position, velocity=ordered.velocity,
                 pressure=ordered.pressure, density=ordered.density)
