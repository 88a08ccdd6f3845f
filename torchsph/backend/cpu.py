"""The CPU fast paths of the row primitives: complex packing of 2D rows, split gathers, numpy views.

Every function here computes what its namesake in ``torchsph.backend.reference`` computes, bitwise
(for finite inputs), and is reached only through ``torchsph.backend.primitives`` for CPU tensors
with the fast paths enabled. Each falls back to the reference where its trick does not apply.

* On the CPU, torch moves and broadcasts short rows one row at a time. A 2D row of two floats is
  one complex number: viewed as such, a gather moves one 8- or 16-byte value per index, a scaling
  is one complex-by-real product per row and a row selection one complex ``where``. Complex-by-real
  multiplies each part by the real factor, so the values are the same (an infinite part times a
  zero imaginary factor would give NaN where the broadcast gives an infinity).
* Torch's CPU ``index_select`` of a 1-D tensor runs on one thread, and so does ``gather`` along its
  only axis; ``gather`` along the second axis of the values expanded to one row per thread (a view)
  splits the same copies across the threads.
* Torch's CPU ``nonzero`` and comparisons cost more than numpy's ``flatnonzero`` and
  ``less_equal`` on the same memory, so selections hand the tensors to numpy (views, no copies)
  wherever no derivative is traced.
* A fresh torch buffer is faulted in 4 KiB pages; numpy asks Linux for transparent huge pages for
  large buffers, so large scratch buffers come from numpy (the tensor shares its memory).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from torchsph.backend import reference
from torchsph.backend.autograd import tracks_derivatives

__all__ = ["gather_rows", "gather_values", "scaled_rows", "where_rows", "true_indices", "indices_at_most",
           "is_ascending", "total_and_max", "empty_bytes", "complex_rows", "repeated_values", "sorted_insertion_points"]


def complex_rows(rows: Tensor, dtypes: tuple[torch.dtype, ...] = (torch.float32, torch.float64)) -> Tensor | None:
    """``rows`` ``[M, 2]`` as ``[M]`` complex numbers (a view), or ``None`` where that does not apply
    (torch.compile, another dtype or shape, a layout a complex view cannot take)."""
    # Under torch.compile the layout tests would break the graph: the compile test comes before them.
    if (rows.dim() != 2 or rows.shape[1] != 2 or rows.dtype not in dtypes or torch.compiler.is_compiling()
            or rows.stride(1) != 1 or rows.stride(0) % 2 or rows.storage_offset() % 2):
        return None
    return torch.view_as_complex(rows)


# Gathers at least this long are split into one row per thread (``gather_values``): torch's own
# parallel grain.
_PARALLEL_GATHER = 1 << 15


def gather_values(values: Tensor, index: Tensor, *, out: Tensor | None = None) -> Tensor:
    """``values.index_select(0, index)`` for 1-D ``values`` and ``index`` (int32 or int64), optionally
    into ``out`` (then not differentiable).

    With several threads and at least ``2^15`` indices, ``gather`` on ``values`` expanded to one row
    per thread. The same values, bitwise; differentiable with respect to ``values`` (without ``out``).
    """
    size = index.shape[0]
    if size < _PARALLEL_GATHER or values.dim() != 1:
        return reference.gather_values(values, index, out=out)
    # A graph being traced keeps index_select (get_num_threads cannot be traced).
    threads = 1 if torch.compiler.is_compiling() else torch.get_num_threads()
    if threads < 2:
        return reference.gather_values(values, index, out=out)
    body = size - size % threads
    rows = values.expand(threads, -1)
    split = index[:body].reshape(threads, -1)
    if out is None and tracks_derivatives(values):
        # out= ops carry no derivatives: the remainder is joined on.
        head = torch.gather(rows, 1, split).view(-1)
        return head if body == size else torch.cat([head, values.index_select(0, index[body:])])
    if out is None:
        out = torch.empty(size, dtype=values.dtype, device=values.device)
    torch.gather(rows, 1, split, out=out[:body].view(threads, -1))
    if body < size:
        torch.index_select(values, 0, index[body:], out=out[body:])
    return out


def gather_rows(values: Tensor, index: Tensor) -> Tensor:
    """``values.index_select(0, index)``: ``[N]`` values through ``gather_values``, ``[N, 2]`` float
    rows as one complex value each (with ``gather_values`` too). Differentiable in ``values``."""
    if values.dim() == 1:
        return gather_values(values, index)
    z = complex_rows(values)
    if z is None:
        return reference.gather_rows(values, index)
    return torch.view_as_real(gather_values(z, index))


# float64 rows up to this many are scaled as complex numbers too; above it the broadcast, which
# torch splits across threads, costs less than a complex128-by-float64 product (docs/performance.md §6).
_COMPLEX_FLOAT64_ROWS = 1 << 16


def scaled_rows(scale: Tensor, vectors: Tensor) -> Tensor:
    """``scale[..., None] * vectors``; 2D float32 vectors, and float64 ones up to ``2^16`` rows, scaled as
    complex numbers. Differentiable in both."""
    dtypes = (torch.float32, torch.float64) if vectors.shape[0] <= _COMPLEX_FLOAT64_ROWS else (torch.float32,)
    z = complex_rows(vectors, dtypes) if scale.dtype == vectors.dtype and scale.dim() == 1 else None
    if z is None:
        return reference.scaled_rows(scale, vectors)
    return torch.view_as_real(z * scale)


def where_rows(mask: Tensor, rows: Tensor, other: Tensor | float) -> Tensor:
    """``torch.where(mask[:, None], rows, other)``; ``[N, 2]`` float rows select one complex number
    per row. Differentiable in ``rows`` and ``other``."""
    z = complex_rows(rows) if mask.dim() == 1 else None
    if z is not None:
        if isinstance(other, Tensor):
            other_z = complex_rows(other, (rows.dtype,)) if other.shape == rows.shape else None
        else:
            other_z = complex(float(other), float(other))  # the number in both parts of every row
        if other_z is not None:
            return torch.view_as_real(torch.where(mask, z, other_z))
    return reference.where_rows(mask, rows, other)


def true_indices(mask: Tensor) -> Tensor:
    """``torch.nonzero(mask).view(-1)`` by numpy's ``flatnonzero`` on a view; a traced or transformed
    mask (``tracks_derivatives``) keeps ``torch.nonzero``."""
    if tracks_derivatives(mask):
        return reference.true_indices(mask)
    return torch.from_numpy(np.flatnonzero(mask.numpy()))


def indices_at_most(values: Tensor, bound: Tensor, mask: Tensor | None = None) -> Tensor:
    """``[K]`` int64 ascending indices of ``values <= bound``, compared by numpy (views); values with
    a derivative to trace compare in torch (the indices are data either way)."""
    if tracks_derivatives(values) or bound.device.type != "cpu":
        return reference.indices_at_most(values, bound, mask)
    if mask is None:
        mask = torch.empty(values.shape, dtype=torch.bool)
    np.less_equal(values.numpy(), bound.numpy(), out=mask.numpy())
    return true_indices(mask)


def is_ascending(key: Tensor) -> bool:
    """Whether the 1-D ``key`` never decreases, in numpy (a view of its memory)."""
    if key.shape[0] < 2:
        return True
    if tracks_derivatives(key):
        return reference.is_ascending(key)
    values = key.numpy()
    return bool((values[1:] >= values[:-1]).all())


def total_and_max(values: Tensor) -> tuple[int, int]:
    """``(sum, max)`` of a non-empty 1-D integer tensor, in numpy (a view)."""
    if tracks_derivatives(values):
        return reference.total_and_max(values)
    array = values.numpy()
    return int(array.sum()), int(array.max())


# Buffers at least this large are allocated by numpy, which asks Linux for transparent huge pages.
_HUGE_PAGE_BYTES = 4 << 20


def empty_bytes(nbytes: int, device: torch.device) -> Tensor:
    """An uninitialised ``[nbytes]`` uint8 CPU buffer; large ones come from numpy (huge pages)."""
    if nbytes >= _HUGE_PAGE_BYTES and not torch.compiler.is_compiling():
        return torch.from_numpy(np.empty(nbytes, dtype=np.uint8))
    return reference.empty_bytes(nbytes, device)


def repeated_values(values: Tensor, counts: Tensor, total: int) -> Tensor:
    """``torch.repeat_interleave(values, counts, output_size=total)`` for 1-D ``values`` (real, complex
    or integer) and int64 ``counts``, by numpy's ``repeat`` on views: one copy per run instead of an
    index pass and a gather. A traced ``values`` keeps the reference."""
    if tracks_derivatives(values) or tracks_derivatives(counts) or values.dim() != 1:
        return reference.repeated_values(values, counts, total)
    return torch.from_numpy(np.repeat(values.numpy(), counts.numpy()))


def sorted_insertion_points(sorted_values: Tensor, queries: Tensor, dtype: torch.dtype) -> Tensor:
    """``torch.searchsorted(sorted_values, queries).to(dtype)`` (left side) for 1-D integer tensors of
    one dtype, by numpy's ``searchsorted`` on views."""
    if tracks_derivatives(sorted_values) or sorted_values.dtype != queries.dtype:
        return reference.sorted_insertion_points(sorted_values, queries, dtype)
    points = np.searchsorted(sorted_values.numpy(), queries.numpy(), side="left")
    return torch.from_numpy(points).to(dtype)
