"""The reference path: every primitive of ``torchsph.backend`` as plain torch, on any device.

These are the definitions the fast paths (``torchsph.backend.cpu``) must reproduce: no numpy, no
complex views, no private API. Every device but the CPU runs them, and so does the CPU under
``TORCHSPH_REFERENCE=1`` or ``torchsph.backend.reference_path()``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["gather_rows", "gather_values", "scaled_rows", "where_rows", "true_indices", "indices_at_most",
           "is_ascending", "total_and_max", "empty_bytes", "sqrt_with_zero_gradient", "repeated_values",
           "sorted_insertion_points"]


def gather_values(values: Tensor, index: Tensor, *, out: Tensor | None = None) -> Tensor:
    """``values.index_select(0, index)`` for 1-D ``values`` and ``index``, optionally into ``out``."""
    return torch.index_select(values, 0, index) if out is None else torch.index_select(values, 0, index, out=out)


def gather_rows(values: Tensor, index: Tensor) -> Tensor:
    """``[N, ...]`` values at ``[E]`` indices -> ``[E, ...]``."""
    return values.index_select(0, index)


def scaled_rows(scale: Tensor, vectors: Tensor) -> Tensor:
    """``scale[..., None] * vectors``: ``[..., d]`` vectors times ``[...]`` factors."""
    return scale.unsqueeze(-1) * vectors


def where_rows(mask: Tensor, rows: Tensor, other: Tensor | float) -> Tensor:
    """``torch.where(mask[:, None], rows, other)`` for an ``[N]`` mask and ``[N, d]`` rows."""
    return torch.where(mask.unsqueeze(-1), rows, other)


def true_indices(mask: Tensor) -> Tensor:
    """``[K]`` int64 ascending indices of the true entries of the 1-D bool ``mask``."""
    return torch.nonzero(mask).view(-1)


def indices_at_most(values: Tensor, bound: Tensor, mask: Tensor | None = None) -> Tensor:
    """``[K]`` int64 ascending indices of ``values <= bound``; ``mask`` receives the comparison."""
    if mask is None:
        mask = torch.empty(values.shape, dtype=torch.bool, device=values.device)
    return true_indices(torch.le(values.detach(), bound.to(values.device), out=mask))


def is_ascending(key: Tensor) -> bool:
    """Whether the 1-D ``key`` never decreases."""
    return key.shape[0] < 2 or bool((key[1:] >= key[:-1]).all())


def total_and_max(values: Tensor) -> tuple[int, int]:
    """``(sum, max)`` of a non-empty 1-D integer tensor, with one device sync."""
    total, largest = torch.stack([values.sum(), values.max()]).tolist()
    return int(total), int(largest)


def empty_bytes(nbytes: int, device: torch.device) -> Tensor:
    """An uninitialised ``[nbytes]`` uint8 buffer."""
    return torch.empty(nbytes, dtype=torch.uint8, device=device)


def sqrt_with_zero_gradient(sq: Tensor) -> Tensor:
    """``sqrt(sq)`` for ``sq >= 0`` with a zero (finite) derivative at 0."""
    positive = sq > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def repeated_values(values: Tensor, counts: Tensor, total: int) -> Tensor:
    """``[total]``: each entry of the 1-D ``values`` repeated ``counts`` times, in order (``total`` =
    ``counts.sum()``)."""
    return torch.repeat_interleave(values, counts, output_size=total)


def sorted_insertion_points(sorted_values: Tensor, queries: Tensor, dtype: torch.dtype) -> Tensor:
    """For each query, the number of entries of the ascending 1-D ``sorted_values`` below it, as ``dtype``."""
    return torch.searchsorted(sorted_values, queries.to(sorted_values.dtype)).to(dtype)
