"""The cell index of the neighbour search: rows of cells, their hash, and the particles sorted by it.

Integer cell coordinates on the *row axes* (every axis but the first), a linear hash of those
coordinates (the *row id*), and a stable sort of the particles by ``(row, x)``: one ``argsort`` of a
float64 key ``dense_row * W + x``. Only occupied rows exist in the key (``torch.unique``), so memory
never grows with the volume of the domain. Where the rows fit a dense table of at most 4 x-bins per
particle (``_XBins``), the particles are grouped by ``(row, x-bin)`` instead (an integer sort key,
every row id present), and in 3D each particle also gets its level inside its row
(``_ROW_LEVELS`` per row axis), which narrows its search windows (``torchsph.neighbours.candidates``).

Rows are ``cutoff / rows_per_cutoff`` high: by default a third of the cutoff in 2D and half the
cutoff in 3D (``default_rows_per_cutoff``; ``docs/performance.md`` §3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torchsph.backend import is_ascending
from torchsph.neighbours.domain import Domain

__all__ = ["default_rows_per_cutoff"]

# Relative slack on the search windows: the windows are supersets, the distance filter is exact.
_WINDOW_SLACK = 1e-6
# int32 ranks in the bin-start tables (half the memory traffic of int64); candidates, the cold
# call's sender rows and the outputs are int64.
_BIN_START_DTYPE = torch.int32


def default_rows_per_cutoff(dim: int) -> int:
    """Rows per cutoff ``find_pairs`` and ``cell_order`` use in ``dim`` dimensions: 3 in 2D, else 2.

    A third of the cutoff costs less than half in 2D (fewer candidates per kept pair), more in 3D,
    where its 49 stencil rows cost more than the candidates they save (``docs/performance.md`` §3).
    """
    return 3 if dim == 2 else 2



@dataclass(frozen=True)
class _Axis:
    """Row discretisation of one row axis."""

    lower: float
    length: float  # periodic length, or span for closed axes
    count: int  # number of rows along the axis
    height: float
    periodic: bool


def _row_axes(position64: Tensor, cutoff: float, domain: Domain | None, rows_per_cutoff: int,
              bounds: tuple[list[float], list[float]] | None) -> list[_Axis]:
    """The row axes (all but x); ``bounds`` = the points' per-axis ``(min, max)``, needed without a domain."""
    axes = []
    target = cutoff / rows_per_cutoff * (1.0 + _WINDOW_SLACK)
    for axis in range(1, position64.shape[1]):
        if domain is not None and domain.periodic[axis]:
            length = domain.size[axis]
            count = max(int(length // target), 1)
            axes.append(_Axis(domain.lower[axis], length, count, length / count, True))
        else:
            if domain is not None:
                lower, upper = domain.lower[axis], domain.upper[axis]
            else:
                lower, upper = bounds[0][axis], bounds[1][axis]
            span = max(upper - lower, 0.0)
            count = int(span // target) + 1
            axes.append(_Axis(lower, span, count, target, False))
    return axes



# Every row is cut into this many levels (a power of two) along each row axis; a particle's level
# bounds its distance to each stencil row, which narrows its windows. Used on closed axes in 3D: in
# 2D the narrowing saves 9 % of the candidates and costs as much time as it saves.
_ROW_LEVELS = 16


def _row_coordinates(position64: Tensor, axes: list[_Axis], levels: int = 1) -> tuple[list[Tensor], Tensor | None]:
    """Row coordinates ``[N]`` per row axis and, for ``levels > 1`` (a power of two, closed axes
    only), each particle's level inside its row, ``sum_k level_k * levels ** k`` ``[N]``
    (``level_k`` in ``[0, levels)`` along row axis ``k``), else ``None``.

    ``floor(q * L)`` with ``q = (y - lower) / height`` and ``L`` a power of two (exact scaling) is
    ``L * floor(q) + level``: the rows do not depend on ``levels``. A particle clamped into the first
    or last row gets its extreme level, which only widens its windows.
    """
    shift = levels.bit_length() - 1
    coords, combined = [], None
    for k, axis in enumerate(axes):
        q = (position64[:, k + 1] - axis.lower) / axis.height
        sub = torch.floor(q.mul_(levels) if levels > 1 else q).to(torch.int64)
        if axis.periodic:
            coords.append(torch.remainder(sub, axis.count))  # levels == 1 on periodic axes
            continue
        sub.clamp_(0, axis.count * levels - 1)
        if levels == 1:
            coords.append(sub)
            continue
        coords.append(sub >> shift)
        level = sub.bitwise_and_(levels - 1)
        combined = level if combined is None else combined.add_(level, alpha=levels ** k)
    return coords, combined


@dataclass(frozen=True)
class _RowIndex:
    """Particles sorted by ``(row, x)``: the search structure of one build."""

    order: Tensor  # [N] rank -> particle
    sorted_key: Tensor | None  # [N] float64, ascending (binary-search path; None with ``bins``)
    sorted_x: Tensor | None  # [N] float64, x relative to the row start (None when padded: sorted_table_x)
    sorted_coords: list[Tensor]  # per row axis, [N] int64
    occupied: Tensor | None  # [R] int64 sorted ids of the occupied rows (None with ``bins``: all exist)
    axes: list[_Axis]
    strides: list[int]
    row_pitch: float
    x_length: float
    periodic_x: bool
    sorted_batch_row: Tensor | None = None  # [N] int64 scene * rows-per-scene, or None (one scene)
    bins: "_XBins | None" = None  # a dense table of x-bins per row, where it is small enough
    # Empty rows added on both sides of every row axis, and empty bins at both ends of every row
    # (dense table, no periodic axis): every bin of every window then exists, so no validity masks
    # and no clamping. Per particle: its place in the whole table in bin widths,
    # ``first bin of its row + x / width`` (``sorted_table_x``, float64).
    pad: int = 0
    sorted_table_x: Tensor | None = None
    sorted_level: Tensor | None = None  # [N] int64 level inside the row (``_row_coordinates``; 3D)
    # The particles already are in search order (``order`` is the identity): the solver's case at
    # every rebuild, after ``cell_order``. Nothing is sorted or gathered then.
    in_order: bool = False
    scenes: int = 1  # scenes of a batch; their rows follow one another in the row id


@dataclass(frozen=True)
class _XBins:
    """Every row cut into ``count`` bins of ``width`` along x, with each bin's first rank.

    Particles are grouped by ``(row, bin)`` (not sorted by x inside a bin), so a search window is a
    run of whole bins and its rank range is two lookups in ``start`` instead of two binary searches.
    """

    count: int
    width: float
    start: Tensor  # [rows * (count + 2 * margin) + 1] int32 first rank of every bin, rows in row-id order
    margin: int = 0  # empty bins at both ends of every row (padded tables: no window leaves its row)

    @property
    def row_stride(self) -> int:
        return self.count + 2 * self.margin


def _row_index(position: Tensor, cutoff: float, domain: Domain | None, rows_per_cutoff: int,
               batch: Tensor | None = None, bounds: tuple[list[float], list[float]] | None = None) -> _RowIndex:
    """The search structure of ``position`` ``[N, d]``; ``bounds``: its per-axis ``(min, max)``, if known."""
    n = position.shape[0]
    position64 = position.to(torch.float64)
    periodic_x = domain is not None and domain.periodic[0]
    # Every bound the rows need (from the input check, or here from one reduction and one sync).
    if bounds is None and (domain is None or not periodic_x):
        bounds = tuple(b.tolist() for b in torch.aminmax(position64, dim=0))
    axes = _row_axes(position64, cutoff, domain, rows_per_cutoff, bounds)
    if periodic_x:
        x_length = domain.size[0]
        x_rel = torch.remainder(position64[:, 0] - domain.lower[0], x_length)
    else:
        x_lower = domain.lower[0] if domain is not None else bounds[0][0]
        x_rel = position64[:, 0] - x_lower
        x_length = bounds[1][0] - x_lower  # max(x - c) = max(x) - c: rounding is monotone
    row_pitch = x_length + 4.0 * cutoff  # rows never overlap in key space

    scenes = int(batch.max()) + 1 if batch is not None else 1
    # Without periodic axes a dense table is padded by the stencil's reach in rows (rows_per_cutoff),
    # where the padded table still fits; otherwise it is unpadded, with validity masks.
    paddable = not periodic_x and not any(a.periodic for a in axes)
    coords, level = _row_coordinates(position64, axes, _ROW_LEVELS if paddable and len(axes) > 1 else 1)
    for pad in (rows_per_cutoff, 0) if paddable else (0,):
        strides, stride = _row_strides(axes, pad)
        bins = _bin_count(x_length, cutoff, periodic_x, stride * scenes, n, margined=pad > 0)
        if bins is not None:
            break
    if stride * scenes > 2**62:
        raise ValueError("domain too large for the row hash (more than 2^62 rows); split the domain")
    row_id = coords[0] + pad if coords else torch.zeros(n, dtype=torch.int64, device=position.device)
    for c, st in zip(coords[1:], strides[1:]):
        row_id += (c + pad) * st
    # Scenes of a batch are the slowest hash coordinate: the stencil never leaves a scene's rows.
    batch_row = batch * stride if batch is not None else None
    if batch_row is not None:
        row_id += batch_row
    rows = stride * scenes
    if bins is not None:
        # Dense: every row id exists, each cut into x-bins; sort by bin (an integer key).
        count, width, margin = bins
        x_scaled = x_rel / width
        row_first = row_id * (count + 2 * margin) + margin  # the first bin of each particle's row
        cell = row_first + torch.floor(x_scaled).to(torch.int64).clamp_(0, count - 1)
        in_order = is_ascending(cell)
        order = torch.arange(n, device=position.device) if in_order else torch.argsort(cell, stable=True)
        # int32 ranks (N < 2^31): the window tables built from them move half the bytes.
        table_bins = rows * (count + 2 * margin)
        start = torch.empty(table_bins + 1, dtype=_BIN_START_DTYPE, device=position.device)
        start[:1].zero_()
        torch.cumsum(torch.bincount(cell, minlength=table_bins), 0, dtype=_BIN_START_DTYPE, out=start[1:])
        occupied = sorted_key = None
        x_bins = _XBins(count, width, start, margin)
    else:
        occupied, dense_row = torch.unique(row_id, sorted=True, return_inverse=True)
        key = dense_row.to(torch.float64) * row_pitch + x_rel
        in_order = is_ascending(key)
        order = torch.arange(n, device=position.device) if in_order else torch.argsort(key, stable=True)
        sorted_key = key if in_order else key.index_select(0, order)
        x_bins = None

    def by_rank(values: Tensor) -> Tensor:
        return values if in_order else values.index_select(0, order)

    if pad:
        return _RowIndex(order, None, None, [], None, axes, strides, row_pitch, x_length, periodic_x, None, x_bins,
                         pad, by_rank(x_scaled.add_(row_first)), None if level is None else by_rank(level),
                         in_order, scenes)
    return _RowIndex(order, sorted_key, by_rank(x_rel), [by_rank(c) for c in coords], occupied, axes, strides,
                     row_pitch, x_length, periodic_x, by_rank(batch_row) if batch_row is not None else None, x_bins,
                     in_order=in_order, scenes=scenes)


def _row_strides(axes: list[_Axis], pad: int) -> tuple[list[int], int]:
    """Row-id strides of the row axes, each padded by ``pad`` empty rows on both sides, and the
    number of rows per scene."""
    strides, stride = [], 1
    for axis in axes:
        strides.append(stride)
        stride *= axis.count + 2 * pad
    return strides, stride


# x-bins per cutoff of the dense table: finer bins trim the windows closer to the exact ones.
_BINS_PER_CUTOFF = 8
# The dense table may hold this many bins per particle, or _MIN_BINS (memory stays O(N)).
_MAX_BINS_PER_PARTICLE = 4
_MIN_BINS = 4096


def _bin_count(x_length: float, cutoff: float, periodic_x: bool, rows: int, n: int,
               margined: bool = False) -> tuple[int, float, int] | None:
    """``(bins per row, bin width, margin)`` of a dense table no larger than ``_MAX_BINS_PER_PARTICLE * N``
    (the width doubling from ``cutoff / _BINS_PER_CUTOFF`` up to ``cutoff``), or ``None``: search.

    ``margined``: every row also gets ``margin`` empty bins at both ends, more than a window reaches
    past the row's particles, so no window needs clamping to its row.
    """
    budget = max(_MAX_BINS_PER_PARTICLE * n, _MIN_BINS)
    width = cutoff / _BINS_PER_CUTOFF
    while width <= cutoff * (1.0 + 1e-9):
        if periodic_x:
            count = max(int(x_length // (width * (1.0 + _WINDOW_SLACK))), 1)
            bin_width = x_length / count
        else:
            count, bin_width = int(x_length // width) + 1, width
        # A window reaches at most cutoff * (1 + slack) past its particle: 1e-3 covers the slack.
        margin = math.ceil(cutoff * (1.0 + 1e-3) / bin_width) + 1 if margined else 0
        if rows * (count + 2 * margin) <= budget:
            return count, bin_width, margin
        width *= 2.0
    return None

