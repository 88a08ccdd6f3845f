"""The one reduction over neighbours."""

from __future__ import annotations

from torch import Tensor

from torchsph.neighbours.pairs import NeighbourPairs

__all__ = ["sum_over_neighbours"]


def sum_over_neighbours(values_ij: Tensor, pairs: NeighbourPairs, num_particles: int) -> Tensor:
    """``out[i] = sum_j values_ij`` over the pairs with receiver ``i``. Shapes ``[E, ...] -> [N, ...]``.

    Uses ``index_add`` (out of place, so autograd sees no in-place write). On CUDA, ``index_add`` is
    nondeterministic unless ``torch.use_deterministic_algorithms(True)`` is set.
    """
    out = values_ij.new_zeros((num_particles, *values_ij.shape[1:]))
    return out.index_add(0, pairs.receiver, values_ij)
