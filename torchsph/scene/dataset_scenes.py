"""Scenes of the LagrangeBench datasets that the built-in scenes cannot express.

* ``reverse-poiseuille`` (RPF, 2D and 3D): a fully periodic box driven by the body force
  ``+F`` along x below ``y = height / 2`` and ``-F`` above it.
* ``dam-break-tank`` (DAM 2D): the Colagrossi dam break of LagrangeBench, a water column L x H in a
  *closed* tank (walls on all four sides) with g = 1; the built-in ``dam-break`` is Martin & Moyce's
  open tank and sets dx from the column width.
* ``taylor-green-3d`` (TGV 3D): the periodic box ``[0, 2 pi]^3`` with ``u = U sin x cos y cos z``,
  ``v = -U cos x sin y cos z``, ``w = 0``.
* ``lid-driven-cavity-3d`` (LDC 3D): the unit-square cavity extruded along a periodic z.

``torchsph.scene.scenes.SCENES`` includes these four, so ``torchsph run``, scene files and dataset
recipes can name them.
All values are SI (the LagrangeBench cases are dimensionless with rho_0 = 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor

from torchsph.eisph.config import EISPHConfig
from torchsph.neighbours.domain import Domain
from torchsph.particles.kinds import ParticleKind
from torchsph.scene.sampling import lattice_block, wall_layers_around
from torchsph.scene.scenes import (
    Scene,
    SolverSettings,
    _assemble,
    cavity_background_pressure,
    cavity_walls,
    _make_step,
    _require,
    _wall_layers,
)

__all__ = [
    "ReversePoiseuilleConfig",
    "ReversePoiseuilleAcceleration",
    "DamBreakTankConfig",
    "TaylorGreen3DConfig",
    "LidDrivenCavity3DConfig",
    "DATASET_SCENES",
    "build_reverse_poiseuille",
    "build_dam_break_tank",
    "build_taylor_green_3d",
    "build_lid_driven_cavity_3d",
    "taylor_green_3d_fields",
]


# --------------------------------------------------------------------------------------------- RPF


class ReversePoiseuilleAcceleration:
    """``+F`` along x where ``y <= interface_y``, ``-F`` above it [m/s^2]: ``position [N, d] -> [N, d]``.

    The same rule as LagrangeBench's RPF ``force.py`` (``jnp.where(r[1] > 1, -1, 1)`` on x).
    """

    def __init__(self, magnitude: float, interface_y: float) -> None:
        self.magnitude = float(magnitude)
        self.interface_y = float(interface_y)

    def __call__(self, position: Tensor) -> Tensor:
        out = torch.zeros_like(position)
        out[:, 0] = torch.where(position[:, 1] > self.interface_y, -self.magnitude, self.magnitude)
        return out

    def __repr__(self) -> str:
        return f"ReversePoiseuilleAcceleration(magnitude={self.magnitude}, interface_y={self.interface_y})"


#: jax-sph's wall thickness in particle layers. The export's bounds (the outer wall corner moved to
#: 0) and the full-width lid row follow from it, so a kernel of shorter reach keeps all three.
JAX_SPH_WALL_LAYERS = 3


def _dataset_wall_layers(solver: SolverSettings) -> int:
    """Wall layers of a LagrangeBench scene: jax-sph's three, or more when the kernel reaches further."""
    return max(JAX_SPH_WALL_LAYERS, _wall_layers(solver))


@dataclass(frozen=True)
class ReversePoiseuilleConfig:
    """Reverse Poiseuille flow in a fully periodic box (LagrangeBench RPF 2D / 3D).

    Attributes:
        dim: 2 or 3.
        particle_spacing: dx [m]; LagrangeBench: 0.025 (2D), 0.05 (3D).
        length: box along x [m] (1). height: box along y [m] (2); the force flips at height / 2.
        depth: box along z [m] in 3D (0.5); ignored in 2D.
        body_force: F [m/s^2] (1). viscosity: nu [m^2/s] (0.1). rest_density: [kg/m^3] (1).
        background_pressure: mean fluid pressure [Pa] (the level is free in a periodic box; a positive
            one keeps particles evenly spread without shifting them). t_end: [s].
        solver: the cubic spline with Morris' viscosity, as the plane Poiseuille scene.
    """

    dim: int = 2
    particle_spacing: float = 0.025
    length: float = 1.0
    height: float = 2.0
    depth: float = 0.5
    body_force: float = 1.0
    viscosity: float = 0.1
    rest_density: float = 1.0
    background_pressure: float = 0.0
    t_end: float = 10.0
    solver: SolverSettings = field(
        default_factory=lambda: SolverSettings(kernel="cubic_spline", viscosity_form="morris"))

    def __post_init__(self) -> None:
        owner = "reverse-poiseuille"
        _require(self.dim in (2, 3), owner, "dim", "2 or 3", self.dim)
        for name in ("particle_spacing", "length", "height", "depth", "rest_density"):
            _require(getattr(self, name) > 0, owner, name, "> 0", getattr(self, name))
        _require(self.viscosity > 0, owner, "viscosity", "> 0", self.viscosity)
        _require(self.t_end > 0, owner, "t_end", "> 0", self.t_end)
        for name in ("length", "height", "depth")[: self.dim]:
            cells = getattr(self, name) / self.particle_spacing
            _require(cells >= 8 and abs(cells - round(cells)) < 1e-6, owner, name,
                     "a whole number (>= 8) of particle spacings", getattr(self, name))

    @property
    def box(self) -> tuple[float, ...]:
        """The periodic box [m]."""
        return (self.length, self.height, self.depth)[: self.dim]

    @property
    def max_velocity(self) -> float:
        """Steady peak speed F (height / 2)^2 / (8 nu) of each half-channel [m/s]."""
        return self.body_force * (0.5 * self.height) ** 2 / (8.0 * self.viscosity)


def build_reverse_poiseuille(cfg: ReversePoiseuilleConfig) -> Scene:
    dtype = cfg.solver.torch_dtype
    dx = cfg.particle_spacing
    fluid = lattice_block([0.0] * cfg.dim, list(cfg.box), dx, dtype=dtype)
    state = _assemble(fluid, [], rest_density=cfg.rest_density, spacing=dx)
    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.viscosity, free_surface=False,
                        background_pressure=cfg.background_pressure)
    force = ReversePoiseuilleAcceleration(cfg.body_force, 0.5 * cfg.height)
    step = _make_step(cfg.solver, dx, cfg.dim, eisph, force)
    domain = Domain((0.0,) * cfg.dim, cfg.box, True)
    return Scene("reverse-poiseuille", cfg, state, step, domain, None, dx, max(cfg.max_velocity, 1.0),
                 cfg.body_force, cfg.t_end, cfg.solver)


# --------------------------------------------------------------------------------------------- DAM


@dataclass(frozen=True)
class DamBreakTankConfig:
    """LagrangeBench's 2D dam break: a column L x H at the left of a closed tank (Colagrossi & Landrini 2003).

    Attributes:
        particle_spacing: dx [m] (0.02).
        column_length: L [m] (2). column_height: H [m] (1).
        tank_length: [m] (5.366). tank_height: [m] (2); the tank has a lid, as in jax-sph.
        gravity: g [m/s^2] along -y (1). rest_density: [kg/m^3] (1). viscosity: nu [m^2/s] (5e-5).
        t_end: [s] (12).
        solver: artificial viscosity alpha = 0.1, as LagrangeBench's run.
    """

    particle_spacing: float = 0.02
    column_length: float = 2.0
    column_height: float = 1.0
    tank_length: float = 5.366
    tank_height: float = 2.0
    gravity: float = 1.0
    rest_density: float = 1.0
    viscosity: float = 5e-5
    t_end: float = 12.0
    solver: SolverSettings = field(default_factory=lambda: SolverSettings(artificial_viscosity=0.1))

    def __post_init__(self) -> None:
        owner = "dam-break-tank"
        for name in ("particle_spacing", "column_length", "column_height", "tank_length", "tank_height",
                     "gravity", "rest_density", "t_end"):
            _require(getattr(self, name) > 0, owner, name, "> 0", getattr(self, name))
        _require(self.viscosity >= 0, owner, "viscosity", ">= 0", self.viscosity)
        _require(self.column_length / self.particle_spacing >= 4, owner, "column_length",
                 ">= 4 particle spacings", self.column_length)
        _require(self.column_height / self.particle_spacing >= 4, owner, "column_height",
                 ">= 4 particle spacings", self.column_height)
        _require(self.tank_length >= self.column_length, owner, "tank_length", ">= column_length",
                 self.tank_length)
        _require(self.tank_height >= self.column_height, owner, "tank_height", ">= column_height",
                 self.tank_height)

    @property
    def reference_speed(self) -> float:
        """sqrt(2 g H) [m/s], LagrangeBench's u_ref."""
        return math.sqrt(2.0 * self.gravity * self.column_height)


def build_dam_break_tank(cfg: DamBreakTankConfig) -> Scene:
    dtype = cfg.solver.torch_dtype
    dx = cfg.particle_spacing
    fluid = lattice_block([0.0, 0.0], [cfg.column_length, cfg.column_height], dx, dtype=dtype)
    walls = wall_layers_around([0.0, 0.0], [cfg.tank_length, cfg.tank_height], dx, _dataset_wall_layers(cfg.solver),
                               open_top=False, dtype=dtype)
    p0 = cfg.rest_density * cfg.gravity * (cfg.column_height - fluid[:, 1])
    state = _assemble(fluid, [(walls, ParticleKind.WALL, (0.0, 0.0))], rest_density=cfg.rest_density, spacing=dx,
                      fluid_pressure=p0)
    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.viscosity)
    step = _make_step(cfg.solver, dx, 2, eisph, (0.0, -cfg.gravity))
    return Scene("dam-break-tank", cfg, state, step, None, ((0.0, 0.0), (cfg.tank_length, cfg.tank_height)), dx,
                 2.0 * cfg.reference_speed, cfg.gravity, cfg.t_end, cfg.solver)


# --------------------------------------------------------------------------------------------- TGV 3D


@dataclass(frozen=True)
class TaylorGreen3DConfig:
    """3D Taylor–Green vortex on the periodic box ``[0, 2 pi]^3`` (LagrangeBench TGV 3D).

    Attributes:
        resolution: particles per side (20). velocity: U [m/s] (1). reynolds: Re = U / nu (50, the
            LagrangeBench notebook's value with nu = 0.02). rest_density: [kg/m^3] (1).
        background_pressure: mean pressure [Pa]. t_end: [s] (30).
    """

    resolution: int = 20
    velocity: float = 1.0
    reynolds: float = 50.0
    rest_density: float = 1.0
    background_pressure: float = 0.0
    t_end: float = 30.0
    solver: SolverSettings = field(default_factory=lambda: SolverSettings(viscosity_form="normalised"))

    def __post_init__(self) -> None:
        owner = "taylor-green-3d"
        _require(self.resolution >= 8, owner, "resolution", "an integer >= 8", self.resolution)
        _require(self.reynolds > 0, owner, "reynolds", "> 0", self.reynolds)
        _require(self.velocity > 0, owner, "velocity", "> 0", self.velocity)

    @property
    def viscosity(self) -> float:
        return self.velocity / self.reynolds

    @property
    def side(self) -> float:
        return 2.0 * math.pi


def taylor_green_3d_fields(position: Tensor, amplitude: float, rest_density: float,
                           background_pressure: float = 0.0) -> tuple[Tensor, Tensor]:
    """Velocity ``[N, 3]`` [m/s] and pressure ``[N]`` [Pa] of the 3D Taylor–Green vortex at ``position``.

    ``p = rho U^2 / 16 (cos 2x + cos 2y) (cos 2z + 2)`` (Brachet et al. 1983).
    """
    x, y, z = position[:, 0], position[:, 1], position[:, 2]
    u = amplitude * torch.sin(x) * torch.cos(y) * torch.cos(z)
    v = -amplitude * torch.cos(x) * torch.sin(y) * torch.cos(z)
    velocity = torch.stack([u, v, torch.zeros_like(u)], dim=1)
    pressure = (rest_density * amplitude**2 / 16.0 * (torch.cos(2 * x) + torch.cos(2 * y))
                * (torch.cos(2 * z) + 2.0) + background_pressure)
    return velocity, pressure


def build_taylor_green_3d(cfg: TaylorGreen3DConfig) -> Scene:
    dtype = cfg.solver.torch_dtype
    side = cfg.side
    dx = side / cfg.resolution
    fluid = lattice_block([0.0] * 3, [side] * 3, dx, dtype=dtype)
    velocity, pressure = taylor_green_3d_fields(fluid, cfg.velocity, cfg.rest_density, cfg.background_pressure)
    state = _assemble(fluid, [], rest_density=cfg.rest_density, spacing=dx, fluid_velocity=velocity,
                      fluid_pressure=pressure)
    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.viscosity, free_surface=False,
                        background_pressure=cfg.background_pressure)
    step = _make_step(cfg.solver, dx, 3, eisph, None)
    return Scene("taylor-green-3d", cfg, state, step, Domain((0.0,) * 3, (side,) * 3, True), None, dx,
                 cfg.velocity, 0.0, cfg.t_end, cfg.solver)


# --------------------------------------------------------------------------------------------- LDC 3D


@dataclass(frozen=True)
class LidDrivenCavity3DConfig:
    """The lid-driven cavity ``[0, 1]^2`` extruded along a periodic z (LagrangeBench LDC 3D).

    Attributes:
        resolution: particles across the cavity (24). depth: periodic z length [m] (0.5).
        lid_velocity: [m/s] along +x at y = 1. reynolds: Re = U / nu (100). rest_density: [kg/m^3].
        background_pressure: mean fluid pressure [Pa]; unset: ``rho_0 U^2`` (see ``LidDrivenCavityConfig``).
        t_end: [s]. The lid moves over the cavity only (``cavity_walls``).
        solver: h = dx by default (support 2 dx, about 33 neighbours): at 24 particles across and the
            2D cavity's 2.6 dx the lid's corners let fluid into the walls within a few seconds
            (``datasets/ldc3d/README.md``). The walls keep jax-sph's three layers.
    """

    resolution: int = 24
    depth: float = 0.5
    lid_velocity: float = 1.0
    reynolds: float = 100.0
    rest_density: float = 1.0
    background_pressure: float | None = None
    t_end: float = 10.0
    solver: SolverSettings = field(default_factory=lambda: SolverSettings(viscosity_form="morris",
                                                                         smoothing_length_ratio=1.0))

    def __post_init__(self) -> None:
        owner = "lid-driven-cavity-3d"
        _require(self.resolution >= 8, owner, "resolution", "an integer >= 8", self.resolution)
        _require(self.reynolds > 0, owner, "reynolds", "> 0", self.reynolds)
        _require(self.background_pressure is None or self.background_pressure >= 0, owner, "background_pressure",
                 ">= 0 (or unset)", self.background_pressure)
        cells = self.depth * self.resolution
        _require(self.depth > 0 and abs(cells - round(cells)) < 1e-6, owner, "depth",
                 "a whole number of particle spacings (1 / resolution)", self.depth)


def build_lid_driven_cavity_3d(cfg: LidDrivenCavity3DConfig) -> Scene:
    dtype = cfg.solver.torch_dtype
    dx = 1.0 / cfg.resolution
    layers = _dataset_wall_layers(cfg.solver)
    z = lattice_block([0.0], [cfg.depth], dx, dtype=dtype)[:, 0]
    fluid = lattice_block([0.0, 0.0, 0.0], [1.0, 1.0, cfg.depth], dx, dtype=dtype)
    ring = wall_layers_around([0.0, 0.0], [1.0, 1.0], dx, layers, open_top=False, dtype=dtype)
    # Extrude the 2D wall ring along z, z varying slowest (as lattice_block).
    box = torch.cat([ring.repeat(z.shape[0], 1), z.repeat_interleave(ring.shape[0]).unsqueeze(1)], dim=1)
    p_bg = cavity_background_pressure(cfg)
    state = _assemble(fluid, cavity_walls(box, cfg.lid_velocity), rest_density=cfg.rest_density, spacing=dx,
                      fluid_pressure=torch.full((fluid.shape[0],), p_bg, dtype=dtype))
    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.lid_velocity / cfg.reynolds, free_surface=False,
                        background_pressure=p_bg)
    step = _make_step(cfg.solver, dx, 3, eisph, None)
    thick = layers * dx
    domain = Domain((-thick, -thick, 0.0), (1.0 + thick, 1.0 + thick, cfg.depth), (False, False, True))
    return Scene("lid-driven-cavity-3d", cfg, state, step, domain, ((0.0, 0.0, 0.0), (1.0, 1.0, cfg.depth)), dx,
                 cfg.lid_velocity, 0.0, cfg.t_end, cfg.solver)


DATASET_SCENES: dict[str, tuple[type, Callable[[object], Scene]]] = {
    "reverse-poiseuille": (ReversePoiseuilleConfig, build_reverse_poiseuille),
    "dam-break-tank": (DamBreakTankConfig, build_dam_break_tank),
    "taylor-green-3d": (TaylorGreen3DConfig, build_taylor_green_3d),
    "lid-driven-cavity-3d": (LidDrivenCavity3DConfig, build_lid_driven_cavity_3d),
}
