"""The explicit pressure of EISPH and the pressure-gradient acceleration."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchsph.backend import gather_rows, scaled_rows
from torchsph.neighbours.pairs import NeighbourPairs
from torchsph.sph.operators import PairGeometry, rowwise_dot
from torchsph.sph.scatter import sum_over_neighbours, sum_weighted_senders

__all__ = ["velocity_and_position_divergence", "PoissonSystem", "poisson_system", "jacobi_sweep", "jacobi_diagonal",
           "jacobi_update",
           "explicit_pressure", "pressure_acceleration"]


def velocity_and_position_divergence(
    velocity: Tensor, volume: Tensor, geometry: PairGeometry
) -> tuple[Tensor, Tensor]:
    """``(∇·u)_i = sum_j V_j (u_j - u_i)·∇_i W_ij`` [1/s] and ``(∇·r)_i = -sum_j V_j r_ij·∇_i W_ij`` [-].

    Both from one pass over the pairs. ``∇·r`` is about d in the bulk and drops at a free surface.

    References:
        Monaghan (2005), Rep. Prog. Phys. 68:1703, eq. (4.5) (difference form of the divergence);
        Lee et al. (2008), J. Comput. Phys. 227:8417 (position divergence as free-surface marker).
    """
    pairs = geometry.pairs
    n = velocity.shape[0]
    v_j = gather_rows(volume, pairs.sender)
    u_ji = gather_rows(velocity, pairs.sender) - gather_rows(velocity, pairs.receiver)
    div_u = v_j * rowwise_dot(u_ji, geometry.grad_w_ij)
    r_dot_grad = v_j * rowwise_dot(pairs.r_ij, geometry.grad_w_ij)
    # Two [E] sums cost less than stacking the columns into one [E, 2] sum; the sign of ∇·r is
    # taken on the [N] sum.
    return sum_over_neighbours(div_u, pairs, n), -sum_over_neighbours(r_dot_grad, pairs, n)


@dataclass(frozen=True)
class PoissonSystem:
    """The pressure Poisson equation of one EISPH step, ``sum_j A_ij (p_i - p_j) = B_i``.

    Attributes:
        pairs: the pairs ``a_ij`` belongs to.
        a_ij: ``[E]`` ``A_ij = 8 m_j / (rho*_i + rho*_j)^2 (r_ij·∇W_ij) / (r_ij^2 + eta^2)`` (<= 0).
        a_sum: ``[N]`` ``sum_j A_ij``.
        source: ``[N]`` ``B_i = (rho_0 - rho*_i) / (rho_0 dt^2)``.
    """

    pairs: NeighbourPairs
    a_ij: Tensor
    a_sum: Tensor
    source: Tensor


def poisson_system(intermediate_density: Tensor, mass: Tensor, geometry: PairGeometry, *,
                   rest_density: float | Tensor, dt: float | Tensor) -> PoissonSystem:
    """The coefficients of the pressure Poisson equation at the intermediate density.

    Args:
        intermediate_density: ``[N]`` rho* from the continuity equation (walls: rho_0) [kg/m^3].
        mass: ``[N]`` [kg].
        geometry: pair geometry.
        rest_density: rho_0 [kg/m^3] (a float, or a scalar tensor to differentiate).
        dt: the time step [s].

    References:
        Bui & Nguyen (2017), Int. J. Solids Struct. 125:244, eqs. (76)-(82); Laplacian of Shao & Lo
        (2003), Adv. Water Resour. 26:787.
    """
    pairs = geometry.pairs
    rho_i = gather_rows(intermediate_density, pairs.receiver)
    rho_j = gather_rows(intermediate_density, pairs.sender)
    # The constant scales the [N] masses before the gather (the same values, one product per particle).
    a_ij = gather_rows(8.0 * mass, pairs.sender) / (rho_i + rho_j) ** 2 * geometry.laplacian_ij
    a_sum = sum_over_neighbours(a_ij, pairs, intermediate_density.shape[0])
    source = (rest_density - intermediate_density) / (rest_density * dt * dt)
    return PoissonSystem(pairs, a_ij, a_sum, source)


def jacobi_sweep(system: PoissonSystem, pressure: Tensor, boundary_weight: Tensor | None = None,
                 boundary_pressure_sum: Tensor | None = None) -> Tensor:
    """``p_i = (B_i + sum_j A_ij p_j) / sum_j A_ij`` [Pa]: one Jacobi sweep from ``pressure`` ``[N]``.

    Map boundaries are one more neighbour (Koschier & Bender 2017; Bender et al. 2019):
    ``boundary_weight`` ``[N]`` ``sum_b A_ib`` (<= 0) joins ``sum_j A_ij``, and
    ``boundary_pressure_sum`` ``[N]`` ``sum_b A_ib p_b`` joins ``sum_j A_ij p_j``
    (``torchsph.eisph.map_boundaries.boundary_pressure_sums``; both or neither).
    Particles without neighbours get p = 0. Several sweeps on one system: ``jacobi_diagonal`` once,
    then ``jacobi_update`` per sweep (the same values).
    """
    a_sum = system.a_sum
    ap_sum = sum_weighted_senders(system.a_ij, pressure, system.pairs)
    if boundary_weight is not None:
        a_sum = a_sum + boundary_weight
        ap_sum = ap_sum + boundary_pressure_sum
    return jacobi_update(system.source, ap_sum, *jacobi_diagonal(a_sum))


def jacobi_diagonal(a_sum: Tensor) -> tuple[Tensor, Tensor]:
    """``(connected, safe)``, ``[N]`` each, of the diagonal ``sum_j A_ij`` of a Jacobi sweep: whether a
    particle has neighbours, and the diagonal where it has (-1 elsewhere, never divided by 0)."""
    # sum_j A_ij ~ -S / rho_0 with S h^2 ~ 4.5 in the bulk; a tiny sum means no neighbours.
    connected = a_sum < -1e-12 * a_sum.abs().max().clamp_min(1e-300)
    return connected, torch.where(connected, a_sum, -1.0)


def jacobi_update(source: Tensor, ap_sum: Tensor, connected: Tensor, safe: Tensor) -> Tensor:
    """``p_i = (B_i + sum_j A_ij p_j) / sum_j A_ij`` [Pa] ``[N]`` with the diagonal of ``jacobi_diagonal``;
    0 where a particle has no neighbours."""
    return torch.where(connected, (source + ap_sum) / safe, 0.0)


def explicit_pressure(
    previous_pressure: Tensor,
    intermediate_density: Tensor,
    mass: Tensor,
    geometry: PairGeometry,
    *,
    rest_density: float | Tensor,
    dt: float | Tensor,
    boundary_weight: Tensor | None = None,
    boundary_pressure_sum: Tensor | None = None,
) -> Tensor:
    """One Jacobi sweep of the pressure Poisson equation from the previous pressures [Pa].

    ``p_i = (B_i + sum_j A_ij p_j^n) / sum_j A_ij`` with
    ``A_ij = 8 m_j / (rho*_i + rho*_j)^2 (r_ij·∇W_ij) / (r_ij^2 + eta^2)`` (<= 0) and
    ``B_i = (rho_0 - rho*_i) / (rho_0 dt^2)`` (``poisson_system``, ``jacobi_sweep``). Particles
    without neighbours get p = 0.

    Args:
        previous_pressure: ``[N]`` p^n of every particle (walls: their extrapolated pressure) [Pa].
        intermediate_density, mass, geometry, rest_density, dt: as ``poisson_system``.
        boundary_weight, boundary_pressure_sum: the map boundaries' terms, as ``jacobi_sweep``.

    References:
        Nomeritae, Daly, Grimaldi & Bui (2016), Adv. Water Resour. 97:156,
        doi:10.1016/j.advwatres.2016.09.008; as written in Bui & Nguyen (2017), Int. J. Solids
        Struct. 125:244, eqs. (76)-(82); Laplacian of Shao & Lo (2003), Adv. Water Resour. 26:787.
    """
    system = poisson_system(intermediate_density, mass, geometry, rest_density=rest_density, dt=dt)
    return jacobi_sweep(system, previous_pressure, boundary_weight, boundary_pressure_sum)


def pressure_acceleration(pressure: Tensor, density: Tensor, mass: Tensor, geometry: PairGeometry) -> Tensor:
    """``-(∇p / rho)_i = -sum_j m_j (p_i / rho_i^2 + p_j / rho_j^2) ∇_i W_ij`` [m/s^2], ``[N, d]``.

    The symmetric form: pair forces are antisymmetric, so total momentum is conserved.

    References:
        Monaghan (1992), Annu. Rev. Astron. Astrophys. 30:543, doi:10.1146/annurev.aa.30.090192.002551.
    """
    pairs = geometry.pairs
    p_over_rho_sq = pressure / (density * density)
    coeff = gather_rows(-mass, pairs.sender) * (
        gather_rows(p_over_rho_sq, pairs.receiver) + gather_rows(p_over_rho_sq, pairs.sender)
    )
    return sum_over_neighbours(scaled_rows(coeff, geometry.grad_w_ij), pairs, pressure.shape[0])
