"""The EISPH step as an ``nn.Module``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Union

import torch
from torch import Tensor, nn

from torchsph.backend import where_rows
from torchsph.eisph.config import EISPHConfig, ViscosityForm
from torchsph.eisph.density_invariance import density_invariance_source, lattice_summation_density
from torchsph.eisph.forces import BodyForce, as_body_force
from torchsph.eisph.map_boundaries import (MapBoundaryStage, MapBody, MapContact, boundary_position_divergence,
                                           boundary_pressure_acceleration, boundary_velocity_divergence,
                                           boundary_viscous_acceleration)
from torchsph.eisph.parameters import PhysicalParameters, ScaledKernel
from torchsph.eisph.particle_walls import ramped_wall_velocity
from torchsph.eisph.pressure import velocity_and_position_divergence
from torchsph.eisph.shifting import fickian_shift, momentum_conserving_correction, shifted_velocity_correction
from torchsph.eisph.wall_contact import wall_contact
from torchsph.eisph.stages import (AdamiWalls, ExplicitPressure, NonPressureAcceleration, PressureGradientAcceleration,
                                   PressureInputs, PressureStage)
from torchsph.neighbours.pairs import NeighbourPairs
from torchsph.particles.state import ParticleState
from torchsph.sph.kernels import Kernel
from torchsph.sph.operators import pair_geometry, summation_density

__all__ = ["EISPHStep", "EISPHFields", "Acceleration", "StepResult", "TimeStep", "particle_time_step"]

TimeStep = Union[float, Tensor]
"""A time step [s]: a float, or a ``[B]`` tensor with one time step per scene of a batched state."""


@dataclass(frozen=True)
class EISPHFields:
    """Intermediate fields of one evaluation (SPlisHSPlasH's simulation data, returned, not stored).

    Attributes:
        velocity_star: ``[N, d]`` provisional velocity u* [m/s].
        density_star: ``[N]`` intermediate density rho* [kg/m^3].
        velocity_divergence: ``[N]`` ∇·u* [1/s].
        position_divergence: ``[N]`` ∇·r [-].
        free_surface: ``[N]`` bool, fluid particles with ∇·r below the free-surface threshold; the
            pressure is faded to 0 across threshold ± 0.25 in ∇·r (0 below threshold - 0.25).
        non_pressure_acceleration: ``[N, d]`` viscous + body force [m/s^2].
        pressure_acceleration: ``[N, d]`` -∇p/rho [m/s^2].
        shift: ``[N, d]`` particle shift added to the new positions [m], or ``None`` (no shifting).
        shift_velocity: ``[N, d]`` ``(δr · ∇) u`` added to the new velocities [m/s] with the shift.
        boundary: the map boundaries' ``MapContact`` at this state (their parts of the sums, the
            boundary density), or ``None`` (no map boundaries).
    """

    velocity_star: Tensor
    density_star: Tensor
    velocity_divergence: Tensor
    position_divergence: Tensor
    free_surface: Tensor
    non_pressure_acceleration: Tensor
    pressure_acceleration: Tensor
    shift: Tensor | None = None
    shift_velocity: Tensor | None = None
    boundary: MapContact | None = None


@dataclass(frozen=True)
class Acceleration:
    """The whole EISPH chain evaluated at one state.

    Attributes:
        du_dt: ``[N, d]`` total acceleration (zero on walls) [m/s^2].
        pressure: ``[N]`` the explicit pressure p^{n+1} (walls: extrapolated) [Pa].
        fields: the intermediate fields.
    """

    du_dt: Tensor
    pressure: Tensor
    fields: EISPHFields


@dataclass(frozen=True)
class StepResult:
    """The state after one step, with the fields of (the last stage of) its evaluation."""

    state: ParticleState
    fields: EISPHFields
    dt: float


class EISPHStep(nn.Module):
    """One explicit incompressible SPH step (Nomeritae et al. 2016).

    ``forward(state, pairs, dt)`` is pure: it reads its inputs, changes none of them in place, keeps
    nothing on ``self`` and does no neighbour search. In order it computes

    1. the provisional velocity ``u* = u + dt (nu ∇²u + g + a_learned)`` (viscosity skipped when
       nu = 0; ``a_learned`` only with a ``learned_acceleration`` module);
    2. the intermediate density ``rho* = rho_0 (1 - dt ∇·u*)`` from the continuity equation;
    3. wall pressures from the fluid's previous pressures (Adami et al. 2012);
    4. the explicit pressure, one Jacobi sweep of the pressure Poisson equation from p^n;
    5. free-surface particles (∇·r below the threshold) at p = 0, faded in over ±0.25 in ∇·r;
    6. the pressure-gradient correction ``u^{n+1} = u* - dt ∇p / rho*``, ``x^{n+1} = x + dt u^{n+1}``.

    ``acceleration(state, pairs, dt)`` is steps 1–5 plus the pressure gradient as a rate, for
    integrators and learned models. The density is reset to rho_0 every step (Bui & Nguyen 2017);
    ``state.density`` carries rho* for output. ``pairs`` may come from an older build (a Verlet list):
    their geometry is re-evaluated at ``state.position``.

    The stages are submodules (``walls``, ``non_pressure``, ``learned_acceleration``, ``pressure``,
    ``pressure_gradient``, ``map_boundaries``; see ``torchsph.eisph.stages``): forward hooks work on
    each, and the pressure stage can be replaced. The step is differentiable with respect to the state's float
    tensors, to ``physical_parameters`` and to the parameters of the plugged-in modules; neighbour
    indices are data.

    Args:
        config: ``EISPHConfig``.
        kernel: the smoothing kernel (its smoothing length sets eta).
        body_force: a ``[d]`` vector (gravity), a callable ``position -> [N, d]`` (an ``nn.Module``
            is registered as a submodule), or ``None``.
        physical_parameters: a ``PhysicalParameters`` module whose tensors override the float
            viscosity, gravity, rest density and smoothing length; ``None`` (default) uses the floats.
        learned_acceleration: an ``nn.Module`` ``(state, pairs) -> [N, d]`` [m/s^2] added to the
            fluid's non-pressure acceleration, ``pairs`` being re-evaluated at ``state.position``;
            ``None`` (default) costs nothing.
        pressure_stage: a ``PressureStage`` ``(PressureInputs) -> [N]`` [Pa]; default
            ``ExplicitPressure(config)``.
        boundaries: ``MapBody`` s (density or volume maps, Koschier & Bender 2017; Bender et al.
            2019), alongside or instead of wall particles; their terms join the continuity, pressure,
            pressure-gradient and viscous sums, and ``forward`` (and every integrator) projects
            particles that still got into a wall back out (``constrain``). Empty (default): no
            ``map_boundaries`` stage and no extra work. See ``torchsph.eisph.map_boundaries``.

    References:
        Nomeritae, Daly, Grimaldi & Bui (2016), Explicit incompressible SPH algorithm for free-surface
        flow modelling: a comparison with weakly compressible schemes, Adv. Water Resour. 97:156,
        doi:10.1016/j.advwatres.2016.09.008.
    """

    def __init__(
        self,
        config: EISPHConfig,
        kernel: Kernel,
        body_force: Union[BodyForce, Sequence[float], None] = None,
        *,
        physical_parameters: PhysicalParameters | None = None,
        learned_acceleration: nn.Module | None = None,
        pressure_stage: PressureStage | None = None,
        boundaries: Sequence[MapBody] = (),
    ) -> None:
        super().__init__()
        boundaries = tuple(boundaries)
        if boundaries:
            if physical_parameters is not None and physical_parameters.smoothing_length is not None:
                raise ValueError("map boundaries hold for the h they were built with; a tensor smoothing_length "
                                 "in physical_parameters cannot be combined with them")
            if config.shifting > 0:
                raise ValueError("EISPHConfig.shifting is not supported with map boundaries: the shift's "
                                 "concentration gradient has no boundary part and would push particles into walls")
        self.config = config
        self.kernel = kernel
        self.body_force = as_body_force(body_force)
        self.physical_parameters = physical_parameters
        self.walls = AdamiWalls(config)
        self.non_pressure = NonPressureAcceleration(config)
        self.learned_acceleration = learned_acceleration
        self.pressure = pressure_stage if pressure_stage is not None else ExplicitPressure(config)
        self.pressure_gradient = PressureGradientAcceleration()
        h = kernel.smoothing_length
        self.map_boundaries = (MapBoundaryStage(boundaries, kernel, config.eta_sq_ratio * h * h)
                               if boundaries else None)

    def extra_repr(self) -> str:
        return f"kernel={self.kernel!r}, config={self.config!r}, body_force={self.body_force!r}"

    def replace(self, **changes) -> "EISPHStep":
        """A new step with the same config, kernel, body force and stages except ``changes``.

        Keys: ``config``, ``kernel``, ``body_force``, ``physical_parameters``,
        ``learned_acceleration``, ``pressure_stage``, ``boundaries``. Modules are shared, not copied. A
        new ``config`` rebuilds the default stages that read it (a replaced pressure stage is kept).
        """
        valid = ("config", "kernel", "body_force", "physical_parameters", "learned_acceleration", "pressure_stage",
                 "boundaries")
        unknown = [k for k in changes if k not in valid]
        if unknown:
            raise ValueError(f"unknown EISPHStep field(s) {unknown}; valid: {', '.join(valid)}")
        pressure = self.pressure
        if "config" in changes and isinstance(pressure, ExplicitPressure):
            pressure = None
        args = {"config": self.config, "kernel": self.kernel, "body_force": self.body_force,
                "physical_parameters": self.physical_parameters,
                "learned_acceleration": self.learned_acceleration, "pressure_stage": pressure,
                "boundaries": self.boundaries}
        args.update(changes)
        return EISPHStep(args.pop("config"), args.pop("kernel"), args.pop("body_force"), **args)

    # ------------------------------------------------------------------------------------------

    @property
    def boundaries(self) -> tuple[MapBody, ...]:
        """The map boundaries (empty without them)."""
        return self.map_boundaries.boundaries if self.map_boundaries is not None else ()

    def constrain(self, state: ParticleState, *, previous: ParticleState | None = None,
                  contact: MapContact | None = None, pairs: NeighbourPairs | None = None) -> ParticleState:
        """The state after the position update with map-boundary penetrations undone (anti-penetration,
        ``MapBoundaryStage.project``) and, with ``pairs`` and ``EISPHConfig.wall_contact_distance > 0``,
        fluid held off the wall particles (``torchsph.eisph.wall_contact``); ``state`` itself when neither
        applies. ``previous`` and its ``contact`` (the start of the step) let the map projection skip
        particles that cannot have reached a wall."""
        if pairs is not None and self.config.wall_contact_distance > 0:
            state = wall_contact(state, pairs, self.config.wall_contact_distance,
                                 previous_position=None if previous is None else previous.position)
        if self.map_boundaries is None:
            return state
        return self.map_boundaries.project(state, previous=previous, contact=contact)

    @property
    def reads_wall_pairs(self) -> bool:
        """Whether a sum of this step may read a pair between two wall particles.

        The default stages read a wall receiver's sums only in the wall pass, whose senders are
        fluid, and keep no other wall row (walls hold their velocity, p_w and rho_0), so a caller
        may leave the wall-wall pairs out of the list (``build_verlet_list(passive=...)``): the
        fluid's sums are the same, bitwise. The normalised viscosity reads every sender's own
        neighbour moment, walls' included, and a learned acceleration or a replaced stage may read
        any pair: those keep them.
        """
        return (self.config.viscosity_form is ViscosityForm.NORMALISED or self.learned_acceleration is not None
                or type(self.walls) is not AdamiWalls or type(self.non_pressure) is not NonPressureAcceleration
                or type(self.pressure) is not ExplicitPressure
                or type(self.pressure_gradient) is not PressureGradientAcceleration)

    def effective_kernel(self) -> Kernel:
        """The kernel in use: ``self.kernel``, or a ``ScaledKernel`` with the tensor smoothing length."""
        params = self.physical_parameters
        if params is not None and params.smoothing_length is not None:
            return ScaledKernel(self.kernel, params.smoothing_length)  # type: ignore[return-value]
        return self.kernel

    @property
    def support_radius(self) -> float:
        """Support radius of the kernel in use [m] (the cutoff a neighbour search needs)."""
        return self.effective_kernel().support_radius

    def acceleration(self, state: ParticleState, pairs: NeighbourPairs, dt: TimeStep) -> Acceleration:
        """Evaluate the EISPH chain at ``state``: ``du/dt`` and the new pressure."""
        dt = particle_time_step(dt, state)
        dt_col = time_step_column(dt)
        cfg = self.config
        params = self.physical_parameters
        like = state.position
        kernel = self.effective_kernel()
        rho0 = _resolve(params, "rest_density", cfg.rest_density, like)
        h = _resolve(params, "smoothing_length", self.kernel.smoothing_length, like)
        pairs = pairs.at(state.position)
        geometry = pair_geometry(pairs, kernel, eta_sq=cfg.eta_sq_ratio * h * h)
        fluid = state.is_fluid
        if cfg.wall_ramp_time > 0:  # the walls' velocity in this evaluation; the state keeps the prescribed one
            state = state.replace(velocity=ramped_wall_velocity(state.velocity, fluid, state.time, cfg.wall_ramp_time,
                                                                state.batch))
        # Under torch.compile the wall pass always runs (no wall particle: it adds zeros), since
        # branching on tensor data would break the graph.
        has_walls = torch.compiler.is_compiling() or not state.all_fluid
        # Density is reset to rho_0 every step: volumes are m / rho_0.
        density0 = (torch.full_like(state.mass, rho0) if not isinstance(rho0, Tensor)
                    else rho0.expand_as(state.mass))
        volume = state.mass / rho0

        gravity = params.gravity if params is not None else None
        if gravity is not None:
            g = _like(gravity, like).expand_as(state.position)
        elif self.body_force is not None:
            g = self.body_force(state.position)
        else:
            g = torch.zeros_like(state.position)

        # Walls: pressure and ghost velocity from the fluid's previous state (before the fluid update).
        if has_walls:
            wall = self.walls(state, geometry, density0, g)
            previous_pressure = torch.where(fluid, state.pressure, wall.pressure)
        else:
            wall = None
            previous_pressure = state.pressure

        # Map boundaries: every map sampled once at this state; the sums below take their terms.
        contact = self.map_boundaries(state, rho0) if self.map_boundaries is not None else None

        # 1. provisional velocity u* (walls keep their prescribed velocity).
        nu = _resolve(params, "viscosity", cfg.viscosity, like)
        viscosity = nu + cfg.artificial_viscosity * h * h / (4.0 * (state.dim + 2) * dt) \
            if cfg.artificial_viscosity > 0 else nu
        non_pressure = self.non_pressure(state, geometry, wall, g, volume, viscosity)
        if contact is not None and (isinstance(viscosity, Tensor) or viscosity > 0):
            non_pressure = non_pressure + boundary_viscous_acceleration(state.velocity, contact, viscosity)
        if self.learned_acceleration is not None:
            non_pressure = non_pressure + self.learned_acceleration(state, pairs)
        # Walls take the body force too: their extrapolated pressure (Adami) carries the gradient
        # rho (g - a_w) that holds them at their prescribed velocity, so in the divergence of u*
        # they move with u_w + dt g, and a fluid at rest next to a wall sees no false source.
        non_pressure = where_rows(fluid, non_pressure, g)
        velocity_star = state.velocity + dt_col * non_pressure
        non_pressure = where_rows(fluid, non_pressure, 0.0)

        # 2. intermediate density from the continuity equation with u*.
        div_u, div_r = velocity_and_position_divergence(velocity_star, volume, geometry)
        if contact is not None:
            div_u = div_u + boundary_velocity_divergence(velocity_star, g, dt_col, contact)
            div_r = div_r + boundary_position_divergence(contact)
        density_star = torch.where(fluid, rho0 * (1.0 - dt * div_u), density0)
        density_source = (self._density_source(state, geometry, kernel, volume, contact, rho0, dt)
                          if cfg.density_invariance > 0 else None)

        # 3-5. explicit pressure, free surface at p = 0 (or the pinned mean); walls keep p_w.
        pressure = self.pressure(PressureInputs(
            state=state, geometry=geometry, previous_pressure=previous_pressure, density_star=density_star,
            velocity_divergence=div_u, position_divergence=div_r, rest_density=rho0, dt=dt, boundary=contact,
            body_acceleration=g if contact is not None else None, density_source=density_source))
        pressure = torch.where(fluid, pressure, previous_pressure)
        surface = (fluid & (div_r < cfg.surface_threshold(state.dim)) if cfg.free_surface
                   else torch.zeros_like(fluid))

        # 6. pressure-gradient acceleration.
        a_p = self.pressure_gradient(pressure, density_star, state.mass, geometry)
        if contact is not None:
            a_p = a_p + boundary_pressure_acceleration(pressure, density_star, g, rho0, contact,
                                                       clamp=cfg.free_surface)
        a_p = where_rows(fluid, a_p, 0.0)
        shift = (fickian_shift(state.velocity, volume, fluid, geometry, kernel, dt=dt_col, coefficient=cfg.shifting)
                 if cfg.shifting > 0 else None)
        fields = EISPHFields(
            velocity_star=velocity_star,
            density_star=density_star,
            velocity_divergence=div_u,
            position_divergence=div_r,
            free_surface=surface,
            non_pressure_acceleration=non_pressure,
            pressure_acceleration=a_p,
            shift=shift,
            shift_velocity=(momentum_conserving_correction(
                shifted_velocity_correction(state.velocity, volume, geometry, shift), state.mass, fluid, state.batch)
                if shift is not None else None),
            boundary=contact,
        )
        return Acceleration(du_dt=non_pressure + a_p, pressure=pressure, fields=fields)

    def _density_source(self, state: ParticleState, geometry, kernel, volume: Tensor, contact: MapContact | None,
                        rho0, dt) -> Tensor:
        """The density-invariance source ``[N]`` [1/s^2] (Asai et al. 2012; ``docs/scheme.md`` §14).

        The summation density counts wall particles and the map boundaries' part; its reference is the
        summation density of the fluid's lattice at its mean particle spacing (the scenes are sampled
        at one spacing; reading it is one host sync, a graph break under ``torch.compile``, only
        with the term on). With a free surface only compression counts (a truncated support is a
        deficit without disorder)."""
        fluid = state.is_fluid
        rho_sum = summation_density(state.mass, geometry, kernel)
        if contact is not None:
            rho_sum = rho_sum + contact.density
        fluid_f = fluid.to(volume.dtype)
        spacing = (float((volume * fluid_f).sum() / fluid_f.sum().clamp_min(1.0))) ** (1.0 / state.dim)
        reference = lattice_summation_density(kernel, spacing, rho0)
        source = density_invariance_source(rho_sum, reference, dt=dt, coefficient=self.config.density_invariance,
                                           deficit_weight=0.0 if self.config.free_surface else None)
        return torch.where(fluid, source, torch.zeros_like(source))

    def forward(self, state: ParticleState, pairs: NeighbourPairs, dt: TimeStep) -> StepResult:
        """One projection step (symplectic Euler): ``u^{n+1} = u* + dt a_p``, ``x^{n+1} = x + dt u^{n+1}``."""
        acc = self.acceleration(state, pairs, dt)
        new_state = self.constrain(advance(state, pairs, dt, acc.du_dt, None, acc), previous=state,
                                   contact=acc.fields.boundary, pairs=pairs)
        return StepResult(state=new_state, fields=acc.fields, dt=dt)


def _like(value: Tensor, like: Tensor) -> Tensor:
    return value.to(dtype=like.dtype, device=like.device)


def _resolve(params: PhysicalParameters | None, name: str, default: float, like: Tensor) -> float | Tensor:
    """The tensor override of ``name`` cast like ``like``, or the float ``default``."""
    value = getattr(params, name, None) if params is not None else None
    return default if value is None else _like(value, like)


def time_step_column(dt: float | Tensor) -> float | Tensor:
    """A per-particle ``[N]`` time step as ``[N, 1]``, to scale ``[N, d]`` rates; scalars as they are."""
    return dt.unsqueeze(1) if isinstance(dt, Tensor) and dt.dim() == 1 else dt


def particle_time_step(dt: TimeStep, state: ParticleState) -> float | Tensor:
    """The time step of every particle [s]: ``dt`` itself, or ``dt[state.batch]`` ``[N]`` for a batch.

    ``dt`` is a float (or a 0-d tensor) shared by all particles, or a ``[B]`` tensor with one time
    step per scene of a batched state (``torchsph.integrate.batch``).

    Raises:
        ValueError: a ``[B]`` time step for a state without ``batch``, or of another shape.
    """
    if not isinstance(dt, Tensor):
        return dt
    dt = dt.to(dtype=state.position.dtype, device=state.position.device)
    if dt.dim() == 0:
        return dt
    if dt.dim() != 1 or state.batch is None:
        raise ValueError(f"dt must be a float, or a [B] tensor (one per scene) for a batched state; got shape "
                         f"{list(dt.shape)} for a state {'with' if state.batch is not None else 'without'} batch")
    return dt.index_select(0, state.batch)


def advance(
    state: ParticleState,
    pairs: NeighbourPairs,
    dt: TimeStep,
    du_dt: Tensor,
    dx_dt: Tensor | None,
    acc: Acceleration,
    *,
    pressure: Tensor | None = None,
    density: Tensor | None = None,
) -> ParticleState:
    """``u += dt du_dt``; ``x += dt dx_dt`` (``dx_dt`` defaults to the new velocity); fluid only.

    Periodic axes of ``pairs.domain`` wrap the new positions.
    """
    dt_col = time_step_column(particle_time_step(dt, state))
    velocity = where_rows(state.is_fluid, state.velocity + dt_col * du_dt, state.velocity)
    rate = velocity if dx_dt is None else dx_dt
    position = state.position + dt_col * rate
    if acc.fields.shift is not None:
        position = position + acc.fields.shift
        velocity = velocity + acc.fields.shift_velocity
    position = where_rows(state.is_fluid, position, state.position)
    if pairs.domain is not None:
        position = pairs.domain.wrap(position)
    return state.replace(
        position=position,
        velocity=velocity,
        pressure=acc.pressure if pressure is None else pressure,
        density=acc.fields.density_star if density is None else density,
        time=state.time + (dt.to(torch.float64) if isinstance(dt, Tensor) and dt.dim() else dt),
    )
