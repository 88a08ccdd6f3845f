"""The lid-driven cavity extruded along a periodic z (LagrangeBench LDC 3D)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch

from torchsph.cases._cavity import (cavity_background_pressure, cavity_export, cavity_metrics, cavity_row,
                                    cavity_walls, ghia_centrelines)
from torchsph.cases._common import build_dtype, dataset_wall_layers, with_solver
from torchsph.cases.case import Case
from torchsph.checks import require
from torchsph.datasets.export import CaseExport
from torchsph.eisph.config import EISPHConfig
from torchsph.neighbours.domain import Domain
from torchsph.scene.assemble import assemble_state
from torchsph.scene.sampling import lattice_block, wall_layers_around
from torchsph.scene.scene import Scene, SolverSettings

__all__ = ["LidDrivenCavity3DConfig", "build_lid_driven_cavity_3d", "validate", "CASE"]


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

    SCENE: ClassVar[str] = "lid-driven-cavity-3d"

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
        require(self.resolution >= 8, f"{owner}.resolution", "an integer >= 8", self.resolution)
        require(self.reynolds > 0, f"{owner}.reynolds", "> 0", self.reynolds)
        for name in ("lid_velocity", "rest_density", "t_end"):
            require(getattr(self, name) > 0, f"{owner}.{name}", "> 0", getattr(self, name))
        require(self.background_pressure is None or self.background_pressure >= 0, f"{owner}.background_pressure",
                ">= 0 (or unset)", self.background_pressure)
        cells = self.depth * self.resolution
        require(self.depth > 0 and abs(cells - round(cells)) < 1e-6, f"{owner}.depth",
                "a whole number of particle spacings (1 / resolution)", self.depth)


def build_lid_driven_cavity_3d(cfg: LidDrivenCavity3DConfig, *, device: torch.device | str | None = None,
                               dtype: torch.dtype | None = None) -> Scene:
    dtype = build_dtype(cfg, dtype)
    dx = 1.0 / cfg.resolution
    layers = dataset_wall_layers(cfg.solver)
    z = lattice_block([0.0], [cfg.depth], dx, dtype=dtype, device=device)[:, 0]
    fluid = lattice_block([0.0, 0.0, 0.0], [1.0, 1.0, cfg.depth], dx, dtype=dtype, device=device)
    ring = wall_layers_around([0.0, 0.0], [1.0, 1.0], dx, layers, open_top=False, dtype=dtype, device=device)
    # Extrude the 2D wall ring along z, z varying slowest (as lattice_block).
    box = torch.cat([ring.repeat(z.shape[0], 1), z.repeat_interleave(ring.shape[0]).unsqueeze(1)], dim=1)
    p_bg = cavity_background_pressure(cfg)
    state = assemble_state(fluid, cavity_walls(box, cfg.lid_velocity), rest_density=cfg.rest_density, spacing=dx,
                           fluid_pressure=torch.full((fluid.shape[0],), p_bg, dtype=dtype, device=device))
    eisph = EISPHConfig(rest_density=cfg.rest_density, viscosity=cfg.lid_velocity / cfg.reynolds, free_surface=False,
                        background_pressure=p_bg)
    thick = layers * dx
    domain = Domain((-thick, -thick, 0.0), (1.0 + thick, 1.0 + thick, cfg.depth), (False, False, True))
    return Scene("lid-driven-cavity-3d", cfg, state, domain, ((0.0, 0.0, 0.0), (1.0, 1.0, cfg.depth)), dx,
                 cfg.lid_velocity, 0.0, cfg.t_end, cfg.solver, eisph)


def validate(resolution: int = 24, integrator: str | None = None, t_end: float = 20.0, average: float = 5.0,
             **solver: Any) -> dict:
    """The LDC 3D cavity (periodic z) against Ghia et al. (1982), Re = 100: its z-averaged centrelines.

    As ``torchsph.cases.lid_driven_cavity.validate``, with this case's default solver (h = dx). At
    Re = 100 the spanwise-periodic flow stays two-dimensional, so the 2D reference holds.
    """
    cfg = with_solver(LidDrivenCavity3DConfig(resolution=resolution, t_end=t_end), integrator, solver)
    return cavity_row("lid-driven-cavity-3d", build_lid_driven_cavity_3d(cfg),
                      "RMS(u, v - Ghia) / U on the z-averaged centrelines", average)


def export_lid_driven_cavity_3d(scene: Scene) -> CaseExport:
    return cavity_export(scene, scene.config.depth)


CASE = Case("lid-driven-cavity-3d", LidDrivenCavity3DConfig, build_lid_driven_cavity_3d, metrics=cavity_metrics,
            export=export_lid_driven_cavity_3d, reference=ghia_centrelines)
