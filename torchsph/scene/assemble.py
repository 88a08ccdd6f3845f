"""One ``ParticleState`` from sampled fluid positions and blocks of wall particles."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from torchsph.particles.kinds import ParticleKind
from torchsph.particles.state import ParticleState

__all__ = ["WallParticles", "assemble_state"]

#: a block of wall particles: positions ``[M, d]`` [m], their kind, their rigid velocity ``[d]`` [m/s]
WallParticles = tuple[Tensor, ParticleKind, tuple[float, ...]]


def assemble_state(fluid: Tensor, walls: Sequence[WallParticles], *, rest_density: float, spacing: float,
                   fluid_velocity: Tensor | None = None, fluid_pressure: Tensor | None = None) -> ParticleState:
    """The state of fluid positions ``[F, d]`` and wall blocks, fluid rows first; mass rho_0 dx^d [kg].

    Every tensor follows ``fluid``'s dtype and device. Walls start at p = 0; the fluid at
    ``fluid_pressure`` ``[F]`` [Pa] (default 0) with ``fluid_velocity`` ``[F, d]`` [m/s] (default rest).
    """
    d = fluid.shape[1]
    device = fluid.device
    positions = [fluid] + [w for w, _, _ in walls]
    kinds = [torch.full((fluid.shape[0],), int(ParticleKind.FLUID), dtype=torch.int64, device=device)]
    velocities = [torch.zeros_like(fluid) if fluid_velocity is None else fluid_velocity]
    for w, kind, vel in walls:
        kinds.append(torch.full((w.shape[0],), int(kind), dtype=torch.int64, device=device))
        velocities.append(torch.tensor(vel, dtype=fluid.dtype, device=device).expand(w.shape[0], d).clone())
    position = torch.cat(positions)
    pressure = position.new_zeros(position.shape[0])
    if fluid_pressure is not None:
        pressure[: fluid.shape[0]] = fluid_pressure
    return ParticleState.create(position, mass=rest_density * spacing**d, density=rest_density,
                                velocity=torch.cat(velocities), pressure=pressure, kind=torch.cat(kinds))
