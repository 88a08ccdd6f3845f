"""Built-in scenes: typed configs (SI units) and the builders that turn them into particles.

A ``Scene`` is everything a run needs: the initial ``ParticleState``, the ``EISPHStep``, the
neighbour-search ``Domain``, the closed region the fluid must stay in, and the scales used for the
time step and the blow-up checks.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor

from torchsph.eisph.config import EISPHConfig, ViscosityForm
from torchsph.eisph.forces import BodyForce
from torchsph.eisph.step import EISPHStep
from torchsph.neighbours.domain import Domain
from torchsph.particles.kinds import ParticleKind
from torchsph.particles.state import ParticleState
from torchsph.scene.map_walls import WallModel, map_boundary, open_tank, tank_map_bounds
from torchsph.scene.sampling import lattice_block, wall_layers_around
from torchsph.sph.kernels import KERNELS, kernel_from_name

__all__ = [
    "SolverSettings", "Scene", "HydrostaticConfig", "DamBreakConfig", "PoiseuilleConfig", "TaylorGreenConfig",
    "LidDrivenCavityConfig", "SCENES", "build_scene", "default_config",
]

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def _require(ok: bool, owner: str, name: str, allowed: str, value: object) -> None:
    if not ok:
        raise ValueError(f"{owner}.{name} must be {allowed}, got {value!r}")


@dataclass(frozen=True)
class SolverSettings:
    """Numerical choices of a run.

    Attributes:
        kernel: one of ``KERNELS`` (``wendland_c2``, ``wendland_c4``, ``cubic_spline``, ``quintic_spline``).
        smoothing_length_ratio: h / dx, in (0.8, 3].
        integrator: ``symplectic-euler``, ``rk2`` or ``rk4``.
        cfl: advective Courant number C in dt <= C h / max(U, U_ref), in (0, 1].
        dt: fixed time step [s] instead of the adaptive one (warned about when beyond a limit).
        viscosity_form: ``cleary`` (design notes, factor 2(d+2)), ``morris`` or ``normalised`` (Morris with
            the exact second moment, ``ViscosityForm.NORMALISED``).
        dtype: ``float64`` or ``float32``.
        skin_ratio: Verlet skin / support radius, in [0, 1].
        artificial_viscosity: alpha of the artificial viscosity (``EISPHConfig.artificial_viscosity``), >= 0.
        pressure_sweeps: Jacobi sweeps of the pressure equation per step (``EISPHConfig.pressure_sweeps``),
            an integer >= 1; 1 is EISPH as published.
    """

    kernel: str = "wendland_c2"
    smoothing_length_ratio: float = 1.3
    integrator: str = "symplectic-euler"
    cfl: float = 0.1
    dt: float | None = None
    viscosity_form: str = "cleary"
    dtype: str = "float64"
    skin_ratio: float = 0.4
    artificial_viscosity: float = 0.0
    pressure_sweeps: int = 1

    def __post_init__(self) -> None:
        owner = "solver"
        _require(isinstance(self.pressure_sweeps, int) and not isinstance(self.pressure_sweeps, bool)
                 and self.pressure_sweeps >= 1, owner, "pressure_sweeps", "an integer >= 1", self.pressure_sweeps)
        _require(self.artificial_viscosity >= 0, owner, "artificial_viscosity", ">= 0", self.artificial_viscosity)
        _require(self.kernel in KERNELS, owner, "kernel", f"one of {sorted(KERNELS)}", self.kernel)
        _require(0.8 < self.smoothing_length_ratio <= 3.0, owner, "smoothing_length_ratio", "in (0.8, 3]",
                 self.smoothing_length_ratio)
        _require(self.integrator in ("symplectic-euler", "rk2", "rk4"), owner, "integrator",
                 "one of symplectic-euler, rk2, rk4", self.integrator)
        _require(0 < self.cfl <= 1, owner, "cfl", "in (0, 1]", self.cfl)
        _require(self.dt is None or (self.dt > 0 and math.isfinite(self.dt)), owner, "dt", "a finite value > 0",
                 self.dt)
        _require(self.viscosity_form in ("cleary", "morris", "normalised"), owner, "viscosity_form",
                 "cleary, morris or normalised",
                 self.viscosity_form)
        _require(self.dtype in _DTYPES, owner, "dtype", "float32 or float64", self.dtype)
        _require(0 <= self.skin_ratio <= 1, owner, "skin_ratio", "in [0, 1]", self.skin_ratio)

    @property
    def torch_dtype(self) -> torch.dtype:
        return _DTYPES[self.dtype]


@dataclass(frozen=True)
class Scene:
    """A built scene, ready to run.

    Attributes:
        name: the scene's name.
        config: the typed config it was built from.
        state: initial particles.
        step: the EISPH step (config, kernel, body force).
        domain: neighbour-search domain (periodic axes), or ``None`` for free space.
        bounds: ``(lower, upper)`` the fluid must stay inside [m], or ``None``.
        particle_spacing: dx [m].
        reference_speed: U_ref [m/s]; caps dt and scales the blow-up check.
        max_body_acceleration: largest body-force magnitude [m/s^2].
        t_end: default end time [s].
        solver: numerical settings.
        spill_height: the top [m] of an open tank's walls, along the last axis (up); ``None`` for a
            closed scene. Fluid outside ``bounds`` above it went over a wall rather than through one:
            the run takes it out (``simulate`` freezes it where it left and counts it in
            ``RunStats.spilled``) instead of stopping. Below it, fluid outside ``bounds`` is a blow-up.
    """

    name: str
    config: object
    state: ParticleState
    step: EISPHStep
    domain: Domain | None
    bounds: tuple[tuple[float, ...], tuple[float, ...]] | None
    particle_spacing: float
    reference_speed: float
    max_body_acceleration: float
    t_end: float
    solver: SolverSettings
    spill_height: float | None = None


def _assemble(fluid: Tensor, walls: list[tuple[Tensor, ParticleKind, tuple[float, ...]]], *, rest_density: float,
              spacing: float, fluid_velocity: Tensor | None = None, fluid_pressure: Tensor | None = None) -> ParticleState:
    """One state from fluid positions and wall blocks ``(positions, kind, velocity)``; mass rho_0 dx^d."""
    d = fluid.shape[1]
    positions = [fluid] + [w for w, _, _ in walls]
    kinds = [torch.full((fluid.shape[0],), int(ParticleKind.FLUID), dtype=torch.int64)]
    velocities = [torch.zeros_like(fluid) if fluid_velocity is None else fluid_velocity]
    for w, kind, vel in walls:
        kinds.append(torch.full((w.shape[0],), int(kind), dtype=torch.int64))
        velocities.append(torch.tensor(vel, dtype=fluid.dtype).expand(w.shape[0], d).clone())
    position = torch.cat(positions)
    pressure = position.new_zeros(position.shape[0])
    if fluid_pressure is not None:
        pressure[: fluid.shape[0]] = fluid_pressure
    return ParticleState.create(position, mass=rest_density * spacing**d, density=rest_density,
                                velocity=torch.cat(velocities), pressure=pressure, kind=torch.cat(kinds))


def _make_step(solver: SolverSettings, spacing: float, dim: int, eisph: EISPHConfig,
               body_force: BodyForce | tuple[float, ...] | None,
               tank: tuple[WallModel, float, float] | None = None) -> EISPHStep:
    """The scene's step; ``tank = (model, length, wall_height)`` [m] adds an open tank as a map boundary."""
    kernel = kernel_from_name(solver.kernel, solver.smoothing_length_ratio * spacing, dim)
    eisph = dataclasses.replace(eisph, viscosity_form=ViscosityForm(solver.viscosity_form),
                                artificial_viscosity=solver.artificial_viscosity,
                                pressure_sweeps=solver.pressure_sweeps)
    boundaries = ()
    if tank is not None and tank[0] is not WallModel.PARTICLES:
        model, length, height = tank
        boundaries = (map_boundary(open_tank(length, dim), kernel, model, spacing=spacing,
                                   bounds=tank_map_bounds(length, height, kernel, spacing), slip=eisph.wall_slip),)
    return EISPHStep(eisph, kernel, body_force=body_force, boundaries=boundaries)


def _check_walls(owner: str, walls: str) -> None:
    _require(walls in {m.value for m in WallModel}, owner, "walls", "particles, density-map or volume-map", walls)


def _wall_layers(solver: SolverSettings) -> int:
    support = KERNELS[solver.kernel](solver.smoothing_length_ratio, 2).support_radius  # in units of dx
    return int(math.ceil(support - 1e-9))


# --------------------------------------------------------------------------------------------- hydrostatic


@dataclass(frozen=True)
class HydrostaticConfig:
    """A tank of water at rest.

    Attributes:
        resolution: particles over the water depth H.
        depth: H [m]. width: tank width [m].
        gravity: g [m/s^2] (acts along -y). rest_density: [kg/m^3]. viscosity: nu [m^2/s].
        t_end: [s]; default 20 sqrt(H / g).
        walls: ``particles`` (Adami et al. 2012), ``density-map`` (Koschier & Bender 2017) or
            ``volume-map`` (Bender et al. 2019); see ``torchsph.scene.map_walls``.
    """

    resolution: int = 40
    depth: float = 1.0
    width: float = 1.0
    gravity: float = 9.81
    rest_density: float = 1000.0
    viscosity: float = 1e-6
    t_end: float | None = None
    walls: str = "particles"
    # A tank at rest has nothing to damp its acoustic and particle-scale noise but the numerics:
    # alpha = 0.5 settles it to max|u| < 0.005 sqrt(gH) (benchmarks/validation.py).
    solver: SolverSettings = field(default_factory=lambda: SolverSettings(artificial_viscosity=0.5))

    def __post_init__(self) -> None:
        _require(self.resolution >= 4, "hydrostatic", "resolution", "an integer >= 4", self.resolution)
        for name in ("depth", "width", "gravity", "rest_density"):
            _require(getattr(self, name) > 0, "hydrostatic", name, "> 0", getattr(self, name))
        _check_walls("hydrostatic", self.walls)


def build_hydrostatic(cfg: HydrostaticConfig) -> Scene:
    dtype = cfg.solver.torch_dtype
    dx = cfg.depth / cfg.resolution
    fluid = lattice_block([0.0, 0.0], [cfg.width, cfg.depth], dx, dtype=dtype)
    model = WallModel(cfg.walls)
    walls = []
    if model is WallModel.PARTICLES:
        walls = [(wall_layers_around([0.0, 0.0], [cfg.width, 1.25 * cfg.depth], dx, _wall_layers(cfg.solver),
                                     dtype=dtype), ParticleKind.WALL, (0.0, 0.0))]
    p0 = cfg.rest_density * cfg.gravity * (cfg.depth - fluid[:, 1])
    state = _assemble(fluid, walls, rest_density=cfg.rest_density, spacing=dx, fluid_pressure=p0)
    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.viscosity)
    step = _make_step(cfg.solver, dx, 2, eisph, (0.0, -cfg.gravity), tank=(model, cfg.width, 1.25 * cfg.depth))
    t_end = cfg.t_end if cfg.t_end is not None else 20.0 * math.sqrt(cfg.depth / cfg.gravity)
    return Scene("hydrostatic", cfg, state, step, None, ((0.0, 0.0), (cfg.width, 1.25 * cfg.depth)), dx,
                 math.sqrt(2.0 * cfg.gravity * cfg.depth), cfg.gravity, t_end, cfg.solver)


# --------------------------------------------------------------------------------------------- dam break


@dataclass(frozen=True)
class DamBreakConfig:
    """The Martin & Moyce (1952) collapsing column: width a, height n^2 a, in a tank.

    Attributes:
        resolution: particles across the column width a.
        column_width: a [m] (Martin & Moyce: 2.25 in = 0.05715 m).
        column_height: [m]; default 2 a (n^2 = 2).
        tank_length: [m]; default 5.366 a. tank_height: wall height [m]; default 3 a.
        gravity, rest_density, viscosity: as in the other scenes (SI).
        t_end: [s]; default T = t sqrt(2 g / a) = 8.
        walls: ``particles``, ``density-map`` or ``volume-map`` (as ``HydrostaticConfig.walls``).
    """

    resolution: int = 25
    column_width: float = 0.05715
    column_height: float | None = None
    tank_length: float | None = None
    tank_height: float | None = None
    gravity: float = 9.81
    rest_density: float = 1000.0
    viscosity: float = 1e-6
    t_end: float | None = None
    walls: str = "particles"
    # alpha = 0.1 puts the surge front on Martin & Moyce's data (RMS 0.07 at 25 particles across,
    # 0.20 without: the front then runs ahead, see benchmarks/validation.py).
    solver: SolverSettings = field(default_factory=lambda: SolverSettings(artificial_viscosity=0.1))

    def __post_init__(self) -> None:
        _require(self.resolution >= 4, "dam-break", "resolution", "an integer >= 4", self.resolution)
        _require(self.column_width > 0, "dam-break", "column_width", "> 0", self.column_width)
        if self.tank_length is not None:
            _require(self.tank_length >= self.column_width, "dam-break", "tank_length", ">= column_width",
                     self.tank_length)
        _check_walls("dam-break", self.walls)

    @property
    def height(self) -> float:
        return self.column_height if self.column_height is not None else 2.0 * self.column_width

    @property
    def length(self) -> float:
        return self.tank_length if self.tank_length is not None else 5.366 * self.column_width

    @property
    def wall_height(self) -> float:
        return self.tank_height if self.tank_height is not None else max(3.0 * self.column_width, 1.2 * self.height)

    @property
    def time_scale(self) -> float:
        """t sqrt(2 g / a) = T: seconds per unit of Martin & Moyce's time for n^2 = 2."""
        return 1.0 / math.sqrt(2.0 * self.gravity / self.column_width)


def build_dam_break(cfg: DamBreakConfig) -> Scene:
    dtype = cfg.solver.torch_dtype
    a = cfg.column_width
    dx = a / cfg.resolution
    fluid = lattice_block([0.0, 0.0], [a, cfg.height], dx, dtype=dtype)
    model = WallModel(cfg.walls)
    walls = []
    if model is WallModel.PARTICLES:
        walls = [(wall_layers_around([0.0, 0.0], [cfg.length, cfg.wall_height], dx, _wall_layers(cfg.solver),
                                     dtype=dtype), ParticleKind.WALL, (0.0, 0.0))]
    p0 = cfg.rest_density * cfg.gravity * (cfg.height - fluid[:, 1])
    state = _assemble(fluid, walls, rest_density=cfg.rest_density, spacing=dx, fluid_pressure=p0)
    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.viscosity)
    step = _make_step(cfg.solver, dx, 2, eisph, (0.0, -cfg.gravity), tank=(model, cfg.length, cfg.wall_height))
    t_end = cfg.t_end if cfg.t_end is not None else 8.0 * cfg.time_scale
    # The tank is open: spray thrown over a wall top has left it (the backwash of a full-size run
    # throws some over the left wall before t = 1 s), which is not a blow-up.
    return Scene("dam-break", cfg, state, step, None, ((0.0, 0.0), (cfg.length, math.inf)), dx,
                 2.0 * math.sqrt(cfg.gravity * cfg.height), cfg.gravity, t_end, cfg.solver,
                 spill_height=cfg.wall_height)


# --------------------------------------------------------------------------------------------- Poiseuille


@dataclass(frozen=True)
class PoiseuilleConfig:
    """Transient plane Poiseuille flow between walls at y = 0 and y = L (Morris et al. 1997).

    Attributes:
        resolution: particles across the channel width L.
        channel_width: L [m]. channel_length: periodic length along x [m]; default L / 2 (longer where the
            resolution is so coarse that the search radius would not fit twice).
        body_force: F along +x [m/s^2]. viscosity: nu [m^2/s]. rest_density: [kg/m^3].
        t_end: [s]; default 1.0 (steady state: the slowest mode decays as exp(-pi^2 nu t / L^2)).
        solver: the cubic spline at h = 1.3 dx by default: on the lattice this flow keeps, its Morris
            Laplacian of y^2 is exact to 0.02 %, where Wendland C2 at the same h is 3.7 % weak (measured
            here: 4.5 % steady-state error at 16 and at 24 particles across, against 0.85 % and 0.44 %).
    """

    resolution: int = 40
    channel_width: float = 1e-3
    channel_length: float | None = None
    body_force: float = 2e-4
    viscosity: float = 1e-6
    rest_density: float = 1000.0
    t_end: float = 1.0
    solver: SolverSettings = field(
        default_factory=lambda: SolverSettings(kernel="cubic_spline", viscosity_form="morris"))

    def __post_init__(self) -> None:
        _require(self.resolution >= 8, "poiseuille", "resolution", "an integer >= 8", self.resolution)
        _require(self.viscosity > 0, "poiseuille", "viscosity", "> 0", self.viscosity)

    @property
    def max_velocity(self) -> float:
        """u_max = F L^2 / (8 nu) [m/s]."""
        return self.body_force * self.channel_width**2 / (8.0 * self.viscosity)


def build_poiseuille(cfg: PoiseuilleConfig) -> Scene:
    dtype = cfg.solver.torch_dtype
    width = cfg.channel_width
    dx = width / cfg.resolution
    layers = _wall_layers(cfg.solver)
    if cfg.channel_length is not None:
        length = cfg.channel_length
    else:  # L / 2, but long enough for a unique minimum image of the search radius (support + skin)
        support = KERNELS[cfg.solver.kernel](cfg.solver.smoothing_length_ratio, 2).support_radius * dx
        length = max(0.5 * width, 2.0 * (1.0 + cfg.solver.skin_ratio) * support + dx)
    length = max(round(length / dx), 1) * dx
    fluid = lattice_block([0.0, 0.0], [length, width], dx, dtype=dtype)
    bottom = lattice_block([0.0, -layers * dx], [length, 0.0], dx, dtype=dtype)
    top = lattice_block([0.0, width], [length, width + layers * dx], dx, dtype=dtype)
    state = _assemble(fluid, [(torch.cat([bottom, top]), ParticleKind.WALL, (0.0, 0.0))],
                      rest_density=cfg.rest_density, spacing=dx)
    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.viscosity, free_surface=False)
    step = _make_step(cfg.solver, dx, 2, eisph, (cfg.body_force, 0.0))
    domain = Domain((0.0, -layers * dx), (length, width + layers * dx), (True, False))
    return Scene("poiseuille", cfg, state, step, domain, None, dx, cfg.max_velocity, cfg.body_force, cfg.t_end,
                 cfg.solver)


# --------------------------------------------------------------------------------------------- Taylor–Green


@dataclass(frozen=True)
class TaylorGreenConfig:
    """2D Taylor–Green vortex on the periodic unit square, Re = U L / nu.

    Attributes:
        resolution: particles per side. velocity: U [m/s]. reynolds: Re. rest_density: [kg/m^3].
        background_pressure: mean pressure [Pa] (the level is free in a periodic box).
        shifting: Fickian shifting coefficient A (Lind et al. 2012; D = A h |u| dt); 0 is purely Lagrangian.
        t_end: [s].
    """

    resolution: int = 50
    velocity: float = 1.0
    reynolds: float = 100.0
    rest_density: float = 1.0
    background_pressure: float = 0.0
    # A = 6 keeps the vortex's stretched particle distribution regular (with A = 2 the disorder
    # dissipates 9.7 % of the energy by t = 1 on 32 x 32; A = 10 injects 14 % on 50 x 50).
    shifting: float = 6.0
    t_end: float = 1.0
    # The normalised Morris Laplacian: the plain forms carry the kernel's 3.7 % quadrature bias at
    # every resolution (Morris: 1.2 % at 50 x 50 but 2.5 % at 100 x 100, from too little dissipation).
    # RK4 with it, the shift taken at the start of each step: 1.8 % (50 x 50), 0.4 % (100 x 100) to t = 1.
    solver: SolverSettings = field(
        default_factory=lambda: SolverSettings(viscosity_form="normalised", integrator="rk4"))

    def __post_init__(self) -> None:
        _require(self.shifting >= 0, "taylor-green", "shifting", ">= 0", self.shifting)
        _require(self.resolution >= 8, "taylor-green", "resolution", "an integer >= 8", self.resolution)
        _require(self.reynolds > 0, "taylor-green", "reynolds", "> 0", self.reynolds)

    @property
    def viscosity(self) -> float:
        return self.velocity * 1.0 / self.reynolds

    @property
    def decay_rate(self) -> float:
        """b in u ~ exp(b t): -8 pi^2 nu / L^2 [1/s]."""
        return -8.0 * math.pi**2 * self.viscosity


def taylor_green_velocity(position: Tensor, amplitude: float) -> Tensor:
    """u = -U cos(2 pi x) sin(2 pi y), v = U sin(2 pi x) cos(2 pi y) [m/s] at ``position [N, 2]``."""
    x, y = position[:, 0] * (2 * math.pi), position[:, 1] * (2 * math.pi)
    return torch.stack([-amplitude * torch.cos(x) * torch.sin(y), amplitude * torch.sin(x) * torch.cos(y)], dim=1)


def build_taylor_green(cfg: TaylorGreenConfig) -> Scene:
    dtype = cfg.solver.torch_dtype
    dx = 1.0 / cfg.resolution
    fluid = lattice_block([0.0, 0.0], [1.0, 1.0], dx, dtype=dtype)
    velocity = taylor_green_velocity(fluid, cfg.velocity)
    x, y = fluid[:, 0] * (4 * math.pi), fluid[:, 1] * (4 * math.pi)
    pressure = -0.25 * cfg.rest_density * cfg.velocity**2 * (torch.cos(x) + torch.cos(y)) + cfg.background_pressure
    state = _assemble(fluid, [], rest_density=cfg.rest_density, spacing=dx, fluid_velocity=velocity,
                      fluid_pressure=pressure)
    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.viscosity, free_surface=False,
                        background_pressure=cfg.background_pressure, shifting=cfg.shifting)
    step = _make_step(cfg.solver, dx, 2, eisph, None)
    return Scene("taylor-green", cfg, state, step, Domain.unit_box(2, periodic=True), None, dx, cfg.velocity, 0.0,
                 cfg.t_end, cfg.solver)


# --------------------------------------------------------------------------------------------- cavity


@dataclass(frozen=True)
class LidDrivenCavityConfig:
    """The lid-driven cavity on the unit square (Ghia, Ghia & Shin 1982), lid along +x at y = 1.

    Attributes:
        resolution: particles per side. lid_velocity: [m/s]. reynolds: Re = U L / nu.
        rest_density: [kg/m^3].
        background_pressure: mean fluid pressure [Pa] (a closed box leaves the level free); unset:
            ``rho_0 U^2``, about the pressure range of the flow, so the pressure stays positive. At 0 the
            negative pressure under the lid opens voids there (tensile instability) within 1.5 s.
        t_end: [s].
    """

    resolution: int = 50
    lid_velocity: float = 1.0
    reynolds: float = 100.0
    rest_density: float = 1.0
    background_pressure: float | None = None
    t_end: float = 10.0
    solver: SolverSettings = field(default_factory=lambda: SolverSettings(viscosity_form="morris"))

    def __post_init__(self) -> None:
        _require(self.resolution >= 8, "lid-driven-cavity", "resolution", "an integer >= 8", self.resolution)
        _require(self.reynolds > 0, "lid-driven-cavity", "reynolds", "> 0", self.reynolds)
        _require(self.background_pressure is None or self.background_pressure >= 0, "lid-driven-cavity",
                 "background_pressure", ">= 0 (or unset)", self.background_pressure)


def cavity_background_pressure(cfg: "LidDrivenCavityConfig") -> float:
    """A cavity config's mean fluid pressure [Pa]: its ``background_pressure``, unset ``rho_0 U^2``."""
    if cfg.background_pressure is None:
        return cfg.rest_density * cfg.lid_velocity**2
    return cfg.background_pressure


def cavity_walls(box: Tensor, lid_velocity: float) -> list[tuple[Tensor, ParticleKind, tuple[float, ...]]]:
    """The wall blocks of the unit cavity from its closed wall ring ``box`` ``[M, d]``: walls and lid.

    The lid is every wall particle above ``y = 1``: the full width of the box, as jax-sph lays it out
    (the dataset export keeps that row). Only its part over the cavity, ``0 < x < 1``, slides at
    ``lid_velocity`` along +x; its ends over the side walls are ``MOVING_WALL`` at rest. A lid that
    also slides over the side walls drags the fluid in the downstream corner into the wall (in the
    LDC 2D recipe a particle left the cavity at step 43).
    """
    d = box.shape[1]
    is_lid = box[:, 1] > 1.0
    over_cavity = (box[:, 0] > 0.0) & (box[:, 0] < 1.0)
    moving = tuple([lid_velocity] + [0.0] * (d - 1))
    return [(box[~is_lid], ParticleKind.WALL, (0.0,) * d),
            (box[is_lid & over_cavity], ParticleKind.MOVING_WALL, moving),
            (box[is_lid & ~over_cavity], ParticleKind.MOVING_WALL, (0.0,) * d)]


def build_lid_driven_cavity(cfg: LidDrivenCavityConfig) -> Scene:
    dtype = cfg.solver.torch_dtype
    dx = 1.0 / cfg.resolution
    layers = _wall_layers(cfg.solver)
    fluid = lattice_block([0.0, 0.0], [1.0, 1.0], dx, dtype=dtype)
    box = wall_layers_around([0.0, 0.0], [1.0, 1.0], dx, layers, open_top=False, dtype=dtype)
    p_bg = cavity_background_pressure(cfg)
    state = _assemble(fluid, cavity_walls(box, cfg.lid_velocity), rest_density=cfg.rest_density, spacing=dx,
                      fluid_pressure=torch.full((fluid.shape[0],), p_bg, dtype=dtype))
    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.lid_velocity / cfg.reynolds, free_surface=False,
                        background_pressure=p_bg)
    step = _make_step(cfg.solver, dx, 2, eisph, None)
    return Scene("lid-driven-cavity", cfg, state, step, None, ((0.0, 0.0), (1.0, 1.0)), dx, cfg.lid_velocity, 0.0,
                 cfg.t_end, cfg.solver)


SCENES: dict[str, tuple[type, Callable[[object], Scene]]] = {
    "hydrostatic": (HydrostaticConfig, build_hydrostatic),
    "dam-break": (DamBreakConfig, build_dam_break),
    "poiseuille": (PoiseuilleConfig, build_poiseuille),
    "taylor-green": (TaylorGreenConfig, build_taylor_green),
    "lid-driven-cavity": (LidDrivenCavityConfig, build_lid_driven_cavity),
}

# The LagrangeBench dataset geometries (torchsph/scene/dataset_scenes.py builds on the helpers above).
from torchsph.scene.dataset_scenes import DATASET_SCENES  # noqa: E402

SCENES.update(DATASET_SCENES)

# The general scene described by a file (fluid blocks and walls as shapes): torchsph/scene/custom.py.
from torchsph.scene.custom import CUSTOM_SCENES  # noqa: E402

SCENES.update(CUSTOM_SCENES)


def default_config(name: str) -> object:
    """The default typed config of a built-in scene."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; built-in scenes: {', '.join(SCENES)}")
    return SCENES[name][0]()


def build_scene(config: object) -> Scene:
    """Build the scene a typed config describes."""
    for cls, builder in SCENES.values():
        if isinstance(config, cls):
            return builder(config)
    raise ValueError(f"not a scene config: {type(config).__name__}")
