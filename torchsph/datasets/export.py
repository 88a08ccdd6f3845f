"""How a scene becomes a LagrangeBench dataset: export geometry and per-seed initial conditions.

For every scene a dataset can be made of, its case's ``export`` (``torchsph.cases``) gives a
:class:`CaseExport`: what the exported files need that the solver does not: the three-letter case
code, the shift that puts the outer wall corner at 0 (LagrangeBench ``bounds`` start at 0), the
bounds and periodic flags, the mask of particles exported (all fluid, only the innermost wall
layer), and the body force for ``force.py``. This module holds the case-agnostic parts.

:func:`randomised_state` makes the initial state of one seed: Gaussian jitter of the fluid
lattice, an optional relaxation that spreads the particles evenly again (a constant-coefficient
Fickian shift, Lind et al. 2012, with temporary walls around the fluid on closed axes so a free
surface stays put), and the scene's initial velocity and pressure re-evaluated at the new
positions (the case's ``initial_fields``). All randomness comes from the ``torch.Generator`` passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Protocol

import torch
from torch import Tensor

from torchsph.eisph.forces import ConstantAcceleration, ReversePoiseuilleAcceleration
from torchsph.neighbours.domain import Domain
from torchsph.neighbours.pairs import find_pairs
from torchsph.particles.kinds import ParticleKind
from torchsph.particles.state import ParticleState
from torchsph.scene.sampling import lattice_block
from torchsph.scene.scene import Scene
from torchsph.sph.kernels import WendlandC2
from torchsph.sph.operators import pair_geometry

__all__ = ["CaseExport", "DatasetCase", "InitialFields", "randomised_state", "relax_positions", "innermost_layer_mask",
           "wall_thickness"]

#: ``(scene, fluid_position [F, d]) -> (velocity [F, d] [m/s], pressure [F] [Pa])`` of a case's initial condition
InitialFields = Callable[[Scene, Tensor], tuple[Tensor, Tensor]]


@dataclass(frozen=True, eq=False)
class CaseExport:
    """How a scene is written as a LagrangeBench dataset.

    Attributes:
        case: three capital letters (``TGV``, ``RPF``, ``LDC``, ``DAM``).
        offset: ``[d]`` added to every position on export [m], so that ``bounds`` start at 0.
        bounds: ``[[0, L]] * d`` [m] after the offset.
        periodic: three flags (``periodic_boundary_conditions``).
        keep: ``[N]`` bool in particle_id order: every fluid particle, the innermost wall layer.
        body_force: the force written as ``force.py`` (``torchsph.eisph.forces``), or ``None``.
        g_ext_magnitude: magnitude of the body force [m/s^2] (0 without one).
        viscosity: nu [m^2/s].
        reference_speed: u_ref [m/s].
        walls: the scene has wall particles (``is_bc_trick`` is written as true).
    """

    case: str
    offset: tuple[float, ...]
    bounds: tuple[tuple[float, float], ...]
    periodic: tuple[bool, bool, bool]
    keep: Tensor
    body_force: ConstantAcceleration | ReversePoiseuilleAcceleration | None
    g_ext_magnitude: float
    viscosity: float
    reference_speed: float
    walls: bool


class DatasetCase(Protocol):
    """What dataset generation needs of a case (``torchsph.cases.case.Case`` is one)."""

    name: str
    config: type
    build: Callable[..., Scene]
    export: Callable[[Scene], CaseExport] | None
    initial_fields: InitialFields | None


def innermost_layer_mask(position: Tensor, kind: Tensor, lower: tuple[float, ...], upper: tuple[float, ...],
                         spacing: float, periodic: tuple[bool, ...]) -> Tensor:
    """``[N]`` bool: fluid particles and wall particles less than one spacing outside the box ``[lower, upper]``.

    The distance is the Chebyshev (max-norm) distance over the non-periodic axes, so the corners of
    the innermost layer are kept and the second layer (1.5 spacings out) is not. Decided from the
    geometry, not from where the fluid is at t = 0 (a dam-break column touches two walls only).
    """
    lo = torch.tensor(lower, dtype=position.dtype, device=position.device)
    hi = torch.tensor(upper, dtype=position.dtype, device=position.device)
    outside = torch.maximum(lo - position, position - hi).clamp_min(0.0)
    closed = torch.tensor([not p for p in periodic], device=position.device)
    distance = torch.where(closed, outside, torch.zeros_like(outside)).amax(dim=1)
    fluid = kind == int(ParticleKind.FLUID)
    return fluid | ((distance > 0) & (distance < spacing))


def wall_thickness(scene: Scene, lower: tuple[float, ...]) -> float:
    """Thickness of the wall layers [m]: the distance from the box corner ``lower`` to the outermost wall
    particle + dx/2."""
    kind = scene.state.kind
    walls = scene.state.position[kind != int(ParticleKind.FLUID)]
    lo = torch.tensor(lower, dtype=walls.dtype, device=walls.device)
    return float((lo - walls).amax()) + 0.5 * scene.particle_spacing


# ------------------------------------------------------------------------------ initial conditions


def _uniform_fields(scene: Scene, fluid_position: Tensor) -> tuple[Tensor, Tensor]:
    """Rest at the lattice's one pressure level (the cavity's pinned mean): a case without its own fields."""
    lattice = scene.state
    level = lattice.pressure[lattice.is_fluid]
    if not bool((level == level[0]).all()):
        raise ValueError(f"scene {scene.name!r}: its lattice pressure is not uniform, and a jittered start "
                         "needs the pressure field as a function of position; give its case initial_fields")
    return torch.zeros_like(fluid_position), torch.full_like(fluid_position[:, 0], float(level[0]))


def _temporary_walls(lower: Tensor, upper: Tensor, spacing: float, layers: int, periodic: tuple[bool, ...],
                     dtype: torch.dtype, device: torch.device) -> Tensor:
    """Lattice layers around the box ``[lower, upper]`` on its closed axes only ``[W, d]`` [m]."""
    lo = [float(v) - (0 if p else layers * spacing) for v, p in zip(lower, periodic)]
    hi = [float(v) + (0 if p else layers * spacing) for v, p in zip(upper, periodic)]
    points = lattice_block(lo, hi, spacing, dtype=dtype, device=device)
    inside = ((points > lower) & (points < upper)).all(dim=1)
    return points[~inside]


def relax_positions(position: Tensor, *, spacing: float, support_radius: float, smoothing_length: float,
                    lower: Tensor, upper: Tensor, periodic: tuple[bool, ...], iterations: int,
                    coefficient: float = 0.1) -> Tensor:
    """Spread fluid particles ``[F, d]`` evenly inside the box ``[lower, upper]`` [m].

    Each iteration moves every particle by ``δr = -D ∇C`` with ``∇C_i = sum_j V_j ∇_i W_ij`` over
    the fluid and a temporary wall lattice on the closed axes, ``D = coefficient h^2``, capped at
    ``0.2 h`` (the Fickian shift of Lind et al. 2012 at a constant diffusion coefficient), then
    wraps periodic axes and clamps closed ones half a spacing inside the box.

    References:
        Lind, Xu, Stansby & Rogers (2012), J. Comput. Phys. 231:1499, doi:10.1016/j.jcp.2011.10.027.
    """
    if iterations <= 0:
        return position
    d = position.shape[1]
    dtype = position.dtype
    layers = int(math.ceil(support_radius / spacing - 1e-9))
    walls = _temporary_walls(lower, upper, spacing, layers, periodic, dtype, position.device)
    num_fluid = position.shape[0]
    kernel = WendlandC2(smoothing_length, d)
    volume = torch.full((num_fluid + walls.shape[0],), spacing**d, dtype=dtype, device=position.device)
    outer_lo = [float(v) - (0 if p else (layers + 1) * spacing) for v, p in zip(lower, periodic)]
    outer_hi = [float(v) + (0 if p else (layers + 1) * spacing) for v, p in zip(upper, periodic)]
    domain = Domain(outer_lo, outer_hi, periodic)
    periodic_mask = torch.tensor(periodic, device=position.device)
    margin = 0.25 * spacing
    h = smoothing_length
    for _ in range(iterations):
        everything = torch.cat([position, walls])
        pairs = find_pairs(everything, cutoff=kernel.support_radius, domain=domain)
        geometry = pair_geometry(pairs, kernel, eta_sq=0.01 * h * h)
        grad_c = everything.new_zeros(everything.shape).index_add(
            0, pairs.receiver, volume.index_select(0, pairs.sender).unsqueeze(1) * geometry.grad_w_ij)[:num_fluid]
        shift = -(coefficient * h * h) * grad_c
        length = shift.norm(dim=1, keepdim=True).clamp_min(1e-300)
        shift = shift * (0.2 * h / length).clamp(max=1.0)
        position = domain.wrap(position + shift)
        clamped = torch.minimum(torch.maximum(position, lower + margin), upper - margin)
        position = torch.where(periodic_mask, position, clamped)
    return position


def randomised_state(scene: Scene, *, generator: torch.Generator, jitter: float, relax_iterations: int,
                     relax_coefficient: float = 0.1, initial_fields: InitialFields | None = None) -> ParticleState:
    """The initial state of one seed: jittered, relaxed fluid with the initial fields at the new positions.

    Args:
        scene: a built scene (its state is the regular lattice).
        generator: the seed's RNG (CPU); the only randomness used.
        jitter: std of the Gaussian displacement in particle spacings (LagrangeBench: 0.25), >= 0.
        relax_iterations: relaxation iterations after the jitter (0: none).
        relax_coefficient: D / h^2 of the relaxation shift.
        initial_fields: the case's initial velocity and pressure at the new fluid positions
            (``Case.initial_fields``); ``None``: rest at the lattice's uniform pressure.

    Returns:
        A ``ParticleState`` in particle_id order; walls untouched.
    """
    state = scene.state.in_id_order()
    if jitter == 0 and relax_iterations == 0:
        return state
    dx = scene.particle_spacing
    fluid = state.is_fluid
    x = state.position[fluid]
    d = x.shape[1]
    periodic = scene.domain.periodic if scene.domain is not None else (False,) * d
    # The box the fluid lattice fills (cell-centred: half a spacing beyond the outermost centres).
    lower = x.amin(dim=0) - 0.5 * dx
    upper = x.amax(dim=0) + 0.5 * dx
    if scene.domain is not None:
        dom_lo = torch.tensor(scene.domain.lower, dtype=x.dtype, device=x.device)
        dom_hi = torch.tensor(scene.domain.upper, dtype=x.dtype, device=x.device)
        per = torch.tensor(periodic, device=x.device)
        lower = torch.where(per, dom_lo, lower)
        upper = torch.where(per, dom_hi, upper)
    if jitter > 0:
        noise = torch.randn(x.shape, generator=generator, dtype=x.dtype, device="cpu").to(x.device)
        x = x + jitter * dx * noise
        if scene.domain is not None:
            x = scene.domain.wrap(x)
        margin = 0.25 * dx
        clamped = torch.minimum(torch.maximum(x, lower + margin), upper - margin)
        x = torch.where(torch.tensor(periodic, device=x.device), x, clamped)
    kernel = scene.kernel
    x = relax_positions(x, spacing=dx, support_radius=kernel.support_radius, smoothing_length=kernel.smoothing_length,
                        lower=lower, upper=upper, periodic=tuple(periodic), iterations=relax_iterations,
                        coefficient=relax_coefficient)
    velocity, pressure = (initial_fields or _uniform_fields)(scene, x)
    position = state.position.clone()
    position[fluid] = x
    new_velocity = state.velocity.clone()
    new_velocity[fluid] = velocity
    new_pressure = state.pressure.clone()
    new_pressure[fluid] = pressure
    return state.replace(position=position, velocity=new_velocity, pressure=new_pressure)

