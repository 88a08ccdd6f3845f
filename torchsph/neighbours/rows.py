"""Row gathers, scalings and selections of ``[N, 2]`` / ``[E, 2]`` tensors at the cost of ``[N]`` / ``[E]`` ones.

On the CPU, torch moves and broadcasts short rows one row at a time: gathering ``[N, 2]`` rows
costs about twice as much as gathering ``[N]`` values (AMD EPYC, 2 threads, 4.4e5 pairs: 0.68 ms
against 0.31 ms), and ``scale[:, None] * vectors`` for ``[E, 2]`` float32 vectors about seven
times as much as an elementwise product of the same size (1.1-1.3 ms against 0.18 ms). A 2D row
of two floats is one complex number: viewed as such, the gather moves one 8- or 16-byte value per
index and the scaling is one complex-by-real product per row. The values are bitwise the same
for finite inputs (complex-by-real multiplies each part by the real factor; an infinite part times
a zero imaginary factor would give NaN where the broadcast gives an infinity).

Torch's CPU ``index_select`` of a 1-D tensor runs on one thread, and so does ``gather`` along its
only axis. ``gather`` along the second axis of the values expanded to one row per thread (a view)
splits the same copies across the threads: ``gather_values`` does that for long gathers, and
``gather_rows`` gathers its complex rows with it.

Every SPH pair pass gathers velocities at the senders and receivers and scales ``[E, d]`` pair
vectors by a per-pair factor, and every step keeps the fluid's rows of ``[N, d]`` fields
(``torch.where`` of an ``[N, 1]`` mask, broadcast row by row), so these functions are used wherever
that happens.

Selecting pairs goes the same way: torch's CPU ``nonzero`` takes five times numpy's
``flatnonzero`` and ``torch.le`` three times numpy's comparison, so ``true_indices`` and
``indices_at_most`` hand CPU tensors to numpy (views, no copies) wherever no derivative is traced.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor
from torch.autograd import forward_ad

__all__ = ["gather_rows", "gather_values", "indices_at_most", "rowwise_dot", "scaled_rows", "tracks_derivatives",
           "true_indices", "where_rows"]

# torch.func's wrapper test is not public API; without it every tensor counts as possibly wrapped.
_is_functorch_wrapped = getattr(getattr(torch._C, "_functorch", None), "is_functorch_wrapped_tensor",
                                lambda tensor: True)


def tracks_derivatives(tensor: Tensor) -> bool:
    """Whether any autograd mode may differentiate through ``tensor``: reverse mode, a forward-mode
    dual, a ``torch.func`` transform, or a graph being traced by ``torch.compile``."""
    return (tensor.requires_grad or torch.compiler.is_compiling() or _is_functorch_wrapped(tensor)
            or forward_ad.unpack_dual(tensor).tangent is not None)


def _as_complex(rows: Tensor, dtypes: tuple[torch.dtype, ...]) -> Tensor | None:
    """``rows`` ``[M, 2]`` as ``[M]`` complex numbers (a view), or ``None`` where that does not apply
    (not the CPU, torch.compile, another dtype or shape, a layout a complex view cannot take)."""
    if (rows.dim() != 2 or rows.shape[1] != 2 or rows.dtype not in dtypes or rows.device.type != "cpu"
            or torch.compiler.is_compiling() or rows.stride(1) != 1 or rows.stride(0) % 2
            or rows.storage_offset() % 2):
        return None
    return torch.view_as_complex(rows)


# Gathers at least this long are split into one row per thread (``gather_values``): torch's own
# parallel grain. On this project's benchmark machine (2 threads) the split takes 0.64-0.86x the
# time of ``index_select`` at 4e4 indices in isolation and about the same at 2e4 (in the default dam
# break, about 4e4 pairs, 0.89-1.03x its time against 2^16: within the noise of those runs).
_PARALLEL_GATHER = 1 << 15


def gather_values(values: Tensor, index: Tensor, *, out: Tensor | None = None) -> Tensor:
    """``values.index_select(0, index)`` for 1-D ``values`` and ``index`` (int32 or int64), optionally
    into ``out`` (then not differentiable).

    On the CPU, with several threads and at least ``2^15`` indices, ``gather`` on ``values`` expanded
    to one row per thread: 0.55-0.7x the time of ``index_select`` on this project's benchmark
    machine (2 threads, 3.4e5 values). The same values, bitwise; differentiable with respect to
    ``values`` (without ``out``).
    """
    # A graph being traced keeps index_select (get_num_threads cannot be traced).
    threads = 1 if torch.compiler.is_compiling() else torch.get_num_threads()
    size = index.shape[0]
    if values.device.type != "cpu" or threads < 2 or size < _PARALLEL_GATHER or values.dim() != 1:
        return torch.index_select(values, 0, index) if out is None else torch.index_select(values, 0, index, out=out)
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
    """``values.index_select(0, index)``: ``[N, ...]`` values at ``[E]`` indices -> ``[E, ...]``.

    ``[N]`` values go through ``gather_values`` (long gathers on every thread); ``[N, 2]`` float32 /
    float64 rows on the CPU are gathered as one complex value each (the same numbers, about half
    the time), with ``gather_values`` too. Differentiable with respect to ``values``.
    """
    if values.dim() == 1:
        return gather_values(values, index)
    z = _as_complex(values, (torch.float32, torch.float64))
    if z is None:
        return values.index_select(0, index)
    return torch.view_as_real(gather_values(z, index))


def scaled_rows(scale: Tensor, vectors: Tensor) -> Tensor:
    """``scale[..., None] * vectors``: each ``[E, d]`` row times its ``[E]`` factor -> ``[E, d]``
    (any leading shape: ``[..., d]`` vectors, ``[...]`` factors).

    2D float32 vectors on the CPU are scaled as complex numbers (the same products, about a sixth
    of the time). float64 keeps the broadcast, which costs less there than a complex128-by-float64
    product (measured 0.5-0.9 ms against 6 ms). Differentiable in both arguments.
    """
    z = _as_complex(vectors, (torch.float32,)) if scale.dtype == vectors.dtype and scale.dim() == 1 else None
    if z is None:
        return scale.unsqueeze(-1) * vectors
    return torch.view_as_real(z * scale)


def rowwise_dot(a: Tensor, b: Tensor) -> Tensor:
    """``sum_k a[..., k] b[..., k]`` for ``[..., d]`` inputs -> ``[...]``, summed column by column
    without fused multiply-adds.

    One product of the whole rows, then its columns summed in order: torch's reduction over a last
    axis of length 2 or 3 is several times slower on the CPU, and products of single columns
    (strided) 1.4-2x slower than one contiguous product (4.2e4 float32 rows: 43 against 98 us in
    2D). The same sums, bitwise.
    """
    products = a * b
    out = products[..., 0]
    for k in range(1, products.shape[-1]):
        out = out + products[..., k]
    return out


def where_rows(mask: Tensor, rows: Tensor, other: Tensor | float) -> Tensor:
    """``torch.where(mask[:, None], rows, other)``: the ``[N, d]`` rows where the ``[N]`` bool ``mask``
    holds, else ``other`` (``[N, d]`` rows like ``rows``, or a Python number for every entry).

    ``[N, 2]`` float32 / float64 rows on the CPU select one complex number per row: the same values,
    bitwise, in about 0.4x the time of the broadcast ``[N, 1]`` mask (2120 rows: 7.7 against 19 us).
    Differentiable in ``rows`` and ``other``.
    """
    z = _as_complex(rows, (torch.float32, torch.float64)) if mask.dim() == 1 else None
    if z is not None:
        if isinstance(other, Tensor):
            other_z = _as_complex(other, (rows.dtype,)) if other.shape == rows.shape else None
        else:
            other_z = float(other)
        if other_z is not None:
            return torch.view_as_real(torch.where(mask, z, other_z))
    return torch.where(mask.unsqueeze(-1), rows, other)


def true_indices(mask: Tensor) -> Tensor:
    """``[K]`` int64 indices of the true entries of the 1-D bool ``mask``, ascending:
    ``torch.nonzero(mask).view(-1)``.

    On the CPU numpy's ``flatnonzero`` (on a view, no copy) takes a fifth of the time of
    ``torch.nonzero`` on this project's benchmark machine: 0.23 against 1.2 ms for 4.5e5 entries.
    A traced or transformed mask (``tracks_derivatives``) keeps ``torch.nonzero``.
    """
    if mask.device.type == "cpu" and not tracks_derivatives(mask):
        return torch.from_numpy(np.flatnonzero(mask.numpy()))
    return torch.nonzero(mask).view(-1)


def indices_at_most(values: Tensor, bound: Tensor, mask: Tensor | None = None) -> Tensor:
    """``[K]`` int64 indices of the entries of the 1-D ``values`` that are ``<= bound`` (a 0-d tensor
    of their dtype), ascending; ``mask`` (bool, shaped like ``values``, optional) receives the comparison.

    On the CPU numpy compares, in a third of the time of ``torch.le`` on this project's benchmark
    machine (3.4e5 float64 values: 53 against 155 us). Values with a derivative to trace compare in
    torch (the indices are data either way).
    """
    if mask is None:
        mask = torch.empty(values.shape, dtype=torch.bool, device=values.device)
    if values.device.type == "cpu" and not tracks_derivatives(values):
        np.less_equal(values.numpy(), bound.numpy(), out=mask.numpy())
        return true_indices(mask)
    return true_indices(torch.le(values.detach(), bound, out=mask))
