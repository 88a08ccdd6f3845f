"""The shipped reference tables (``torchsph/data/*.csv``) and case-agnostic measures of a state."""

from __future__ import annotations

import csv
from importlib import resources

import torch
from torch import Tensor

from torchsph.eisph.config import EISPHConfig
from torchsph.neighbours.pairs import find_pairs
from torchsph.particles.state import ParticleState
from torchsph.sph.kernels import Kernel
from torchsph.sph.operators import pair_geometry

__all__ = ["reference_table", "kinetic_energy", "wall_force", "shepard_velocity"]


def reference_table(name: str) -> tuple[list[str], list[list[str]]]:
    """Rows of a shipped reference CSV (``#`` lines are the source notes)."""
    text = resources.files("torchsph.data").joinpath(name).read_text()
    rows = [r for r in csv.reader(line for line in text.splitlines() if line and not line.startswith("#"))]
    return rows[0], rows[1:]


def kinetic_energy(state: ParticleState) -> float:
    """Total fluid kinetic energy sum m |u|^2 / 2 [J]."""
    f = state.is_fluid
    return float(0.5 * (state.mass[f] * (state.velocity[f] ** 2).sum(dim=1)).sum())


def wall_force(state: ParticleState, kernel: Kernel, config: EISPHConfig, *, wall_mask: Tensor) -> Tensor:
    """Pressure force of the fluid on the wall particles in ``wall_mask`` [N] (2D: per unit depth), ``[d]``.

    The reaction of the wall part of the symmetric pressure-gradient sum:
    ``F = sum_{i fluid} sum_{w} m_i m_w (p_i/rho_i^2 + p_w/rho_w^2) ∇_i W_iw``.
    """
    pairs = find_pairs(state.position, cutoff=kernel.support_radius)
    h = kernel.smoothing_length
    geometry = pair_geometry(pairs, kernel, eta_sq=config.eta_sq_ratio * h * h)
    rho = torch.full_like(state.mass, config.rest_density)
    use = state.is_fluid[pairs.receiver] & wall_mask[pairs.sender]
    p_rho = state.pressure / rho**2
    coeff = (state.mass[pairs.receiver] * state.mass[pairs.sender]
             * (p_rho[pairs.receiver] + p_rho[pairs.sender]))[use]
    return (coeff.unsqueeze(1) * geometry.grad_w_ij[use]).sum(dim=0)


def shepard_velocity(points: Tensor, position: Tensor, velocity: Tensor, kernel: Kernel) -> Tensor:
    """Kernel-weighted velocity at ``points`` ``[P, d]``: ``sum_j u_j W_pj / sum_j W_pj`` [m/s], ``[P, d]``.

    The Shepard-normalised interpolation (Shepard 1968; Randles & Libersky 1996) over the particles
    ``position`` ``[N, d]`` with ``velocity`` ``[N, d]``; a point with no particle in reach gets NaN.
    """
    p = points.shape[0]
    pairs = find_pairs(torch.cat([points, position]), cutoff=kernel.support_radius)
    use = (pairs.receiver < p) & (pairs.sender >= p)
    receiver, sender = pairs.receiver[use], pairs.sender[use] - p
    w = kernel.w(pairs.dist[use])
    weight = position.new_zeros(p).index_add_(0, receiver, w)
    total = position.new_zeros(p, velocity.shape[1]).index_add_(0, receiver, w.unsqueeze(1) * velocity[sender])
    return total / weight.unsqueeze(1)
