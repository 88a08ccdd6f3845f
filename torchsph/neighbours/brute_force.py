"""O(N^2) reference neighbour search, for tests and tiny systems."""

from __future__ import annotations

import torch
from torch import Tensor

from torchsph.neighbours.domain import Domain
from torchsph.neighbours.distance import pair_distance
from torchsph.neighbours.pairs import NeighbourPairs

__all__ = ["brute_force_pairs"]


def brute_force_pairs(position: Tensor, *, cutoff: float, domain: Domain | None = None) -> NeighbourPairs:
    """Every directed pair with ``|r_ij| < cutoff`` by comparing all ``N^2`` pairs, same layout as ``find_pairs``."""
    n = position.shape[0]
    i, j = torch.meshgrid(torch.arange(n, device=position.device), torch.arange(n, device=position.device),
                          indexing="ij")
    i, j = i.reshape(-1), j.reshape(-1)
    off = i != j
    i, j = i[off], j[off]
    r_ij = position[i] - position[j]
    if domain is not None:
        r_ij = domain.minimum_image(r_ij)
    dist = pair_distance(r_ij)
    keep = dist < cutoff
    return NeighbourPairs(i[keep], j[keep], r_ij[keep], dist[keep], n, float(cutoff), domain)
