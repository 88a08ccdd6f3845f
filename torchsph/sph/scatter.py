"""The one reduction over neighbours, and its weighted form.

``index_add`` over the receivers is the reduction's definition and its reference path (every device
but the CPU, and the CPU under ``TORCHSPH_REFERENCE=1``). On the CPU the backend computes the same
sums as CSR products over the receivers' rows (``torchsph.backend.csr``), deterministic and equal
to ``index_add``'s to rounding; under ``torch.compile`` as segment sums over the same rows
(``torch.segment_reduce``, bitwise ``index_add``'s sums), on the row pointer that ``CompiledStep``
builds outside the graph (``prepare_compiled_sums``). Without it (padded pairs, not sorted) the graph
keeps ``index_add``.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from torchsph.backend import (gather_rows, receiver_sum, tracks_derivatives, weighted_sender_matrix,
                              weighted_sender_sum)
from torchsph.neighbours.csr import receiver_row_pointer
from torchsph.neighbours.pairs import NeighbourPairs

__all__ = ["sum_over_neighbours", "sum_weighted_senders", "weighted_senders", "receiver_row_pointer",
           "prepare_compiled_sums"]


def sum_over_neighbours(values_ij: Tensor, pairs: NeighbourPairs, num_particles: int) -> Tensor:
    """``out[i] = sum_j values_ij`` over the pairs with receiver ``i``. Shapes ``[E, ...] -> [N, ...]``.

    Differentiable (the gradient of a sum over receivers is a gather). On CUDA, ``index_add`` is
    nondeterministic unless ``torch.use_deterministic_algorithms(True)`` is set.
    """
    if _serves(values_ij, pairs, num_particles):
        receiver_row_pointer(pairs)  # built into the index cache once per list
        out = receiver_sum(values_ij, pairs.receiver, num_particles, pairs.index_cache)
        if out is not None:
            return out
    out = values_ij.new_zeros((num_particles, *values_ij.shape[1:]))
    return out.index_add(0, pairs.receiver, values_ij)


def sum_weighted_senders(weight_ij: Tensor, values: Tensor, pairs: NeighbourPairs) -> Tensor:
    """``out[i] = sum_j weight_ij values[j]``: ``[E]`` weights, ``[N]`` or ``[N, C]`` values -> like ``values``.

    A sparse matrix-vector product over the pairs, e.g. ``sum_j A_ij p_j`` of a Jacobi sweep.
    Differentiable in both arguments.
    """
    if _serves(weight_ij, pairs, values.shape[0]):
        receiver_row_pointer(pairs)
        out = weighted_sender_sum(weight_ij, values, pairs.receiver, pairs.sender, pairs.index_cache)
        if out is not None:
            return out
    gathered = gather_rows(values, pairs.sender)
    weights = weight_ij if values.dim() == 1 else weight_ij.unsqueeze(1)
    return sum_over_neighbours(weights * gathered, pairs, values.shape[0])


def weighted_senders(weight_ij: Tensor, pairs: NeighbourPairs) -> Callable[..., Tensor]:
    """``(values, plus=None) -> plus + sum_weighted_senders(weight_ij, values, pairs)`` for the same
    weights and many values (the sweeps of one Jacobi solve, ``plus`` their source): where the backend
    serves it, the CSR matrix of the weights is made once and ``plus`` joins its product (the same
    products and sums, bitwise); elsewhere each call is ``sum_weighted_senders``, then ``plus +``."""
    matrix = None
    if _serves(weight_ij, pairs, pairs.num_particles):
        receiver_row_pointer(pairs)
        matrix = weighted_sender_matrix(weight_ij, pairs.sender, pairs.num_particles, pairs.index_cache)

    def reference(values: Tensor, plus: Tensor | None = None) -> Tensor:
        out = sum_weighted_senders(weight_ij, values, pairs)
        return out if plus is None else plus + out

    if matrix is None:
        return reference

    def product(values: Tensor, plus: Tensor | None = None) -> Tensor:
        if (values.dtype != weight_ij.dtype or values.device != weight_ij.device
                or values.shape[0] != pairs.num_particles or tracks_derivatives(values)
                or (plus is not None and (values.dim() != 1 or plus.shape != values.shape
                                          or plus.dtype != values.dtype or tracks_derivatives(plus)))):
            return reference(values, plus)
        return matrix @ values if plus is None else torch.addmv(plus, matrix, values)

    return product


def prepare_compiled_sums(pairs: NeighbourPairs) -> tuple[Tensor, ...]:
    """Build, outside a compiled region, what the compiled sums over ``pairs`` read: the receivers'
    row pointer (``[N + 1]``, int32 where it fits). Returns the ``[E]`` tensors among them, to be
    marked dynamic along E: none (the row pointer's size is the particles'). Without a row pointer
    (the reference path, pairs not sorted by receiver) the compiled step keeps ``index_add``.
    """
    receiver_row_pointer(pairs)
    return ()


def _serves(values_ij: Tensor, pairs: NeighbourPairs, num_particles: int) -> bool:
    """Whether ``values_ij`` ``[E, ...]`` are per pair of ``pairs`` and summed onto its particles
    (then the index cache of ``pairs`` describes them)."""
    return num_particles == pairs.num_particles and values_ij.shape[0] == pairs.num_pairs
