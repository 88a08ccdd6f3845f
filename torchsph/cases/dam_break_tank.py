"""LagrangeBench's 2D dam break (DAM 2D): a column L x H in a *closed* tank with g = 1 (Colagrossi &
Landrini 2003). The ``dam-break`` case is Martin & Moyce's open tank and sets dx from the column width."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import torch
from torch import Tensor

from torchsph.cases._common import build_dtype, dataset_wall_layers
from torchsph.cases.case import Case
from torchsph.checks import require
from torchsph.datasets.export import CaseExport, innermost_layer_mask, wall_thickness
from torchsph.eisph.config import EISPHConfig
from torchsph.eisph.forces import ConstantAcceleration
from torchsph.particles.kinds import ParticleKind
from torchsph.scene.assemble import assemble_state
from torchsph.scene.sampling import lattice_block, wall_layers_around
from torchsph.scene.scene import Scene, SolverSettings, WALL_CONTACT

__all__ = ["DamBreakTankConfig", "build_dam_break_tank", "CASE"]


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

    SCENE: ClassVar[str] = "dam-break-tank"

    particle_spacing: float = 0.02
    column_length: float = 2.0
    column_height: float = 1.0
    tank_length: float = 5.366
    tank_height: float = 2.0
    gravity: float = 1.0
    rest_density: float = 1.0
    viscosity: float = 5e-5
    t_end: float = 12.0
    # The wall contact: without it the impact on the far wall lets fluid through the walls at t = 2.96 s
    # (dx = 0.025, alpha = 0.02; docs/validation.md §4).
    solver: SolverSettings = field(default_factory=lambda: SolverSettings(artificial_viscosity=0.1,
                                                                          wall_contact=WALL_CONTACT))

    def __post_init__(self) -> None:
        owner = "dam-break-tank"
        for name in ("particle_spacing", "column_length", "column_height", "tank_length", "tank_height",
                     "gravity", "rest_density", "t_end"):
            require(getattr(self, name) > 0, f"{owner}.{name}", "> 0", getattr(self, name))
        require(self.viscosity >= 0, f"{owner}.viscosity", ">= 0", self.viscosity)
        require(self.column_length / self.particle_spacing >= 4, f"{owner}.column_length",
                ">= 4 particle spacings", self.column_length)
        require(self.column_height / self.particle_spacing >= 4, f"{owner}.column_height",
                ">= 4 particle spacings", self.column_height)
        require(self.tank_length >= self.column_length, f"{owner}.tank_length", ">= column_length",
                self.tank_length)
        require(self.tank_height >= self.column_height, f"{owner}.tank_height", ">= column_height",
                self.tank_height)

    @property
    def reference_speed(self) -> float:
        """sqrt(2 g H) [m/s], LagrangeBench's u_ref."""
        return math.sqrt(2.0 * self.gravity * self.column_height)


def build_dam_break_tank(cfg: DamBreakTankConfig, *, device: torch.device | str | None = None,
                         dtype: torch.dtype | None = None) -> Scene:
    dtype = build_dtype(cfg, dtype)
    dx = cfg.particle_spacing
    fluid = lattice_block([0.0, 0.0], [cfg.column_length, cfg.column_height], dx, dtype=dtype, device=device)
    walls = wall_layers_around([0.0, 0.0], [cfg.tank_length, cfg.tank_height], dx, dataset_wall_layers(cfg.solver),
                               open_top=False, dtype=dtype, device=device)
    p0 = cfg.rest_density * cfg.gravity * (cfg.column_height - fluid[:, 1])
    state = assemble_state(fluid, [(walls, ParticleKind.WALL, (0.0, 0.0))], rest_density=cfg.rest_density,
                           spacing=dx, fluid_pressure=p0)
    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.viscosity)
    return Scene("dam-break-tank", cfg, state, None, ((0.0, 0.0), (cfg.tank_length, cfg.tank_height)), dx,
                 2.0 * cfg.reference_speed, cfg.gravity, cfg.t_end, cfg.solver, eisph,
                 body_force=(0.0, -cfg.gravity))


def initial_dam_break_tank(scene: Scene, fluid_position: Tensor) -> tuple[Tensor, Tensor]:
    """Rest at the hydrostatic pressure of the column, ``rho g (H - y)``, at moved fluid positions."""
    cfg: DamBreakTankConfig = scene.config
    pressure = cfg.rest_density * cfg.gravity * (cfg.column_height - fluid_position[:, 1]).clamp_min(0.0)
    return torch.zeros_like(fluid_position), pressure


def export_dam_break_tank(scene: Scene) -> CaseExport:
    """LagrangeBench DAM: the walls' innermost layer, the outer wall corner moved to 0, gravity in ``force.py``."""
    cfg: DamBreakTankConfig = scene.config
    state = scene.state.in_id_order()
    upper = (cfg.tank_length, cfg.tank_height)
    thick = wall_thickness(scene, (0.0, 0.0))
    keep = innermost_layer_mask(state.position, state.kind, (0.0, 0.0), upper, scene.particle_spacing,
                                (False, False))
    return CaseExport("DAM", (thick, thick), tuple((0.0, u + 2 * thick) for u in upper), (False, False, False),
                      keep, ConstantAcceleration((0.0, -cfg.gravity)), cfg.gravity, cfg.viscosity,
                      cfg.reference_speed, True)


CASE = Case("dam-break-tank", DamBreakTankConfig, build_dam_break_tank, export=export_dam_break_tank,
            initial_fields=initial_dam_break_tank)
