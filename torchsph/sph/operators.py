"""SPH operators shared by every scheme, evaluated over neighbour pairs.

References:
    Monaghan (2005), Smoothed particle hydrodynamics, Rep. Prog. Phys. 68:1703,
    doi:10.1088/0034-4885/68/8/R01.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from torchsph.backend import gather_rows, scaled_rows
from torchsph.neighbours.distance import rowwise_dot
from torchsph.neighbours.pairs import NeighbourPairs
from torchsph.sph.kernels import Kernel
from torchsph.sph.scatter import sum_over_neighbours

__all__ = ["PairGeometry", "pair_geometry", "summation_density", "rowwise_dot"]


@dataclass(frozen=True)
class PairGeometry:
    """Kernel quantities of every pair, computed once per evaluation and shared by all passes.

    Attributes:
        pairs: the pairs they belong to.
        w_ij: ``[E]`` ``W(r_ij)`` [m^-d].
        grad_w_ij: ``[E, d]`` ``∇_i W_ij`` [m^-(d+1)].
        laplacian_ij: ``[E]`` ``(r_ij · ∇_i W_ij) / (r_ij^2 + η^2)`` (<= 0) [m^-(d+2)], the pair weight
            of the Brookshaw / Shao & Lo Laplacian.
        clipped_ij: ``[E]`` ``(dW/dr / r) / (r_ij^2 + η^2)`` [m^-(d+4)], so that
            ``(u_ij · r_ij) / (r^2 + η^2) ∇_i W_ij = clipped_ij (u_ij · r_ij) r_ij``.
    """

    pairs: NeighbourPairs
    w_ij: Tensor
    grad_w_ij: Tensor
    laplacian_ij: Tensor
    clipped_ij: Tensor


def pair_geometry(pairs: NeighbourPairs, kernel: Kernel, *, eta_sq: float) -> PairGeometry:
    """Kernel value, gradient and Laplacian weights of every pair.

    Args:
        pairs: pairs with ``r_ij`` and ``dist`` at the positions of interest.
        kernel: the smoothing kernel.
        eta_sq: the clip ``η^2`` [m^2] that keeps ``1/(r^2 + η^2)`` finite.
    """
    dist = pairs.dist
    # Finite at r = 0 (the kernel's closed form or limit); every use multiplies it by r_ij.
    w_ij, dw_dr_over_r = kernel.w_and_dw_dr_over_r(dist)
    dist_sq = dist * dist
    clipped = dw_dr_over_r / (dist_sq + eta_sq)
    return PairGeometry(
        pairs=pairs,
        w_ij=w_ij,
        grad_w_ij=scaled_rows(dw_dr_over_r, pairs.r_ij),
        laplacian_ij=clipped * dist_sq,
        clipped_ij=clipped,
    )


def summation_density(mass: Tensor, geometry: PairGeometry, kernel: Kernel) -> Tensor:
    """``rho_i = m_i W(0) + sum_j m_j W_ij`` [kg/m^3]. Shapes: mass ``[N]`` -> ``[N]``.

    References:
        Monaghan (2005), eq. (2.7).
    """
    pairs = geometry.pairs
    values = gather_rows(mass, pairs.sender) * geometry.w_ij
    return mass * kernel.w_zero + sum_over_neighbours(values, pairs, mass.shape[0])
