"""Time integration of x and u: symplectic Euler (the projection step), RK2 (Heun) and RK4.

Every Runge–Kutta stage re-evaluates the whole EISPH chain (predictor, explicit pressure,
correction) at the stage's x and u. Each stage starts from the start-of-step pressure p^n, because
the explicit formula reads the neighbours' previous pressures, and the pressure is combined with
the same weights as the velocity, i.e. ``Dp/Dt = (p^EISPH - p^n) / dt`` is integrated alongside
(as in Hirakawa's EISPH code; ``docs/scheme.md`` §13).
"""

from __future__ import annotations

import dataclasses

from typing import Sequence

from torch import Tensor, nn

from torchsph.backend import where_rows
from torchsph.eisph.step import Acceleration, EISPHStep, StepResult, TimeStep, advance, particle_time_step, time_step_column
from torchsph.neighbours.pairs import NeighbourPairs
from torchsph.particles.state import ParticleState

__all__ = ["Integrator", "SymplecticEuler", "Heun", "RK4", "INTEGRATORS", "integrator_from_name"]


class Integrator(nn.Module):
    """Base class: ``forward(state, pairs, dt) -> StepResult``; wraps an ``EISPHStep``."""

    #: number of EISPH evaluations per step
    stages: int = 1
    #: how far from the start positions a stage evaluates the pairs, in units of ``dt`` times the
    #: particle speed: 0 when every evaluation is at x^n. The run loop keeps pairs within
    #: ``support + 2 * 1.5 * stage_reach * dt * max_speed``; a subclass that does not say is given
    #: the most any stage of an explicit step can reach, a whole step.
    stage_reach: float = 1.0

    def __init__(self, step: EISPHStep) -> None:
        super().__init__()
        self.step = step


class SymplecticEuler(Integrator):
    """The plain projection step: ``u^{n+1} = u^n + dt a(x^n, u^n)``, ``x^{n+1} = x^n + dt u^{n+1}``."""

    stages = 1
    stage_reach = 0.0  # one evaluation, at x^n

    def forward(self, state: ParticleState, pairs: NeighbourPairs, dt: TimeStep) -> StepResult:
        return self.step(state, pairs, dt)


def _stage_state(state: ParticleState, pairs: NeighbourPairs, dt: TimeStep, dx: Tensor, du: Tensor) -> ParticleState:
    """``x + dt dx``, ``u + dt du`` on fluid particles (the tableau's c is in dx, du); pressure stays at p^n."""
    c_dt = time_step_column(particle_time_step(dt, state))
    position = where_rows(state.is_fluid, state.position + c_dt * dx, state.position)
    if pairs.domain is not None:
        position = pairs.domain.wrap(position)
    velocity = where_rows(state.is_fluid, state.velocity + c_dt * du, state.velocity)
    return state.replace(position=position, velocity=velocity)


class _ExplicitRungeKutta(Integrator):
    """An explicit Runge–Kutta method with a lower-triangular tableau of stage offsets.

    Positions and velocities combine the stages with the tableau's weights; a particle shift (Fickian
    shifting) is taken from the first stage, the start of the step, as in the projection step.
    """

    a: Sequence[Sequence[float]] = ()
    b: Sequence[float] = ()

    def forward(self, state: ParticleState, pairs: NeighbourPairs, dt: TimeStep) -> StepResult:
        dx_stages: list[Tensor] = []
        du_stages: list[Tensor] = []
        evaluations: list[Acceleration] = []
        for row in self.a:
            stage = state
            if dx_stages:
                dx = sum(c * k for c, k in zip(row, dx_stages) if c != 0.0)
                du = sum(c * k for c, k in zip(row, du_stages) if c != 0.0)
                stage = _stage_state(state, pairs, dt, dx, du)
            acc = self.step.acceleration(stage, pairs, dt)
            dx_stages.append(stage.velocity)
            du_stages.append(acc.du_dt)
            evaluations.append(acc)
        dx = sum(c * k for c, k in zip(self.b, dx_stages))
        du = sum(c * k for c, k in zip(self.b, du_stages))
        pressure = sum(c * e.pressure for c, e in zip(self.b, evaluations))
        density = sum(c * e.fields.density_star for c, e in zip(self.b, evaluations))
        last = evaluations[-1]
        # The shift (if any) from the start of the step, as in the projection step: the stages'
        # shifts are measured at predicted positions the step does not keep.
        shifted = dataclasses.replace(last, fields=dataclasses.replace(
            last.fields, shift=evaluations[0].fields.shift, shift_velocity=evaluations[0].fields.shift_velocity))
        new_state = advance(state, pairs, dt, du, dx, shifted, pressure=pressure, density=density)
        # Map boundaries and wall contact: undo penetrations (the first evaluation's contact is at the start state).
        new_state = self.step.constrain(new_state, previous=state, contact=evaluations[0].fields.boundary,
                                        pairs=pairs)
        return StepResult(state=new_state, fields=last.fields, dt=dt)


class Heun(_ExplicitRungeKutta):
    """RK2 (Heun): two evaluations, trapezoidal weights."""

    stages = 2
    a = ((), (1.0,))
    b = (0.5, 0.5)


class RK4(_ExplicitRungeKutta):
    """Classical fourth-order Runge–Kutta: four evaluations."""

    stages = 4
    a = ((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0))
    b = (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)


INTEGRATORS: dict[str, type[Integrator]] = {
    "symplectic-euler": SymplecticEuler,
    "rk2": Heun,
    "rk4": RK4,
}


def integrator_from_name(name: str, step: EISPHStep) -> Integrator:
    """``"symplectic-euler"``, ``"rk2"`` (Heun) or ``"rk4"``."""
    try:
        return INTEGRATORS[name](step)
    except KeyError:
        raise ValueError(f"unknown integrator {name!r}; valid: {', '.join(INTEGRATORS)}") from None
