"""The 3D Taylor–Green vortex on the periodic box ``[0, 2 pi]^3`` (LagrangeBench TGV 3D)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import torch
from torch import Tensor

from torchsph.cases._common import build_dtype
from torchsph.cases.case import Case
from torchsph.checks import require
from torchsph.datasets.export import CaseExport
from torchsph.eisph.config import EISPHConfig
from torchsph.neighbours.domain import Domain
from torchsph.scene.assemble import assemble_state
from torchsph.scene.sampling import lattice_block
from torchsph.scene.scene import Scene, SolverSettings

__all__ = ["TaylorGreen3DConfig", "build_taylor_green_3d", "taylor_green_3d_fields", "CASE"]


@dataclass(frozen=True)
class TaylorGreen3DConfig:
    """3D Taylor–Green vortex on the periodic box ``[0, 2 pi]^3`` (LagrangeBench TGV 3D).

    Attributes:
        resolution: particles per side (20). velocity: U [m/s] (1). reynolds: Re = U / nu (50, the
            LagrangeBench notebook's value with nu = 0.02). rest_density: [kg/m^3] (1).
        background_pressure: mean pressure [Pa]. t_end: [s] (30).
    """

    SCENE: ClassVar[str] = "taylor-green-3d"

    resolution: int = 20
    velocity: float = 1.0
    reynolds: float = 50.0
    rest_density: float = 1.0
    background_pressure: float = 0.0
    t_end: float = 30.0
    solver: SolverSettings = field(default_factory=lambda: SolverSettings(viscosity_form="normalised"))

    def __post_init__(self) -> None:
        owner = "taylor-green-3d"
        require(self.resolution >= 8, f"{owner}.resolution", "an integer >= 8", self.resolution)
        require(self.reynolds > 0, f"{owner}.reynolds", "> 0", self.reynolds)
        require(self.velocity > 0, f"{owner}.velocity", "> 0", self.velocity)
        for name in ("rest_density", "t_end"):
            require(getattr(self, name) > 0, f"{owner}.{name}", "> 0", getattr(self, name))

    @property
    def viscosity(self) -> float:
        return self.velocity / self.reynolds

    @property
    def side(self) -> float:
        return 2.0 * math.pi


def taylor_green_3d_fields(position: Tensor, amplitude: float, rest_density: float,
                           background_pressure: float = 0.0) -> tuple[Tensor, Tensor]:
    """Velocity ``[N, 3]`` [m/s] and pressure ``[N]`` [Pa] of the 3D Taylor–Green vortex at ``position``.

    ``u = U sin x cos y cos z``, ``v = -U cos x sin y cos z``, ``w = 0``,
    ``p = rho U^2 / 16 (cos 2x + cos 2y) (cos 2z + 2)`` (Brachet et al. 1983).
    """
    x, y, z = position[:, 0], position[:, 1], position[:, 2]
    u = amplitude * torch.sin(x) * torch.cos(y) * torch.cos(z)
    v = -amplitude * torch.cos(x) * torch.sin(y) * torch.cos(z)
    velocity = torch.stack([u, v, torch.zeros_like(u)], dim=1)
    pressure = (rest_density * amplitude**2 / 16.0 * (torch.cos(2 * x) + torch.cos(2 * y))
                * (torch.cos(2 * z) + 2.0) + background_pressure)
    return velocity, pressure


def build_taylor_green_3d(cfg: TaylorGreen3DConfig, *, device: torch.device | str | None = None,
                          dtype: torch.dtype | None = None) -> Scene:
    dtype = build_dtype(cfg, dtype)
    side = cfg.side
    dx = side / cfg.resolution
    fluid = lattice_block([0.0] * 3, [side] * 3, dx, dtype=dtype, device=device)
    velocity, pressure = taylor_green_3d_fields(fluid, cfg.velocity, cfg.rest_density, cfg.background_pressure)
    state = assemble_state(fluid, [], rest_density=cfg.rest_density, spacing=dx, fluid_velocity=velocity,
                           fluid_pressure=pressure)
    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.viscosity, free_surface=False,
                        background_pressure=cfg.background_pressure)
    return Scene("taylor-green-3d", cfg, state, Domain((0.0,) * 3, (side,) * 3, True), None, dx,
                 cfg.velocity, 0.0, cfg.t_end, cfg.solver, eisph)


def initial_taylor_green_3d(scene: Scene, fluid_position: Tensor) -> tuple[Tensor, Tensor]:
    """The vortex's velocity and pressure at moved fluid positions (a dataset seed's start)."""
    cfg: TaylorGreen3DConfig = scene.config
    return taylor_green_3d_fields(fluid_position, cfg.velocity, cfg.rest_density, cfg.background_pressure)


def export_taylor_green_3d(scene: Scene) -> CaseExport:
    """LagrangeBench TGV 3D: the periodic box, all particles fluid."""
    cfg: TaylorGreen3DConfig = scene.config
    all_fluid = torch.ones(scene.state.num_particles, dtype=torch.bool, device=scene.state.position.device)
    return CaseExport("TGV", (0.0,) * 3, ((0.0, cfg.side),) * 3, (True, True, True), all_fluid, None, 0.0,
                      cfg.viscosity, cfg.velocity, False)


CASE = Case("taylor-green-3d", TaylorGreen3DConfig, build_taylor_green_3d, export=export_taylor_green_3d,
            initial_fields=initial_taylor_green_3d)
