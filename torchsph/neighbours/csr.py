"""The receivers' CSR row pointer of a pair list: the pairs of receiver ``i`` are ``rows[i]:rows[i + 1]``."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

from torchsph.backend import PairIndexCache, fast_paths, is_ascending, row_pointer_dtype, sorted_insertion_points

if TYPE_CHECKING:
    from torchsph.neighbours.pairs import NeighbourPairs

__all__ = ["PairIndexCache", "receiver_row_pointer", "sorted_receiver_row_pointer", "row_pointer_dtype"]


def receiver_row_pointer(pairs: NeighbourPairs) -> Tensor | None:
    """The receivers' CSR row pointer ``[N + 1]``: the pairs of receiver ``i`` are
    ``rows[i]:rows[i + 1]``. Cached with the index lists; ``None`` where it does not apply: only the
    backend's fast paths read it (``torchsph.backend.csr``), so not where they are off (another device,
    the reference path forced), under torch.compile, for pairs not sorted by receiver or no pairs."""
    if not fast_paths(pairs.receiver) or torch.compiler.is_compiling() or pairs.num_pairs == 0:
        return None
    cache = pairs.index_cache
    if cache.row_pointer is None:
        cache.row_pointer = _receiver_rows(pairs.receiver, pairs.num_particles)
    return cache.row_pointer if isinstance(cache.row_pointer, Tensor) else None


def sorted_receiver_row_pointer(pairs: NeighbourPairs) -> Tensor | None:
    """``receiver_row_pointer`` of pairs known to be sorted by receiver (``find_pairs``'s): built by one
    binary search per particle in the receivers, without checking their order."""
    if not fast_paths(pairs.receiver) or torch.compiler.is_compiling() or pairs.num_pairs == 0:
        return None
    cache = pairs.index_cache
    if cache.row_pointer is None:
        with torch.no_grad():
            n = pairs.num_particles
            queries = torch.arange(n + 1, dtype=pairs.receiver.dtype, device=pairs.receiver.device)
            cache.row_pointer = sorted_insertion_points(pairs.receiver, queries,
                                                        row_pointer_dtype(pairs.num_pairs, n))
    return cache.row_pointer if isinstance(cache.row_pointer, Tensor) else None


def _receiver_rows(receiver: Tensor, num_particles: int) -> Tensor | bool:
    """CSR row pointer of sorted receivers (int32 where it fits); ``False`` unless sorted and in range."""
    with torch.no_grad():
        e = receiver.shape[0]
        if not is_ascending(receiver) or int(receiver[0]) < 0 or int(receiver[-1]) >= num_particles:
            return False
        rows = torch.zeros(num_particles + 1, dtype=row_pointer_dtype(e, num_particles), device=receiver.device)
        rows[1:] = torch.cumsum(torch.bincount(receiver, minlength=num_particles), 0)
        return rows

