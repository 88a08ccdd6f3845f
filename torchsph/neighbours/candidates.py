"""Candidate pairs of the neighbour search: the stencil, its rank windows, their expansion, the distance filter.

1. Inside a row the particles are sorted along the first axis (``torchsph.neighbours.cells``), so the
   3 neighbouring cells of a row (and any window ``[x - w, x + w]``) are one contiguous run found by
   ``searchsorted``: the 3^d cell stencil collapses to 3^(d-1) rows, each trimmed to the exact window
   the cutoff allows. In a dense bin table a window is the run of whole bins it touches, two lookups
   in the bins' first ranks: no binary search, and about 0.5 % more candidates with bins
   ``cutoff / 8`` wide.
2. Every range is expanded into candidates with one cumulative sum (ranges are disjoint and
   ascending, so the candidates come out in (receiver, sender) rank order), then one squared
   distance filter against the largest ``s`` with ``sqrt(s) < cutoff`` (exactly ``|r_ij| < cutoff``).
   Where the neighbour counts are even, every receiver's candidates fill one row of a dense
   ``[N, width]`` table, and the receiver's position is broadcast over its row.
3. Back to the caller's indices with one batched sort of each receiver's senders (``_caller_order``),
   skipped when the particles already are in search order.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
import torch
from torch import Tensor

from torchsph.backend import (complex_rows, empty_bytes, gather_rows, gather_values, indices_at_most, repeated_values,
                              total_and_max)
from torchsph.neighbours.cells import _ROW_LEVELS, _WINDOW_SLACK, _Axis, _RowIndex
from torchsph.neighbours.distance import distance_sq_threshold
from torchsph.neighbours.domain import Domain

__all__: list[str] = []

# Candidate ranks are int64: the parallel gather (``gather_values``) would convert int32 ones to int64,
# a pass that costs more than wider steps and cumulative sums.
_CANDIDATE_DTYPE = torch.int64


def _axis_offsets(axis: _Axis, cutoff: float) -> list[tuple[int, int, bool]]:
    """``(step, effective offset, ambiguous)`` for every row offset that can hold a neighbour."""
    reach = int(math.floor(cutoff / axis.height * (1.0 + 1e-9))) + 1
    if axis.periodic and 2 * reach + 1 > axis.count:
        # Narrow periodic axis: visit every row once, each at its minimum-image offset.
        out = []
        for step in range(axis.count):
            eff = step if 2 * step < axis.count else step - axis.count
            out.append((step, eff, 2 * step == axis.count))
        return out
    return [(e, e, False) for e in range(-reach, reach + 1)]


def _stencil(axes: list[_Axis], cutoff: float) -> list[tuple[tuple[int, ...], float]]:
    """Row offsets ``(steps per row axis, window half-width)`` that can hold a neighbour."""
    # Only the row heights (and a periodic axis's row count) shape it: the same at every rebuild.
    return list(_stencil_of(tuple((a.height, a.periodic, a.count if a.periodic else 0) for a in axes), cutoff))


@functools.lru_cache(maxsize=64)
def _stencil_of(shape: tuple[tuple[float, bool, int], ...], cutoff: float) -> tuple[tuple[tuple[int, ...], float], ...]:
    axes = [_Axis(0.0, 0.0, count, height, periodic) for height, periodic, count in shape]
    per_axis = [_axis_offsets(a, cutoff) for a in axes]
    out = []
    # The last row axis varies slowest in the row id: iterate it outermost so rows ascend.
    for reversed_combo in itertools.product(*per_axis[::-1]):
        combo = reversed_combo[::-1]
        gap_sq = sum((max(abs(eff) - 1, 0) * a.height) ** 2 for (_, eff, _), a in zip(combo, axes))
        gap_sq *= 1.0 - 1e-6
        if gap_sq >= cutoff * cutoff:
            continue
        half_width = math.sqrt(cutoff * cutoff - gap_sq) * (1.0 + _WINDOW_SLACK)
        out.append((tuple(step for step, _, _ in combo), half_width))
    return tuple(out)



def _segments(index: _RowIndex, cutoff: float) -> tuple[Tensor, Tensor]:
    """``[N, S]`` rank ranges ``[start, end)`` holding every candidate neighbour, ascending per row."""
    n = index.order.shape[0]
    device = index.order.device
    # Rounding of the float64 key (binary searches) or of x (bins), with a relative margin on top.
    largest = index.x_length if index.sorted_key is None else float(index.sorted_key[-1].abs())
    slack = _WINDOW_SLACK * cutoff + 8.0 * largest * torch.finfo(torch.float64).eps
    stencil = _stencil(index.axes, cutoff)
    own_entry = next(e for e, (steps, _) in enumerate(stencil) if not any(steps))
    if index.pad:
        return _padded_bin_ranges(index, stencil, own_entry, slack, cutoff)
    if index.bins is not None:
        # All stencil rows at once, as [N, S] tables: a handful of ops instead of ~20 per row.
        reach = torch.tensor([w + slack for _, w in stencil], dtype=torch.float64, device=device)
        row, valid = _stencil_rows(index, stencil)
        lows, highs = _bin_windows(index, row, valid, reach.unsqueeze(0))
        own = own_entry * lows.shape[2]
        lows, highs = lows.reshape(n, -1), highs.reshape(n, -1)  # [N, S * W], entry-major
    else:
        lows, highs, own = _searched_windows(index, stencil, own_entry, slack, cutoff)
    # No self pairs: the own-row window [s, e) becomes [s, i) and [i + 1, e) (i = the rank itself).
    # The new range goes right after the own one, so the ranges stay ascending.
    starts = torch.cat([lows[:, : own + 1], lows[:, own:]], dim=1)
    ends = torch.cat([highs[:, : own + 1], highs[:, own:]], dim=1)
    rank = torch.arange(n, dtype=starts.dtype, device=device)
    torch.minimum(rank, ends[:, own], out=ends[:, own])
    torch.maximum(rank + 1, starts[:, own + 1], out=starts[:, own + 1])
    torch.maximum(ends, starts, out=ends)
    periodic = index.periodic_x or any(a.periodic for a in index.axes)
    if periodic and starts.shape[1] > 1:
        # Disjoint ranges; ordering them by start makes each receiver's senders ascending.
        starts, perm = torch.sort(starts, dim=1)
        ends = torch.gather(ends, 1, perm)
    return starts, ends


def _padded_bin_ranges(index: _RowIndex, stencil: list[tuple[tuple[int, ...], float]], own_entry: int,
                       slack: float, cutoff: float) -> tuple[Tensor, Tensor]:
    """``[N, S + 1]`` rank ranges of a padded dense bin table (no periodic axis), own row split.

    Every stencil row exists (the padding rows are empty) and every window stays inside its row
    (the margin bins are empty), so a window is the bins ``[floor(t - reach / w), floor(t + reach / w)]``
    of the table, ``t`` the particle's place in the table in bin widths moved to the stencil row:
    one addition and one truncation per window end (every value is positive, so truncation is the
    floor; adding the whole bins of the row to ``t`` rounds by far less than the windows' slack).
    The own row is listed twice, as ``[s, i)`` and ``[i + 1, e)``: the particle's own bin is always
    in its own window.

    With levels (3D), a window's reach is that of the particle's level inside its row
    (``_level_reaches``): the half-chord of the cutoff circle at the level's least distance to the
    stencil row, 23 % fewer candidates on a jittered lattice than one reach per stencil row.
    """
    bins = index.bins
    n = index.order.shape[0]
    device = index.order.device
    entries = stencil[: own_entry + 1] + stencil[own_entry:]
    # First and last bins of all windows as one [N, 2 (S + 1)] table (firsts, then lasts): one op
    # per step instead of two. A range's end is the first rank of the bin after its last bin.
    offset, half_width = _window_offsets(tuple(entries), tuple(index.strides), bins.row_stride)
    # [2 (S + 1)] shifts, or [levels, 2 (S + 1)] with one row per level.
    reach = ((half_width + slack) / bins.width if index.sorted_level is None else
             _level_reaches(index.axes, tuple(steps for steps, _ in entries), cutoff, slack, bins.width))
    shift = torch.from_numpy(np.concatenate([offset - reach, offset + 1.0 + reach], axis=-1)).to(device)
    table_x = index.sorted_table_x.unsqueeze(1)
    if index.sorted_level is None:
        bin_of = table_x + shift
    else:
        bin_of = shift.index_select(0, index.sorted_level).add_(table_x)
    # int64 bins: an int32 index would be converted to int64 by the gather, one more pass.
    ranks = gather_values(bins.start, bin_of.to(torch.int64).view(-1)).view(n, 2 * len(entries))
    starts, ends = ranks[:, : len(entries)], ranks[:, len(entries):]
    rank = torch.arange(n, dtype=ranks.dtype, device=device)
    ends[:, own_entry] = rank
    torch.add(rank, 1, out=starts[:, own_entry + 1])
    return starts, ends


@functools.lru_cache(maxsize=64)
def _window_offsets(entries: tuple[tuple[tuple[int, ...], float], ...], strides: tuple[int, ...],
                    row_stride: int) -> tuple[np.ndarray, np.ndarray]:
    """``[E]`` bin offsets (float64) of the stencil rows ``entries`` ``(steps, half-width)`` in a table
    of ``row_stride`` bins per row and row-id ``strides``, and their ``[E]`` half-widths [m]
    (read-only; cached: they change only with the number of rows)."""
    offset = np.array([sum(step * st for step, st in zip(steps, strides)) * row_stride for steps, _ in entries],
                      dtype=np.float64)
    half_width = np.array([w for _, w in entries], dtype=np.float64)
    offset.setflags(write=False)
    half_width.setflags(write=False)
    return offset, half_width


def _level_reaches(axes: list[_Axis], steps: tuple[tuple[int, ...], ...], cutoff: float, slack: float,
                   width: float) -> np.ndarray:
    """``[levels, E]`` half-widths in bin widths ``width`` of the windows of stencil rows ``steps``
    (``E`` entries) for a particle at each level inside its row (``_row_coordinates``),
    ``slack`` [m] included; ``-0.5`` (a window of no bins: its first and last bin ends are the same
    number) where the whole row is beyond the cutoff.
    """
    eps = float(np.finfo(np.float64).eps)
    # The rounding of the row assignment grows with the positions' magnitude; a power of two above
    # it keeps the cached table valid while the particles move.
    margins = tuple(2.0 ** math.ceil(math.log2(_WINDOW_SLACK * cutoff + 8.0 * eps * (abs(a.lower) + a.length + a.height)))
                    for a in axes)
    half = _level_half_chords(tuple(a.height for a in axes), margins, steps, cutoff)
    return np.where(np.isnan(half), -0.5, (half + slack) / width)


@functools.lru_cache(maxsize=64)
def _level_half_chords(heights: tuple[float, ...], margins: tuple[float, ...], steps: tuple[tuple[int, ...], ...],
                       cutoff: float) -> np.ndarray:
    """``[levels, E]`` half-chords [m] of the cutoff circle (NaN: none) at the least distance from a
    particle at each level inside its row to each stencil row ``steps`` (read-only; cached).

    A particle at level ``l`` of ``L`` is at least ``s - (l + 1) / L`` row heights below a row
    ``s >= 1`` above its own, and ``|s| - 1 + l / L`` above a row ``s <= -1`` below; less ``margins``
    (the rounding of the row assignment), that bounds its distance to every particle of the row, so
    the window of the half-chord there holds them all.
    """
    levels = np.arange(_ROW_LEVELS, dtype=np.float64)
    gap_sq = np.zeros((_ROW_LEVELS ** len(heights), len(steps)))
    for k, (height, margin) in enumerate(zip(heights, margins)):
        step = np.array([s[k] for s in steps], dtype=np.float64)
        # This axis's level in every combined level (axis k varies with stride L^k).
        level = np.tile(np.repeat(levels, _ROW_LEVELS ** k), _ROW_LEVELS ** (len(heights) - 1 - k))[:, None]
        gap = np.where(step > 0, step - (level + 1.0) / _ROW_LEVELS,
                       np.where(step < 0, -step - 1.0 + level / _ROW_LEVELS, 0.0)) * height
        gap_sq += np.maximum(gap - margin, 0.0) ** 2
    inside = gap_sq < cutoff * cutoff
    half = np.where(inside, np.sqrt(np.where(inside, cutoff * cutoff - gap_sq, 0.0)) * (1.0 + _WINDOW_SLACK), np.nan)
    half.setflags(write=False)
    return half


def _stencil_rows(index: _RowIndex, stencil: list[tuple[tuple[int, ...], float]]) -> tuple[Tensor, Tensor]:
    """Row ids ``[N, S]`` of every particle's row moved by each of the ``S`` stencil offsets, and
    whether that row exists (off a closed axis it does not); a batch keeps each scene's rows apart."""
    n = index.order.shape[0]
    device = index.order.device
    steps = torch.tensor([s for s, _ in stencil], dtype=torch.int64, device=device).view(len(stencil), len(index.axes))
    row = (torch.zeros(n, 1, dtype=torch.int64, device=device) if index.sorted_batch_row is None
           else index.sorted_batch_row.unsqueeze(1))
    valid = torch.ones(n, 1, dtype=torch.bool, device=device)
    for k, (c, st, axis) in enumerate(zip(index.sorted_coords, index.strides, index.axes)):
        cc = c.unsqueeze(1) + steps[:, k]
        if axis.periodic:
            cc = torch.remainder(cc, axis.count)
        else:
            valid = valid & (cc >= 0) & (cc < axis.count)
        row = row + cc * st
    return row, valid.expand_as(row)


def _searched_windows(index: _RowIndex, stencil, own_entry: int, slack: float,
                      cutoff: float) -> tuple[Tensor, Tensor, int]:
    """``[N, S * W]`` rank windows by binary search of the ``(row, x)`` key (no dense bin table), and
    the column of the particle's own row."""
    rows, valids = _stencil_rows(index, stencil)
    rows, valids = rows.t().contiguous(), valids.t().contiguous()  # one [N] row per stencil entry
    lows, highs = [], []
    own = 0
    for e, ((_, half_width), q, valid) in enumerate(zip(stencil, rows, valids)):
        if e == own_entry:
            own = len(lows)
        slot = torch.searchsorted(index.occupied, q).clamp_(max=index.occupied.numel() - 1)
        valid = valid & (index.occupied.index_select(0, slot) == q)
        base = slot.to(torch.float64) * index.row_pitch
        x, length = index.sorted_x, index.x_length
        if index.periodic_x and 2.0 * (half_width + slack) >= length:
            windows = [(base - slack, base + length + slack)]  # the whole row, once
        else:
            a = x - half_width - slack
            b = x + half_width + slack
            windows = [(base + a, base + b)]
            if index.periodic_x:
                below, above = a < 0, b > length
                empty = base - 1.0
                windows.append((torch.where(below, base + a + length, torch.where(above, base - slack, base)),
                                torch.where(below, base + length + slack,
                                            torch.where(above, base + b - length, empty))))
        for low, high in windows:
            lows.append(torch.where(valid, low, base - 2.0 * cutoff))
            highs.append(torch.where(valid, high, base - 3.0 * cutoff))
    # [S, N]: each segment's queries ascend with rank, which keeps searchsorted in cache.
    rank_lows = torch.searchsorted(index.sorted_key, torch.stack(lows), side="left")
    rank_highs = torch.searchsorted(index.sorted_key, torch.stack(highs), side="right")
    return rank_lows.t(), rank_highs.t(), own


def _bin_windows(index: _RowIndex, row: Tensor, valid: Tensor, reach: Tensor) -> tuple[Tensor, Tensor]:
    """Rank ranges ``[start, end)`` ``[N, S, W]`` of the bins of ``row`` ``[N, S]`` within ``reach``
    ``[1, S]`` of each particle's x.

    One window (``W = 1``), or two where a periodic x wraps (disjoint: a window as wide as the row is
    the row). Rows that do not exist (``valid`` false) give empty ranges.
    """
    bins = index.bins
    count, start = bins.count, bins.start
    x = index.sorted_x.unsqueeze(1)
    lo = torch.floor((x - reach) / bins.width).to(torch.int64)
    hi = torch.floor((x + reach) / bins.width).to(torch.int64)
    base = torch.where(valid, row, 0) * count

    def first_rank(b: Tensor) -> Tensor:
        return start.index_select(0, b.reshape(-1)).view(b.shape)

    if not index.periodic_x:
        lo.clamp_(min=0)
        hi.clamp_(max=count - 1)
        first = first_rank(base + lo)
        last = torch.where(valid, first_rank(base + hi + 1), first)
        return first.unsqueeze(2), last.unsqueeze(2)
    whole = (hi - lo + 1) >= count
    below, above = (lo < 0) & ~whole, (hi >= count) & ~whole
    # Main window [lo, hi] cut to the row; the wrapped remainder at the other end of the row.
    lo1 = torch.where(whole, 0, lo.clamp(min=0))
    hi1 = torch.where(whole, count - 1, hi.clamp(max=count - 1))
    lo2 = torch.where(below, lo + count, 0)
    hi2 = torch.where(below, count - 1, torch.where(above, hi - count, -1))
    first1, last1 = first_rank(base + lo1), first_rank(base + hi1 + 1)
    first2, last2 = first_rank(base + lo2), first_rank(base + hi2 + 1)
    last1 = torch.where(valid, last1, first1)
    last2 = torch.where(valid & (below | above), last2, first2)
    return torch.stack([first1, first2], 2), torch.stack([last1, last2], 2)


def _expansion_jumps(starts: Tensor, ends: Tensor, *, across_receivers: bool = True) -> Tensor:
    """The ``[N, S]`` jumps that expand the rank ranges ``[N, S]`` into candidates by one cumulative sum.

    With ``delta = 1`` everywhere and ``start_s - end_{s-1}`` added at each range's first candidate,
    ``cumsum(delta) - 1`` runs through every range in turn. Empty ranges need no filtering: their
    jumps land on the next range's first candidate and telescope (an empty range's start is its end).
    The first range's jump comes from the previous receiver's last range; without
    ``across_receivers`` (each receiver's sum starts afresh) column 0 is left unset.
    """
    n, s = starts.shape
    jumps = torch.empty(n, s, dtype=_CANDIDATE_DTYPE, device=starts.device)
    torch.sub(starts[:, 1:], ends[:, :-1], out=jumps[:, 1:])
    if across_receivers:
        torch.sub(starts[1:, 0], ends[:-1, -1], out=jumps[1:, 0])
        jumps[0, 0] = starts[0, 0]
    return jumps


# Dense slot rows (every receiver gets the same number of slots) are used while they hold at most
# this many slots per candidate; beyond that (uneven counts) the flat candidate list is used: near
# this ratio the two layouts cost the same (``docs/performance.md`` §3).
_DENSE_SLOTS_PER_CANDIDATE = 1.4

# Candidates per block: the block's temporaries (a few arrays of this length) stay in cache.
_BLOCK_CANDIDATES = 1 << 18


def _fresh_buffers(specs: list[tuple[int, torch.dtype]], device: torch.device) -> list[Tensor]:
    """Uninitialised ``[count]`` tensors of each ``(count, dtype)``, carved out of one fresh buffer
    (one allocation, one page-fault pass for all of them), each view aligned to 8 bytes or to its
    element size (complex128: 16)."""
    offsets, end = [], 0
    for count, dtype in specs:
        align = max(8, dtype.itemsize)
        start = -(-end // align) * align
        offsets.append(start)
        end = start + count * dtype.itemsize
    memory = empty_bytes(max(end, 1), device)
    return [memory[o: o + count * dtype.itemsize].view(dtype) for o, (count, dtype) in zip(offsets, specs)]


def _floor_divide(values: Tensor, divisor: int, bound: int, *, out: Tensor) -> Tensor:
    """``values // divisor`` for int64 ``0 <= values < bound`` into ``out``, by one multiplication and
    one shift where that is exact (``bound * 2^s < 2^62``), cheaper than an integer division on
    every device.

    With ``s = bit_length(bound) + ceil(log2(divisor))`` and ``m = ceil(2^s / divisor)``,
    ``(x * m) >> s == x // divisor`` for ``0 <= x < 2^bit_length(bound)``: the excess
    ``e = m * divisor - 2^s < divisor`` adds ``x * e / (divisor 2^s) < 1 / divisor`` to ``x / divisor``,
    less than the distance ``1 / divisor`` at least to the next integer.
    """
    if divisor < 1:
        raise ValueError(f"divisor must be >= 1, got {divisor}")
    k = max(int(bound), 1).bit_length()
    shift = k + (divisor - 1).bit_length()
    if k + shift > 62:
        return torch.div(values, divisor, rounding_mode="floor", out=out)
    return torch.mul(values, -(-(1 << shift) // divisor), out=out).bitwise_right_shift_(shift)


def _pairs_in_rank_order(position: Tensor, cutoff: float, index: _RowIndex, domain: Domain | None,
                         passive: Tensor | None = None):
    """Pairs in rank space, sorted by (receiver rank, sender rank): ``(recv, send, r_ij, dist)``;
    ``passive`` (optional ``[N]`` bool, in rank order): no pair joins two passive particles.

    The candidates of each receiver are disjoint ascending rank ranges, so the expanded list is
    already in (receiver, sender) order and the filter keeps that order. Receivers are processed in
    blocks of about ``_BLOCK_CANDIDATES`` candidates, all through the same scratch buffers: peak
    memory is the output plus one block, and no block allocates (fresh pages cost a fault each).

    Two layouts of a block's candidates:

    * *dense* (no periodic axis, one scene, even neighbour counts): every receiver gets a row of
      ``width`` slots, the most candidates of any receiver. A receiver's position is
      broadcast over its row (no gather, no repeated receiver ranks), and its receiver is the slot's
      row. The slots past a receiver's candidates continue the rank sequence beyond its last range:
      in the padded bin table every such particle is farther than the cutoff (a later bin of the
      last stencil row, or a row outside the stencil), and ranks past ``N`` read positions at
      infinity, so the distance filter drops them like any far candidate.
    * *flat*: the candidates back to back, with their receiver ranks.

    In 2D without periodic axes, where the backend's fast paths pack rows (``complex_rows``; the
    reference path works per axis), a position is one complex number ``x + iy``: one gather per index
    and one subtraction give both components of ``r_ij``, and the kept rows of ``r_ij`` are one
    gather of complex values straight into the ``[E, 2]`` output. The arithmetic is the same as per
    axis (componentwise subtraction, ``x^2 + y^2`` as two products and a sum), so the pairs and their
    geometry are bitwise those of the per-axis path, and of either layout.

    Passive pairs are left out by the distance filter itself: the senders are read from positions
    extended by a copy in which every passive particle is at infinity, ``shift`` (a power of two)
    ranks further on, and a passive receiver's ranges are moved into that copy. Its candidates are
    the same ranks in the same order, a passive sender among them is infinitely far, and the kept
    senders come back by one bitwise and. No pass over the candidates is added.
    """
    n, d = position.shape
    if n >= 2**31 - 1:
        raise ValueError(f"find_pairs handles fewer than 2^31 - 1 particles, got {n}")
    starts, ends = _segments(index, cutoff)
    num_ranges = starts.shape[1]
    counts = ends - starts
    # Each range's end among its receiver's candidates (ranges are in stencil-row order).
    local_end = torch.cumsum(counts, 1, dtype=torch.int64)
    per_receiver = local_end[:, -1]
    total, width = total_and_max(per_receiver)
    if total == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=position.device)
        return empty, empty.clone(), position.new_zeros(0, d), position.new_zeros(0)
    device = position.device
    # In search order the positions are read in place, where a complex view of their rows can be made.
    in_place = index.in_order and position.is_contiguous() and position.storage_offset() % d == 0
    sorted_pos = position if in_place else gather_rows(position, index.order)
    lengths = [domain.size[axis] if domain is not None and domain.periodic[axis] else None for axis in range(d)]
    threshold = distance_sq_threshold(cutoff, position.dtype)
    # 2D without periodic axes, where the backend packs rows as complex numbers: see the docstring.
    z = complex_rows(sorted_pos) if d == 2 and all(length is None for length in lengths) else None
    planar = z is not None
    dense = bool(index.pad) and index.scenes == 1 and n * width <= _DENSE_SLOTS_PER_CANDIDATE * total
    # Passive receivers read their senders from the copy of the positions ``shift`` ranks on (see
    # the docstring); past a dense row's last range it continues with more than ``width`` far slots.
    shift = 0
    if passive is not None and bool(passive.any()):
        shift = 1 << (n + width).bit_length()
        moved = (passive.to(starts.dtype) * shift).unsqueeze(1)
        starts, ends = starts + moved, ends + moved
    jumps = _expansion_jumps(starts, ends, across_receivers=not dense)
    if dense:
        # Blocks of whole receiver rows, in equal shares.
        num_blocks = max(round(n * width / _BLOCK_CANDIDATES), 1)
        bounds = [k * n // num_blocks for k in range(num_blocks + 1)]
        block_first = [a * width for a in bounds[:-1]]
        block_end = [b * width for b in bounds[1:]]
    else:
        # Every range's first candidate and every receiver's candidate count so far, over all receivers.
        running = torch.cumsum(per_receiver, 0)
        receiver_first = running - per_receiver  # each receiver's first candidate
        local_first = local_end - counts  # each range's first candidate among its receiver's
        range_first = local_first.add_(receiver_first.unsqueeze(1)).view(-1)
        jumps = jumps.view(-1)
        # Receiver blocks of about _BLOCK_CANDIDATES candidates each (equal shares: no small last
        # block paying every op's fixed cost for a few candidates).
        cuts = []
        num_blocks = max(round(total / _BLOCK_CANDIDATES), 1)
        if num_blocks > 1:
            marks = torch.arange(1, num_blocks, device=device) * (total / num_blocks)
            cuts = torch.unique(torch.searchsorted(running.contiguous(), marks.to(running.dtype), right=True)).tolist()
        bounds = [0] + [c for c in cuts if 0 < c < n] + [n]
        if len(bounds) == 2:  # one block: all candidates (no lookups, no syncs)
            block_first, block_end = [0], [total]
        else:
            block_first = receiver_first.index_select(0, torch.tensor(bounds[:-1], device=device)).tolist()
            block_end = running.index_select(0, torch.tensor(bounds[1:], device=device) - 1).tolist()
    size = max(e - f for f, e in zip(block_first, block_end))
    # Outputs sized for every candidate and filled block by block: the pages past the kept pairs
    # are never written, so they cost address space but no memory, and no final concatenation.
    # One buffer each: an output may outlive the others.
    out_recv, out_send = (empty_bytes(total * torch.int64.itemsize, device).view(torch.int64) for _ in range(2))
    out_dist = empty_bytes(total * position.dtype.itemsize, device).view(position.dtype)
    out_r = empty_bytes(total * d * position.dtype.itemsize, device).view(position.dtype).view(total, d)
    # Scratch, one block long, shared by all blocks; in the dense layout also the positions with
    # ``width`` entries at infinity appended (the slots past the last particle read them).
    f, i = position.dtype, _CANDIDATE_DTYPE
    complex_dtype = torch.complex128 if f == torch.float64 else torch.complex64
    geometry = [(size, complex_dtype)] if planar else [(size, f)] * d
    source_length = 2 * shift if shift else n + width
    far = ([(source_length, complex_dtype)] if planar else [(source_length, f)] * d) if dense or shift else []
    # The dense steps have a spare column per row: the jumps of its empty last ranges land there.
    steps = (size // width) * (width + 1) if dense else size + 1
    # In 2D the squares of r_ij (one complex number per slot) overwrite the steps, spent by then
    # (a working set 5.4 MB smaller at N = 10^4).
    shared_bytes = max(steps * i.itemsize, size * complex_dtype.itemsize) if planar else steps * i.itemsize
    shared, candidate_buf, work_buf, dist_sq_buf, keep_buf, *rest = _fresh_buffers(
        [(shared_bytes, torch.uint8), (size, i), (size, f), (size, f), (size, torch.bool)] + geometry + far, device)
    delta = shared[: steps * i.itemsize].view(i)
    squares_buf = shared[: size * complex_dtype.itemsize].view(complex_dtype) if planar else None
    geometry_bufs, far_bufs = rest[: len(geometry)], rest[len(geometry):]
    if planar:
        out_z = complex_rows(out_r)  # [E] x + iy, a view of the output rows
        columns = [z]
    else:
        columns = [sorted_pos[:, axis] for axis in range(d)]
    if dense or shift:
        for column, buf in zip(columns, far_bufs):
            buf[:n] = column
            buf[n:] = math.inf
            if shift:
                buf[shift: shift + n] = column
                buf[shift: shift + n].masked_fill_(passive, math.inf)
        sources = far_bufs
    else:
        sources = columns if planar else [c.contiguous() for c in columns]
    if dense:
        # Each later range's first slot in its row of an [N, width + 1] table of steps (a row's
        # first slot is its first range's start). The jumps of empty last ranges land in the
        # spare column, which no row reads.
        slot = local_end[:, :-1]  # each later range's first candidate: the previous one's end
        jumps = jumps[:, 1:]
    else:
        per_receiver = per_receiver.to(_CANDIDATE_DTYPE)
        ranks = torch.arange(n, dtype=_CANDIDATE_DTYPE, device=device)
    kept = 0
    for a, b, first, end in zip(bounds[:-1], bounds[1:], block_first, block_end):
        t = end - first
        if dense:
            # Row by row: the first slot is the first range's start, every later range's first
            # slot jumps from the previous range's end (empty ranges telescope), all else steps by 1.
            step = delta[: (b - a) * (width + 1)].view(b - a, width + 1)
            step.fill_(1)
            step[:, 0] = starts[a:b, 0]
            # Row by row (one thread per share of the rows; a 1-D index_add_ runs on one).
            step.scatter_add_(1, slot[a:b], jumps[a:b])
            candidate = torch.cumsum(step[:, :width], 1, dtype=_CANDIDATE_DTYPE,
                                     out=candidate_buf[:t].view(b - a, width)).view(-1)
        else:
            # Candidate ranks; the block restarts the telescoping sum at its first range's start.
            step = delta[: t + 1]
            step.fill_(1)
            step.index_add_(0, range_first[a * num_ranges: b * num_ranges] - first,
                            jumps[a * num_ranges: b * num_ranges])
            # The first jump is starts[a, 0] - ends[a - 1, -1] (starts[0, 0] for a = 0): restart at starts[a, 0].
            step[0] += ends[a - 1, -1] - 1 if a else -1
            candidate = torch.cumsum(step[:t], 0, dtype=_CANDIDATE_DTYPE, out=candidate_buf[:t])
            # Receiver ranks, each repeated once per candidate (one pass; a telescoping sum takes three).
            receiver = repeated_values(ranks[a:b], per_receiver[a:b], t)
        dist_sq = dist_sq_buf[:t]
        work = work_buf[:t]
        # r_ij = x_i - x_j, per axis (1-D gathers cost less than gathering [T, d] rows) or as
        # complex numbers; a dense block broadcasts each receiver's position over its row.
        for axis, (column, source, length) in enumerate(zip(columns, sources, lengths)):
            r = geometry_bufs[axis][:t]
            if dense:
                gather_values(source, candidate, out=r)
                torch.sub(column[a:b].unsqueeze(1), r.view(b - a, width), out=r.view(b - a, width))
            else:
                # The receivers' positions repeated in runs (a copy per receiver, no gather).
                scratch = squares_buf[:t] if planar else work  # the steps are spent
                torch.sub(repeated_values(column[a:b], per_receiver[a:b], t),
                          gather_values(source, candidate, out=scratch), out=r)
            if length is not None:
                r.copy_(domain.minimum_image(r, axis=axis))
        # Same association as pair_distance (no fused multiply-add), so dist_sq <= threshold is its
        # |r| < cutoff.
        if planar:
            squares = torch.view_as_real(squares_buf[:t])
            r_z = torch.view_as_real(geometry_bufs[0][:t])
            torch.mul(r_z, r_z, out=squares)
            torch.add(squares[:, 0], squares[:, 1], out=dist_sq)
        else:
            for axis in range(d):
                r = geometry_bufs[axis][:t]
                if axis == 0:
                    torch.mul(r, r, out=dist_sq)
                else:
                    dist_sq.add_(torch.mul(r, r, out=work))
        flat = indices_at_most(dist_sq, threshold, keep_buf[:t])  # self pairs are never candidates (_segments)
        stop = kept + flat.shape[0]
        if dense:
            receiver_rank = _floor_divide(flat, width, t, out=out_recv[kept:stop])
            if a:
                receiver_rank.add_(a)
        else:
            gather_values(receiver, flat, out=out_recv[kept:stop])
        gather_values(candidate, flat, out=out_send[kept:stop])
        if shift:
            out_send[kept:stop].bitwise_and_(shift - 1)
        if planar:
            gather_values(geometry_bufs[0][:t], flat, out=out_z[kept:stop])
        else:
            for axis in range(d):
                out_r[kept:stop, axis].copy_(gather_values(geometry_bufs[axis][:t], flat, out=work_buf[: flat.shape[0]]))
        # The root while the block is in cache.
        gather_values(dist_sq, flat, out=out_dist[kept:stop]).sqrt_()
        kept = stop
    return out_recv[:kept], out_send[:kept], out_r[:kept], out_dist[:kept]


def _caller_order(order: Tensor, recv: Tensor, send: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Rank-space pairs (sorted by rank) as caller indices sorted by (receiver, sender), and the
    permutation ``perm`` of the pairs: ``(receiver, sender, perm)``.

    Each receiver's senders are sorted in one batched row sort of a ``[N, max neighbours]`` block
    (cheaper than sorting all ``E`` keys), unless the neighbour counts are so uneven
    that the block would be much larger than ``E``.
    """
    n = order.shape[0]
    e = recv.shape[0]
    send_o = gather_values(order, send)
    counts = torch.bincount(recv, minlength=n)  # per rank
    width = int(counts.max()) if e else 0
    if n * width > 4 * e + 4096:
        key, perm = torch.sort(gather_values(order, recv) * n + send_o, stable=True)
        receiver = torch.div(key, n, rounding_mode="floor")
        return receiver, key - receiver * n, perm
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(n, device=order.device)
    first = torch.cumsum(counts, 0) - counts
    # Pair k goes to row order[recv_k] (its caller receiver), column k - first[recv_k] (its place
    # among its receiver's pairs): flat index shift[recv_k] + k, one gather and one addition.
    shift = order * width - first
    place = gather_values(shift, recv).add_(torch.arange(e, device=order.device))
    # int64 rows: the senders go in and come out without a conversion pass.
    block = torch.full((n, width), n, dtype=torch.int64, device=order.device)
    block.view(-1).index_copy_(0, place, send_o)
    # Sorted in place (the sentinel n sorts after every sender).
    senders, columns = torch.sort(block, dim=1, out=(block, torch.empty_like(block)))
    # One nonzero finds the filled entries for all outputs (two masked_selects would each search).
    filled = indices_at_most(senders.view(-1), torch.tensor(n - 1, device=senders.device))
    perm = gather_values((first.index_select(0, inverse).unsqueeze(1) + columns).view(-1), filled)
    # The rows are the caller's receivers (width 0: nothing was kept, no row to divide by).
    row_length = max(width, 1)
    receiver = _floor_divide(filled, row_length, n * row_length, out=torch.empty_like(filled))
    return receiver, gather_values(senders.view(-1), filled), perm

