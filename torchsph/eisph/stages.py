"""The stages of the EISPH step as ``nn.Module`` s: hookable and replaceable.

``EISPHStep.acceleration`` calls, in order,

1. ``walls``: ``AdamiWalls``, wall pressures and ghost velocities (Adami et al. 2012);
2. ``non_pressure``: ``NonPressureAcceleration``, body force + viscosity [m/s^2];
3. ``learned_acceleration`` (optional): any ``nn.Module`` ``(state, pairs) -> [N, d]`` [m/s^2],
   added to the non-pressure acceleration of the fluid (solver-in-the-loop);
4. ``pressure``: a ``PressureStage``, ``(PressureInputs) -> [N]`` [Pa]; ``ExplicitPressure`` by
   default (Nomeritae et al. 2016);
5. ``pressure_gradient``: ``PressureGradientAcceleration``, ``-∇p / rho`` [m/s^2] (Monaghan 1992).

With map boundaries (``EISPHStep(..., boundaries=...)``) a sixth stage, ``map_boundaries``
(``torchsph.eisph.map_boundaries.MapBoundaryStage``), samples the density / volume maps once before
step 2 and its ``MapContact`` joins the sums of steps 2–5; without them the stage is ``None``.

Every stage is a module attribute of the step, so ``register_forward_hook`` works on each, and
each stage's output is what the step uses (a hook that returns a value replaces the output, as
``nn.Module`` forward hooks do). The stages are stateless: they read their inputs and the frozen
``EISPHConfig`` and change nothing in place.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Protocol, Union

import torch
from torch import Tensor, nn

from torchsph.backend import where_rows
from torchsph.eisph.particle_walls import WallState, adami_wall_state
from torchsph.eisph.config import EISPHConfig, WallSlip
from torchsph.eisph.forces import viscous_acceleration
from torchsph.eisph.map_boundaries import MapContact, boundary_pressure_sums
from torchsph.eisph.pressure import jacobi_diagonal, jacobi_update, poisson_system, pressure_acceleration
from torchsph.particles.state import ParticleState
from torchsph.sph.operators import PairGeometry
from torchsph.sph.scatter import weighted_senders

__all__ = ["AdamiWalls", "NonPressureAcceleration", "PressureInputs", "PressureStage", "ExplicitPressure",
           "PressureGradientAcceleration"]

Scalar = Union[float, Tensor]


class AdamiWalls(nn.Module):
    """Wall pressure and no-slip ghost velocity from the fluid's previous state.

    ``forward(state, geometry, density, body_acceleration) -> WallState``. With a free surface the
    wall pressure is clamped at 0 from below: above the surface the hydrostatic term turns negative
    and would glue fluid to the wall, and a free-surface flow has no tension to carry.

    References:
        Adami, Hu & Adams (2012), J. Comput. Phys. 231:7057, doi:10.1016/j.jcp.2012.05.005.
    """

    def __init__(self, config: EISPHConfig) -> None:
        super().__init__()
        self.config = config

    def forward(self, state: ParticleState, geometry: PairGeometry, density: Tensor,
                body_acceleration: Tensor) -> WallState:
        """``density`` ``[N]`` [kg/m^3] and ``body_acceleration`` ``[N, d]`` [m/s^2] of every particle."""
        wall = adami_wall_state(state.pressure, state.velocity, density, body_acceleration, state.is_fluid, geometry)
        if self.config.free_surface:
            wall = dataclasses.replace(wall, pressure=wall.pressure.clamp_min(0.0))
        return wall


class NonPressureAcceleration(nn.Module):
    """``g + nu ∇²u`` [m/s^2] of every particle, ``[N, d]`` (the step keeps only the fluid's).

    ``forward(state, geometry, wall, body_acceleration, volume, viscosity)``: ``wall`` is the
    ``WallState`` or ``None`` (no walls); ``viscosity`` [m^2/s] is a float (0 skips the viscous pass)
    or a tensor (always evaluated, so its gradient exists at 0 too).

    References:
        Cleary & Monaghan (1999), J. Comput. Phys. 148:227, doi:10.1006/jcph.1998.6118; Morris, Fox &
        Zhu (1997), J. Comput. Phys. 136:214, doi:10.1006/jcph.1997.5776; Adami, Hu & Adams (2012)
        (ghost velocities of no-slip walls).
    """

    def __init__(self, config: EISPHConfig) -> None:
        super().__init__()
        self.config = config

    def forward(self, state: ParticleState, geometry: PairGeometry, wall: WallState | None,
                body_acceleration: Tensor, volume: Tensor, viscosity: Scalar) -> Tensor:
        acceleration = body_acceleration
        if isinstance(viscosity, Tensor) or viscosity > 0:
            velocity = state.velocity
            if wall is None:
                sender_velocity, sender_weight = velocity, None
            elif self.config.wall_slip is WallSlip.NO_SLIP:
                sender_velocity = where_rows(state.is_fluid, velocity, wall.ghost_velocity)
                sender_weight = None
            else:
                sender_velocity, sender_weight = velocity, state.is_fluid.to(velocity.dtype)
            acceleration = acceleration + viscous_acceleration(
                velocity, sender_velocity, volume, geometry, viscosity=viscosity,
                form=self.config.viscosity_form, sender_weight=sender_weight)
        return acceleration


@dataclass(frozen=True)
class PressureInputs:
    """What a pressure stage receives (one object, so new fields never break a custom stage).

    Attributes:
        state: the state the step is evaluated at.
        geometry: pair geometry at ``state.position``.
        previous_pressure: ``[N]`` p^n (walls: the extrapolated wall pressure) [Pa].
        density_star: ``[N]`` intermediate density rho* (walls: rho_0) [kg/m^3].
        velocity_divergence: ``[N]`` ∇·u* [1/s].
        position_divergence: ``[N]`` ∇·r [-] (about d in the bulk, lower at a free surface).
        rest_density: rho_0 [kg/m^3] (float or scalar tensor).
        dt: the time step [s].
        boundary: the map boundaries' ``MapContact`` (their terms of the pressure sums), or
            ``None`` (no map boundaries).
        body_acceleration: ``[N, d]`` body force per unit mass g [m/s^2] (the hydrostatic head
            of the map boundaries' pressure), or ``None``.
        density_source: ``[N]`` the density-invariance part of the source B_i [1/s^2]
            (``EISPHConfig.density_invariance``, ``torchsph.eisph.density_invariance``), added to
            ``(rho_0 - rho*) / (rho_0 dt^2)``; ``None`` without it.
    """

    state: ParticleState
    geometry: PairGeometry
    previous_pressure: Tensor
    density_star: Tensor
    velocity_divergence: Tensor
    position_divergence: Tensor
    rest_density: Scalar
    dt: float | Tensor
    boundary: MapContact | None = None
    body_acceleration: Tensor | None = None
    density_source: Tensor | None = None


class PressureStage(Protocol):
    """A pluggable pressure stage: ``(PressureInputs) -> [N]`` pressure p^{n+1} [Pa].

    The step keeps wall particles at ``previous_pressure`` whatever the stage returns for them, and
    applies ``-∇p / rho*`` of the result. An ``nn.Module`` with this ``forward`` is hookable and its
    parameters are the step's; a plain callable works too.
    """

    def __call__(self, inputs: PressureInputs) -> Tensor: ...


class ExplicitPressure(nn.Module):
    """The explicit EISPH pressure: one Jacobi sweep of the pressure Poisson equation from p^n.

    With ``EISPHConfig.pressure_sweeps = k`` there are k - 1 more sweeps, each from the last, on the
    same equation (the same rho* and coefficients). ``PressureInputs.density_source`` (the
    density-invariance term, ``EISPHConfig.density_invariance``) joins the source B_i of every sweep.
    After every sweep, by ``EISPHConfig``:
    relaxation ``p <- (1 - omega) p_last + omega p``; with a free surface the
    pressure is faded to 0 across ``threshold ± 0.25`` in ∇·r (a smooth switch: particles near the
    threshold would otherwise flip between p = 0 and the bulk value from step to step), without one
    the mean fluid pressure is pinned at ``background_pressure``; finally the optional clamp at
    ``min_pressure``.

    References:
        Nomeritae, Daly, Grimaldi & Bui (2016), Adv. Water Resour. 97:156,
        doi:10.1016/j.advwatres.2016.09.008; Lee et al. (2008), J. Comput. Phys. 227:8417
        (free-surface detection by ∇·r); Asai, Aly, Sonoda & Sakai (2012), J. Appl. Math.
        2012:139583, doi:10.1155/2012/139583 (the density-invariance source).
    """

    def __init__(self, config: EISPHConfig) -> None:
        super().__init__()
        self.config = config

    def forward(self, inputs: PressureInputs) -> Tensor:
        cfg = self.config
        state = inputs.state
        previous = inputs.previous_pressure
        boundary = inputs.boundary
        # Map boundaries: one more neighbour whose pressure is the particle's own current one plus
        # the hydrostatic head (torchsph.eisph.map_boundaries); held >= 0 with a free surface.
        g = None
        if boundary is not None:
            g = (inputs.body_acceleration if inputs.body_acceleration is not None
                 else torch.zeros_like(state.position))
        system = poisson_system(inputs.density_star, state.mass, inputs.geometry, rest_density=inputs.rest_density,
                                dt=inputs.dt)
        if inputs.density_source is not None:
            system = dataclasses.replace(system, source=system.source + inputs.density_source)
        fade = None
        if cfg.free_surface:
            threshold = cfg.surface_threshold(state.dim)
            fade = ((inputs.position_divergence - (threshold - 0.25)) / 0.5).clamp(0.0, 1.0)
        fluid = state.is_fluid
        # The system is the same in every sweep: its diagonal (without map boundaries, whose weights
        # join it per sweep) and its weights' product are made once.
        diagonal = jacobi_diagonal(system.a_sum) if boundary is None else None
        weighted = weighted_senders(system.a_ij, system.pairs)
        pressure = previous
        if boundary is None and fade is not None and cfg.pressure_relaxation == 1.0 and cfg.min_pressure is None:
            return self._faded_sweeps(system.source, weighted, diagonal, fade, fluid, previous)
        for sweep in range(cfg.pressure_sweeps):
            ap_sum = weighted(pressure)
            sweep_diagonal = diagonal
            if boundary is not None:  # map boundaries: their weight joins the diagonal in every sweep
                weight, pressure_sum = boundary_pressure_sums(pressure, inputs.density_star, g, inputs.rest_density,
                                                              boundary, clamp=cfg.free_surface)
                ap_sum = ap_sum + pressure_sum
                sweep_diagonal = jacobi_diagonal(system.a_sum + weight)
            swept = self._constrain(jacobi_update(system.source, ap_sum, *sweep_diagonal), pressure, fade, state)
            # Walls keep the pressure extrapolated from p^n through every sweep.
            pressure = swept if sweep == cfg.pressure_sweeps - 1 else torch.where(fluid, swept, previous)
        return pressure

    def _faded_sweeps(self, source: Tensor, weighted, diagonal: tuple[Tensor, Tensor], fade: Tensor, fluid: Tensor,
                      previous: Tensor) -> Tensor:
        """The sweeps with only the free-surface fade after each (no relaxation, clamp or map boundary):
        ``jacobi_update``, the fade and the walls' ``previous`` folded into one selection per sweep
        (0 times the fade is 0, so the values are the loop's)."""
        connected, safe = diagonal
        swept = connected & fluid
        held = torch.where(fluid, 0.0, previous)
        pressure = previous
        for sweep in range(self.config.pressure_sweeps):
            faded = weighted(pressure, plus=source) / safe * fade
            last = sweep == self.config.pressure_sweeps - 1
            pressure = torch.where(connected, faded, 0.0) if last else torch.where(swept, faded, held)
        return pressure

    def _constrain(self, pressure: Tensor, previous: Tensor, fade: Tensor | None, state: ParticleState) -> Tensor:
        """Relaxation, the free-surface fade (or the pinned mean) and the clamp of one sweep."""
        cfg = self.config
        if cfg.pressure_relaxation < 1.0:
            pressure = (1.0 - cfg.pressure_relaxation) * previous + cfg.pressure_relaxation * pressure
        if fade is not None:
            pressure = pressure * fade
        else:
            fluid_f = state.is_fluid.to(pressure.dtype)
            if state.batch is None:
                mean = (pressure * fluid_f).sum() / fluid_f.sum().clamp_min(1.0)
            else:  # each scene of a batch pins its own mean
                scenes = int(state.batch.max()) + 1
                total = pressure.new_zeros(scenes).index_add(0, state.batch, pressure * fluid_f)
                count = pressure.new_zeros(scenes).index_add(0, state.batch, fluid_f)
                mean = (total / count.clamp_min(1.0)).index_select(0, state.batch)
            pressure = pressure - mean + cfg.background_pressure
        if cfg.min_pressure is not None:
            pressure = pressure.clamp_min(cfg.min_pressure)
        return pressure


class PressureGradientAcceleration(nn.Module):
    """``-(∇p / rho)_i = -sum_j m_j (p_i / rho_i^2 + p_j / rho_j^2) ∇_i W_ij`` [m/s^2], ``[N, d]``.

    ``forward(pressure, density, mass, geometry)``.

    References:
        Monaghan (1992), Annu. Rev. Astron. Astrophys. 30:543, doi:10.1146/annurev.aa.30.090192.002551.
    """

    def forward(self, pressure: Tensor, density: Tensor, mass: Tensor, geometry: PairGeometry) -> Tensor:
        return pressure_acceleration(pressure, density, mass, geometry)
