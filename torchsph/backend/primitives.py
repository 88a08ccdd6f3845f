"""The backend's primitives: each one the CPU fast path (``torchsph.backend.cpu``) where
``fast_paths`` allows it, else the plain-torch reference (``torchsph.backend.reference``).

Physics and search code call these by name; neither path changes a value (see the modules).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchsph.backend import cpu, reference
from torchsph.backend.autograd import tracks_derivatives
from torchsph.backend.switch import fast_paths, fast_paths_enabled

__all__ = ["gather_rows", "gather_values", "scaled_rows", "where_rows", "true_indices", "indices_at_most",
           "is_ascending", "total_and_max", "empty_bytes", "complex_rows", "safe_sqrt", "untraced", "repeated_values",
           "sorted_insertion_points"]


def gather_rows(values: Tensor, index: Tensor) -> Tensor:
    """``values.index_select(0, index)``: ``[N, ...]`` values at ``[E]`` indices -> ``[E, ...]``.
    Differentiable with respect to ``values``."""
    return cpu.gather_rows(values, index) if fast_paths(values) else reference.gather_rows(values, index)


def gather_values(values: Tensor, index: Tensor, *, out: Tensor | None = None) -> Tensor:
    """``values.index_select(0, index)`` for 1-D ``values`` ``[N]`` and ``index`` ``[E]`` -> ``[E]``,
    optionally into ``out`` (then not differentiable)."""
    if fast_paths(values):
        return cpu.gather_values(values, index, out=out)
    return reference.gather_values(values, index, out=out)


def scaled_rows(scale: Tensor, vectors: Tensor) -> Tensor:
    """``scale[..., None] * vectors``: each ``[E, d]`` row times its ``[E]`` factor -> ``[E, d]``
    (any leading shape). Differentiable in both arguments."""
    return cpu.scaled_rows(scale, vectors) if fast_paths(vectors) else reference.scaled_rows(scale, vectors)


def where_rows(mask: Tensor, rows: Tensor, other: Tensor | float) -> Tensor:
    """``torch.where(mask[:, None], rows, other)``: the ``[N, d]`` rows where the ``[N]`` bool ``mask``
    holds, else ``other`` (``[N, d]`` rows, or a Python number). Differentiable in ``rows`` and ``other``."""
    return cpu.where_rows(mask, rows, other) if fast_paths(rows) else reference.where_rows(mask, rows, other)


def true_indices(mask: Tensor) -> Tensor:
    """``[K]`` int64 indices of the true entries of the 1-D bool ``mask`` ``[E]``, ascending."""
    return cpu.true_indices(mask) if fast_paths(mask) else reference.true_indices(mask)


def indices_at_most(values: Tensor, bound: Tensor, mask: Tensor | None = None) -> Tensor:
    """``[K]`` int64 ascending indices of the entries of the 1-D ``values`` ``[E]`` that are ``<= bound``
    (a 0-d tensor of their dtype); ``mask`` (bool ``[E]``, optional) receives the comparison."""
    if fast_paths(values):
        return cpu.indices_at_most(values, bound, mask)
    return reference.indices_at_most(values, bound, mask)


def is_ascending(key: Tensor) -> bool:
    """Whether ``key`` ``[N]`` never decreases (then a stable sort by it is the identity)."""
    return cpu.is_ascending(key) if fast_paths(key) else reference.is_ascending(key)


def total_and_max(values: Tensor) -> tuple[int, int]:
    """``(sum, max)`` of a non-empty ``[N]`` integer tensor as Python ints."""
    return cpu.total_and_max(values) if fast_paths(values) else reference.total_and_max(values)


def empty_bytes(nbytes: int, device: torch.device) -> Tensor:
    """An uninitialised ``[nbytes]`` uint8 buffer on ``device``."""
    if torch.device(device).type == "cpu" and fast_paths_enabled():
        return cpu.empty_bytes(nbytes, device)
    return reference.empty_bytes(nbytes, device)


def complex_rows(rows: Tensor) -> Tensor | None:
    """``[M, 2]`` float rows as ``[M]`` complex numbers (a view) where the fast paths pack 2D rows
    so, else ``None`` (the reference path works per axis)."""
    return cpu.complex_rows(rows) if fast_paths(rows) else None


def untraced(tensor: Tensor) -> bool:
    """Whether a fast path may skip what only derivatives need: fast paths on for ``tensor`` and no
    autograd mode traces it (``tracks_derivatives``)."""
    return fast_paths(tensor) and not tracks_derivatives(tensor)


def safe_sqrt(sq: Tensor) -> Tensor:
    """``sqrt(sq)`` for ``sq >= 0`` ``[E]`` with a finite (zero) derivative at 0; a plain square root
    where no derivative is traced (two masked selects fewer per pair, the same values)."""
    return torch.sqrt(sq) if untraced(sq) else reference.sqrt_with_zero_gradient(sq)


def repeated_values(values: Tensor, counts: Tensor, total: int) -> Tensor:
    """``[total]``: each entry of the 1-D ``values`` ``[K]`` repeated ``counts`` ``[K]`` (int64) times, in
    order; ``total`` is ``counts.sum()``."""
    if fast_paths(values) and counts.device.type == "cpu":
        return cpu.repeated_values(values, counts, total)
    return reference.repeated_values(values, counts, total)


def sorted_insertion_points(sorted_values: Tensor, queries: Tensor, dtype: torch.dtype) -> Tensor:
    """``[Q]`` ``dtype``: for each of the 1-D integer ``queries`` the number of entries of the ascending
    1-D ``sorted_values`` below it (``torch.searchsorted``, left side)."""
    if fast_paths(sorted_values) and queries.device.type == "cpu":
        return cpu.sorted_insertion_points(sorted_values, queries, dtype)
    return reference.sorted_insertion_points(sorted_values, queries, dtype)
