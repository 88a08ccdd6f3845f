"""Neighbour pairs from a sorted cell hash.

``find_pairs`` returns every directed pair ``(i, j)``, ``i != j``, with ``|r_ij| < cutoff``, sorted by
receiver then sender. The search (all vectorised torch ops, memory O(N + E)):

1. Integer cell coordinates on the *row axes* (every axis but the first), a linear hash of those
   coordinates (the *row id*), and a stable sort of the particles by ``(row, x)``: one ``argsort``
   of a float64 key ``dense_row * W + x``. Only occupied rows exist in the key (``torch.unique``),
   so memory never grows with the volume of the domain.
2. Inside a row the particles are sorted along the first axis, so the 3 neighbouring cells of a row
   (and any window ``[x - w, x + w]``) are one contiguous run found by ``searchsorted``: the 3^d
   cell stencil collapses to 3^(d-1) rows, each trimmed to the exact window the cutoff allows.
3. Half the stencil is searched (rows whose offset is lexicographically positive, plus the forward
   half of the particle's own row); each candidate is decided by an exact, antisymmetric predicate,
   so no pair is found twice, also on periodic boxes only 2–3 cutoffs wide.
4. A distance filter, the mirrored half, and one sort by ``receiver * N + sender``.

Rows are ``cutoff / rows_per_cutoff`` high (no smaller than ``cutoff / 2``): halving the row height
cuts the candidates from about 1.9x to 1.5x the kept pairs in 2D (see ``benchmarks/neighbours.py``).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torchsph.neighbours.domain import Domain

__all__ = ["NeighbourPairs", "find_pairs", "cell_order", "pair_distance"]

# Relative slack on the search windows: the windows are supersets, the distance filter is exact.
_WINDOW_SLACK = 1e-6


def pair_distance(r_ij: Tensor) -> Tensor:
    """``|r_ij|`` over the last axis (``[E, d] -> [E]``) with a finite (zero) gradient at ``r_ij = 0``."""
    sq = r_ij[..., 0] * r_ij[..., 0]
    for k in range(1, r_ij.shape[-1]):
        sq = sq + r_ij[..., k] * r_ij[..., k]
    positive = sq > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, sq, torch.ones_like(sq))), torch.zeros_like(sq))


@dataclass(frozen=True)
class NeighbourPairs:
    """Directed neighbour pairs: receiver ``i`` accumulates, sender ``j`` contributes.

    Attributes:
        receiver: ``[E]`` int64 index ``i``.
        sender: ``[E]`` int64 index ``j``; both ``(i, j)`` and ``(j, i)`` are present, no ``i == j``.
        r_ij: ``[E, d]`` ``x_i - x_j`` [m], minimum image on periodic axes.
        dist: ``[E]`` ``|r_ij|`` [m].
        num_particles: ``N``, the number of particles the indices refer to.
        cutoff: the search radius the list was built with [m] (it may include a skin).
        domain: the domain used for the minimum image, or ``None`` for free space.
    """

    receiver: Tensor
    sender: Tensor
    r_ij: Tensor
    dist: Tensor
    num_particles: int
    cutoff: float
    domain: Domain | None = None

    @property
    def num_pairs(self) -> int:
        return int(self.receiver.shape[0])

    def at(self, position: Tensor) -> "NeighbourPairs":
        """The same index lists with ``r_ij`` and ``dist`` re-evaluated at ``position`` ``[N, d]``.

        Differentiable with respect to ``position``; the indices are data, not part of the graph.
        """
        x_i = position.index_select(0, self.receiver)
        x_j = position.index_select(0, self.sender)
        r_ij = x_i - x_j if self.domain is None else self.domain.displacement(x_i, x_j)
        return NeighbourPairs(self.receiver, self.sender, r_ij, pair_distance(r_ij),
                              self.num_particles, self.cutoff, self.domain)

    def to_edge_index(self) -> Tensor:
        """``[2, E]`` ``(sender, receiver)``: PyG's ``source_to_target`` convention."""
        return torch.stack([self.sender, self.receiver])

    def neighbour_counts(self) -> Tensor:
        """``[N]`` number of neighbours of each particle."""
        return torch.bincount(self.receiver, minlength=self.num_particles)


# ----------------------------------------------------------------------------------------------
# validation


def _check_inputs(position: Tensor, cutoff: float, domain: Domain | None) -> None:
    if not isinstance(position, Tensor):
        raise ValueError(f"position must be a torch.Tensor of shape [N, d], got {type(position).__name__}")
    if position.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"position must have dtype float32 or float64, got {position.dtype}")
    if position.dim() != 2 or position.shape[1] not in (1, 2, 3):
        raise ValueError(f"position must have shape [N, d] with d in {{1, 2, 3}}, got {tuple(position.shape)}")
    if not isinstance(cutoff, (int, float)) or not math.isfinite(cutoff) or cutoff <= 0:
        raise ValueError(f"cutoff must be a finite number > 0, got {cutoff!r}")
    bad = ~torch.isfinite(position).all(dim=1)
    if bool(bad.any()):
        first = int(bad.nonzero()[0])
        raise ValueError(f"position has non-finite values in {int(bad.sum())} particle(s), first index {first}")
    if domain is None:
        return
    if domain.dim != position.shape[1]:
        raise ValueError(f"domain has d = {domain.dim} but position has d = {position.shape[1]}")
    for axis, (length, periodic) in enumerate(zip(domain.size, domain.periodic)):
        if periodic and length < 2.0 * cutoff:
            raise ValueError(
                f"periodic axis {axis} is {length:g} long, less than 2 * cutoff = {2 * cutoff:g}: "
                "the minimum image would not be unique; enlarge the box or reduce the cutoff"
            )
    outside = domain.outside(position)
    if bool(outside.any()):
        first = int(outside.nonzero()[0])
        raise ValueError(
            f"{int(outside.sum())} particle(s) outside the non-periodic domain bounds "
            f"lower={domain.lower}, upper={domain.upper}; first index {first} at "
            f"{position[first].tolist()}"
        )


# ----------------------------------------------------------------------------------------------
# the search


@dataclass(frozen=True)
class _Axis:
    """Row discretisation of one row axis."""

    lower: float
    length: float  # periodic length, or span for closed axes
    count: int  # number of rows along the axis
    height: float
    periodic: bool


def _row_axes(position64: Tensor, cutoff: float, domain: Domain | None, rows_per_cutoff: int) -> list[_Axis]:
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
                lower = float(position64[:, axis].min())
                upper = float(position64[:, axis].max())
            span = max(upper - lower, 0.0)
            count = int(span // target) + 1
            axes.append(_Axis(lower, span, count, target, False))
    return axes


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
    return out


def _row_coordinates(position64: Tensor, axes: list[_Axis]) -> list[Tensor]:
    coords = []
    for k, axis in enumerate(axes, start=1):
        c = torch.floor((position64[:, k] - axis.lower) / axis.height).to(torch.int64)
        c = torch.remainder(c, axis.count) if axis.periodic else c.clamp_(0, axis.count - 1)
        coords.append(c)
    return coords


@dataclass(frozen=True)
class _RowIndex:
    """Particles sorted by ``(row, x)``: the search structure of one build."""

    order: Tensor  # [N] rank -> particle
    sorted_key: Tensor  # [N] float64, ascending
    sorted_x: Tensor  # [N] float64, x relative to the row start
    sorted_coords: list[Tensor]  # per row axis, [N] int64
    occupied: Tensor  # [R] int64 sorted ids of the occupied rows
    axes: list[_Axis]
    strides: list[int]
    row_pitch: float
    x_length: float
    periodic_x: bool


def _row_index(position: Tensor, cutoff: float, domain: Domain | None, rows_per_cutoff: int) -> _RowIndex:
    n = position.shape[0]
    position64 = position.to(torch.float64)
    axes = _row_axes(position64, cutoff, domain, rows_per_cutoff)
    periodic_x = domain is not None and domain.periodic[0]
    if periodic_x:
        x_length = domain.size[0]
        x_rel = torch.remainder(position64[:, 0] - domain.lower[0], x_length)
    else:
        x_lower = domain.lower[0] if domain is not None else float(position64[:, 0].min())
        x_rel = position64[:, 0] - x_lower
        x_length = float(x_rel.max())
    row_pitch = x_length + 4.0 * cutoff  # rows never overlap in key space

    coords = _row_coordinates(position64, axes)
    strides, stride = [], 1
    for axis in axes:
        strides.append(stride)
        stride *= axis.count
    if stride > 2**62:
        raise ValueError("domain too large for the row hash (more than 2^62 rows); split the domain")
    row_id = torch.zeros(n, dtype=torch.int64, device=position.device)
    for c, st in zip(coords, strides):
        row_id += c * st
    occupied, dense_row = torch.unique(row_id, sorted=True, return_inverse=True)
    key = dense_row.to(torch.float64) * row_pitch + x_rel
    order = torch.argsort(key, stable=True)
    return _RowIndex(order, key.index_select(0, order), x_rel.index_select(0, order),
                     [c.index_select(0, order) for c in coords], occupied, axes, strides, row_pitch,
                     x_length, periodic_x)


def _segments(index: _RowIndex, cutoff: float) -> tuple[Tensor, Tensor]:
    """``[N, S]`` rank ranges ``[start, end)`` holding every candidate neighbour, ascending per row."""
    n = index.order.shape[0]
    device = index.order.device
    slack = _WINDOW_SLACK * cutoff + 8.0 * float(index.sorted_key[-1].abs()) * torch.finfo(torch.float64).eps
    lows, highs = [], []
    for steps, half_width in _stencil(index.axes, cutoff):
        q = torch.zeros(n, dtype=torch.int64, device=device)
        valid = torch.ones(n, dtype=torch.bool, device=device)
        for c, st, axis, step in zip(index.sorted_coords, index.strides, index.axes, steps):
            cc = c + step
            if axis.periodic:
                cc = torch.remainder(cc, axis.count)
            else:
                valid &= (cc >= 0) & (cc < axis.count)
            q += cc * st
        slot = torch.searchsorted(index.occupied, q).clamp_(max=index.occupied.numel() - 1)
        valid &= index.occupied.index_select(0, slot) == q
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
    starts = torch.searchsorted(index.sorted_key, torch.stack(lows), side="left").t().contiguous()
    ends = torch.searchsorted(index.sorted_key, torch.stack(highs), side="right").t().contiguous()
    ends = torch.maximum(ends, starts)
    periodic = index.periodic_x or any(a.periodic for a in index.axes)
    if periodic and starts.shape[1] > 1:
        # Disjoint ranges; ordering them by start makes each receiver's senders ascending.
        starts, perm = torch.sort(starts, dim=1)
        ends = torch.gather(ends, 1, perm)
    return starts, ends


def _pairs_in_rank_order(position: Tensor, cutoff: float, index: _RowIndex, domain: Domain | None):
    """Pairs in rank space, sorted by (receiver rank, sender rank): ``(recv, send, r_ij, dist_sq)``."""
    n, d = position.shape
    starts, ends = _segments(index, cutoff)
    counts = ends - starts
    sorted_pos = position.index_select(0, index.order)
    s = counts.shape[1]
    max_count = int(counts.max())
    total = int(counts.sum())
    if total == 0:
        empty = counts.new_zeros(0)
        return empty, empty, position.new_zeros(0, d), position.new_zeros(0)
    if n * s * max_count <= 3 * total + 4096:
        # Padded [N, S*M] block: receivers broadcast, only senders are gathered, one axis at a time
        # (index_select on 1-D columns and no reduction over a tiny last axis: both much faster).
        steps = torch.arange(max_count, device=counts.device)
        valid = (steps < counts.unsqueeze(-1)).view(n, -1)
        cand = torch.where(valid, (starts.unsqueeze(-1) + steps).view(n, -1), 0)
        flat_cand = cand.view(-1)
        columns = []
        dist_sq = None
        for axis in range(d):
            x = sorted_pos[:, axis].contiguous()
            r = (x.unsqueeze(1) - x.index_select(0, flat_cand).view(n, -1))
            if domain is not None and domain.periodic[axis]:
                length = domain.size[axis]
                r = r - length * torch.round(r * (1.0 / length))
            columns.append(r)
            dist_sq = r * r if dist_sq is None else dist_sq.addcmul_(r, r)
        # |r| < cutoff exactly as documented (dist_sq < cutoff^2 differs within an ulp of the cutoff).
        keep = valid & (torch.sqrt(dist_sq) < cutoff)
        keep &= cand != torch.arange(n, device=counts.device).unsqueeze(1)
        flat = keep.view(-1).nonzero().squeeze(1)
        recv = torch.div(flat, cand.shape[1], rounding_mode="floor")
        r_ij = torch.stack([r.view(-1).index_select(0, flat) for r in columns], dim=1)
        return recv, flat_cand.index_select(0, flat), r_ij, dist_sq.view(-1).index_select(0, flat)
    # Exact expansion for very uneven ranges (clustered particles).
    flat_counts = counts.reshape(-1)
    seg = torch.repeat_interleave(torch.arange(n * s, device=counts.device), flat_counts)
    first = torch.cumsum(flat_counts, 0) - flat_counts
    cand = torch.arange(total, device=counts.device) - first.index_select(0, seg)
    cand += starts.reshape(-1).index_select(0, seg)
    recv = seg // s
    r_ij = sorted_pos.index_select(0, recv) - sorted_pos.index_select(0, cand)
    if domain is not None:
        r_ij = domain.minimum_image(r_ij)
    dist_sq = (r_ij * r_ij).sum(dim=-1)
    keep = ((torch.sqrt(dist_sq) < cutoff) & (cand != recv)).nonzero().squeeze(1)
    return recv[keep], cand[keep], r_ij[keep], dist_sq[keep]


def _empty_pairs(position: Tensor, cutoff: float, domain: Domain | None) -> NeighbourPairs:
    index = torch.zeros(0, dtype=torch.int64, device=position.device)
    return NeighbourPairs(index, index.clone(), position.new_zeros(0, position.shape[1]),
                          position.new_zeros(0), int(position.shape[0]), float(cutoff), domain)


def find_pairs(
    position: Tensor,
    *,
    cutoff: float,
    domain: Domain | None = None,
    rows_per_cutoff: int = 2,
) -> NeighbourPairs:
    """All directed pairs closer than ``cutoff``, sorted by receiver then sender.

    Args:
        position: ``[N, d]`` float32/float64 positions [m], d in {1, 2, 3}.
        cutoff: search radius [m]; pairs with ``|r_ij| < cutoff`` are returned.
        domain: box and periodic axes; ``None`` for free space (no bounds, no wrapping).
        rows_per_cutoff: 1 or 2; the row height is ``cutoff / rows_per_cutoff`` (a tuning knob).

    Returns:
        ``NeighbourPairs`` with both directions, no self pairs, ``r_ij = x_i - x_j``.

    Raises:
        ValueError: wrong shape or dtype, non-finite positions, ``cutoff <= 0``, a particle outside a
            non-periodic domain, or a periodic axis shorter than ``2 * cutoff``.
    """
    _check_inputs(position, cutoff, domain)
    if rows_per_cutoff not in (1, 2):
        raise ValueError(f"rows_per_cutoff must be 1 or 2, got {rows_per_cutoff!r}")
    n = int(position.shape[0])
    cutoff = float(cutoff)
    if n < 2:
        return _empty_pairs(position, cutoff, domain)
    with torch.no_grad():
        index = _row_index(position.detach(), cutoff, domain, rows_per_cutoff)
        recv, send, r_ij, dist_sq = _pairs_in_rank_order(position.detach(), cutoff, index, domain)
        order = index.order
        if not bool((order == torch.arange(n, device=order.device)).all()):
            # Back to the caller's indices; sorting restores (receiver, sender) order. Particles kept
            # in cell order (see ``cell_order``) skip this step.
            key, perm = torch.sort(order.index_select(0, recv) * n + order.index_select(0, send), stable=True)
            recv = torch.div(key, n, rounding_mode="floor")
            send = key - recv * n
            r_ij = r_ij.index_select(0, perm)
            dist_sq = dist_sq.index_select(0, perm)
    pairs = NeighbourPairs(recv, send, r_ij, torch.sqrt(dist_sq), n, cutoff, domain)
    # Geometry stays differentiable: re-evaluate it on the final index lists.
    return pairs.at(position) if position.requires_grad else pairs


def cell_order(position: Tensor, *, cell_size: float, domain: Domain | None = None) -> Tensor:
    """A permutation ``[N]`` that sorts particles by a linear hash of cells of ``cell_size`` [m].

    Apply it with ``state.permute(order)``: neighbours then sit close in memory, which speeds up
    every gather of a pair pass.
    """
    _check_inputs(position, cell_size, None)
    if position.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=position.device)
    pos = position.detach().to(torch.float64)
    lower = pos.min(dim=0).values if domain is None else torch.tensor(domain.lower, dtype=torch.float64,
                                                                       device=pos.device)
    cells = torch.floor((pos - lower) / cell_size).to(torch.int64)
    cells -= cells.min(dim=0).values
    dims = cells.max(dim=0).values + 1
    hash_ = cells[:, -1].clone()
    for axis in range(pos.shape[1] - 2, -1, -1):
        hash_ = hash_ * dims[axis] + cells[:, axis]
    return torch.argsort(hash_, stable=True)
