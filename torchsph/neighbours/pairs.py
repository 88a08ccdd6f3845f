"""Neighbour pairs from a sorted cell hash.

``find_pairs`` returns every directed pair ``(i, j)``, ``i != j``, with ``|r_ij| < cutoff``, sorted by
receiver then sender. The search (all vectorised torch ops, memory O(N + E)) sorts the particles by
a cell hash (``torchsph.neighbours.cells``), expands each particle's stencil of cell rows into
candidates and filters them by distance (``torchsph.neighbours.candidates``), then returns to the
caller's order unless the particles already are in search order (the solver keeps them so: see
``cell_order``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import Tensor

from torchsph.backend import PairIndexCache, gather_rows, gather_values
from torchsph.neighbours.candidates import _caller_order, _pairs_in_rank_order
from torchsph.neighbours.cells import _row_index, default_rows_per_cutoff
from torchsph.neighbours.distance import pair_distance
from torchsph.neighbours.domain import Domain

__all__ = ["NeighbourPairs", "find_pairs", "cell_order", "search_order", "SearchOrder"]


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
        evaluated_at: the ``[N, d]`` position tensor ``r_ij`` and ``dist`` were computed from
            (``find_pairs``, ``at``), or ``None``: ``at`` given that same tensor, unchanged since
            (its ``_version``), returns these pairs instead of computing them again (without
            autograd; see ``at``).
        evaluated_version: ``evaluated_at._version`` when the geometry was computed.
        index_cache: structures derived from ``receiver`` and ``sender`` (``PairIndexCache``),
            shared with every ``at`` re-evaluation.
    """

    receiver: Tensor
    sender: Tensor
    r_ij: Tensor
    dist: Tensor
    num_particles: int
    cutoff: float
    domain: Domain | None = None
    evaluated_at: Tensor | None = field(default=None, compare=False, repr=False)
    evaluated_version: int = field(default=-1, compare=False, repr=False)
    index_cache: PairIndexCache = field(default_factory=PairIndexCache, compare=False, repr=False)

    @property
    def num_pairs(self) -> int:
        return int(self.receiver.shape[0])

    def at(self, position: Tensor) -> "NeighbourPairs":
        """The same index lists with ``r_ij`` and ``dist`` re-evaluated at ``position`` ``[N, d]``.

        Differentiable with respect to ``position``; the indices are data, not part of the graph.
        Given the very tensor the geometry was computed from, unchanged since, and no gradient to
        track, it returns ``self``: a step handed the list ``VerletList.within`` just evaluated
        computes nothing twice.
        """
        if self._evaluated_at(position):
            return self
        r_ij = self.displacement(position)
        return NeighbourPairs(self.receiver, self.sender, r_ij, pair_distance(r_ij),
                              self.num_particles, self.cutoff, self.domain, position, position._version,
                              self.index_cache)

    def displacement(self, position: Tensor) -> Tensor:
        """``[E, d]`` ``r_ij = x_i - x_j`` at ``position`` ``[N, d]`` on these index lists (minimum image
        on periodic axes), differentiable with respect to ``position``."""
        x_i = gather_rows(position, self.receiver)
        x_j = gather_rows(position, self.sender)
        return x_i - x_j if self.domain is None else self.domain.displacement(x_i, x_j)

    def _evaluated_at(self, position: Tensor) -> bool:
        if self.evaluated_at is not position or torch.compiler.is_compiling():
            return False
        if position._version != self.evaluated_version:
            return False  # changed in place since
        # Only a geometry without a graph is reused: one with a graph may have been freed by a
        # backward pass since, and a caller that needs gradients gets a fresh graph.
        return not self.r_ij.requires_grad and not (position.requires_grad and torch.is_grad_enabled())

    def to_edge_index(self) -> Tensor:
        """``[2, E]`` ``(sender, receiver)``: PyG's ``source_to_target`` convention."""
        return torch.stack([self.sender, self.receiver])

    def neighbour_counts(self) -> Tensor:
        """``[N]`` number of neighbours of each particle."""
        return torch.bincount(self.receiver, minlength=self.num_particles)


# ----------------------------------------------------------------------------------------------
# validation


def _check_inputs(position: Tensor, cutoff: float, domain: Domain | None) -> tuple[list[float], list[float]] | None:
    """Raise ``ValueError`` on bad input; return the points' per-axis ``(min, max)`` (``None`` for no points)."""
    if not isinstance(position, Tensor):
        raise ValueError(f"position must be a torch.Tensor of shape [N, d], got {type(position).__name__}")
    if position.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"position must have dtype float32 or float64, got {position.dtype}")
    if position.dim() != 2 or position.shape[1] not in (1, 2, 3):
        raise ValueError(f"position must have shape [N, d] with d in {{1, 2, 3}}, got {tuple(position.shape)}")
    if not isinstance(cutoff, (int, float)) or not math.isfinite(cutoff) or cutoff <= 0:
        raise ValueError(f"cutoff must be a finite number > 0, got {cutoff!r}")
    if position.shape[0] == 0:
        return None
    # One reduction gives every bound the search needs, and decides finiteness: NaN and inf
    # propagate into the bounds.
    bounds = tuple(b.tolist() for b in torch.aminmax(position.detach(), dim=0))
    if not all(math.isfinite(v) for v in bounds[0] + bounds[1]):
        bad = ~torch.isfinite(position).all(dim=1)
        first = int(bad.nonzero()[0])
        raise ValueError(f"position has non-finite values in {int(bad.sum())} particle(s), first index {first}")
    if domain is None:
        return bounds
    if domain.dim != position.shape[1]:
        raise ValueError(f"domain has d = {domain.dim} but position has d = {position.shape[1]}")
    for axis, (length, periodic) in enumerate(zip(domain.size, domain.periodic)):
        if periodic and length < 2.0 * cutoff:
            raise ValueError(
                f"periodic axis {axis} is {length:g} long, less than 2 * cutoff = {2 * cutoff:g}: "
                "the minimum image would not be unique; enlarge the box or reduce the cutoff"
            )
    # Bounds inside every closed axis: no particle is outside. Otherwise the exact test decides (the
    # bounds compare in float64, the test in the positions' dtype, as the documented check).
    inside = all(p or (lo >= dl and hi <= du) for p, lo, hi, dl, du in
                 zip(domain.periodic, bounds[0], bounds[1], domain.lower, domain.upper))
    if not inside:
        outside = domain.outside(position)
        if bool(outside.any()):
            first = int(outside.nonzero()[0])
            raise ValueError(
                f"{int(outside.sum())} particle(s) outside the non-periodic domain bounds "
                f"lower={domain.lower}, upper={domain.upper}; first index {first} at "
                f"{position[first].tolist()}"
            )
    return bounds


def _check_batch(batch: Tensor | None, position: Tensor) -> None:
    if batch is None:
        return
    if not isinstance(batch, Tensor) or batch.dtype != torch.int64:
        raise ValueError(f"batch must be an int64 tensor of shape [N], got {getattr(batch, 'dtype', type(batch))}")
    if batch.shape != (position.shape[0],):
        raise ValueError(f"batch must have shape [N] = [{position.shape[0]}], got {tuple(batch.shape)}")
    if batch.numel() and int(batch.min()) < 0:
        raise ValueError(f"batch must be >= 0 (a scene index), got min {int(batch.min())}")



def _empty_pairs(position: Tensor, cutoff: float, domain: Domain | None) -> NeighbourPairs:
    index = torch.zeros(0, dtype=torch.int64, device=position.device)
    return NeighbourPairs(index, index.clone(), position.new_zeros(0, position.shape[1]),
                          position.new_zeros(0), int(position.shape[0]), float(cutoff), domain)


def find_pairs(
    position: Tensor,
    *,
    cutoff: float,
    domain: Domain | None = None,
    batch: Tensor | None = None,
    rows_per_cutoff: int | None = None,
) -> NeighbourPairs:
    """All directed pairs closer than ``cutoff``, sorted by receiver then sender.

    Args:
        position: ``[N, d]`` float32/float64 positions [m], d in {1, 2, 3}.
        cutoff: search radius [m]; pairs with ``|r_ij| < cutoff`` are returned.
        domain: box and periodic axes; ``None`` for free space (no bounds, no wrapping).
        batch: optional ``[N]`` int64 scene index >= 0 of every particle (independent scenes
            concatenated, PyG style, sharing ``domain``): no pair joins two scenes.
        rows_per_cutoff: 1, 2 or 3; the row height is ``cutoff / rows_per_cutoff`` (a tuning knob;
            ``None``: ``default_rows_per_cutoff(d)``, the value ``cell_order`` sorts by).

    Returns:
        ``NeighbourPairs`` with both directions, no self pairs, ``r_ij = x_i - x_j``. In search order
        the tensors are views of buffers sized for every candidate, of which only the kept part was
        ever written (resident memory O(E)); ``torch.save`` writes a view's whole buffer, so save
        ``.clone()`` copies.

    Raises:
        ValueError: wrong shape or dtype, non-finite positions, ``cutoff <= 0``, a particle outside a
            non-periodic domain, or a periodic axis shorter than ``2 * cutoff``.
    """
    return _find_pairs(position, cutoff=cutoff, domain=domain, batch=batch, rows_per_cutoff=rows_per_cutoff)


def _find_pairs(position: Tensor, *, cutoff: float, domain: Domain | None = None, batch: Tensor | None = None,
                rows_per_cutoff: int | None = None, passive: Tensor | None = None,
                ordered: "SearchOrder | None" = None) -> NeighbourPairs:
    """``find_pairs`` less the pairs between two ``passive`` particles (``[N]`` bool, optional), left out
    by the search itself; ``ordered``: the ``search_order`` the particles ``position`` were put in
    (its search structure is reused, nothing is checked or sorted again)."""
    if ordered is None:
        bounds = _check_inputs(position, cutoff, domain)
        _check_batch(batch, position)
    elif (ordered.cutoff, ordered.domain, ordered.order.shape[0]) != (float(cutoff), domain, position.shape[0]):
        raise ValueError("the search order was made for another cutoff, domain or number of particles")
    if rows_per_cutoff is None:
        rows_per_cutoff = default_rows_per_cutoff(position.shape[1])
    if rows_per_cutoff not in (1, 2, 3):
        raise ValueError(f"rows_per_cutoff must be 1, 2 or 3, got {rows_per_cutoff!r}")
    n = int(position.shape[0])
    cutoff = float(cutoff)
    if n < 2:
        return _empty_pairs(position, cutoff, domain)
    with torch.no_grad():
        if ordered is None:
            index = _row_index(position.detach(), cutoff, domain, rows_per_cutoff, batch, bounds)
        else:
            index = ordered.index
        if passive is not None and not index.in_order:
            passive = passive.index_select(0, index.order)
        recv, send, r_ij, dist = _pairs_in_rank_order(position.detach(), cutoff, index, domain, passive)
        if not index.in_order:
            # Back to the caller's indices. Particles kept in search order (the solver's) skip this.
            recv, send, perm = _caller_order(index.order, recv, send)
            r_ij = gather_rows(r_ij, perm)
            dist = gather_values(dist, perm)
    pairs = NeighbourPairs(recv, send, r_ij, dist, n, cutoff, domain, position, position._version)
    # Geometry stays differentiable: re-evaluate it on the final index lists.
    return pairs.at(position) if position.requires_grad else pairs


class SearchOrder(NamedTuple):
    """``cell_order``'s permutation with the search structure it was found from, that of the permuted
    particles (``search_order``)."""

    order: Tensor
    index: _RowIndex
    cutoff: float
    domain: Domain | None


def search_order(position: Tensor, *, cutoff: float, domain: Domain | None = None) -> SearchOrder:
    """``cell_order(position, cell_size=cutoff, domain=domain)`` and the search structure of the
    permuted particles ``position[order]``: a search of those with that cutoff (``_find_pairs``,
    ``ordered=``) builds no structure of its own.

    The structure of the permuted particles is this one re-indexed: every per-particle value is
    computed elementwise (the same bits at the new index), the bounds and bin counts do not depend
    on the order, and a stable sort of sorted keys is the identity.

    Raises:
        ValueError: any input ``find_pairs`` rejects.
    """
    bounds = _check_inputs(position, cutoff, domain)
    n = int(position.shape[0])
    cutoff = float(cutoff)
    rows = default_rows_per_cutoff(position.shape[1])
    if n < 2:
        order = torch.arange(n, device=position.device)
        return SearchOrder(order, None, cutoff, domain)
    with torch.no_grad():
        index = _row_index(position.detach(), cutoff, domain, rows, None, bounds)
    in_order = dataclasses.replace(index, order=torch.arange(n, device=position.device), in_order=True)
    return SearchOrder(index.order, in_order, cutoff, domain)


def cell_order(position: Tensor, *, cell_size: float, domain: Domain | None = None,
               batch: Tensor | None = None) -> Tensor:
    """A permutation ``[N]`` into the order ``find_pairs`` searches in for ``cutoff = cell_size`` [m].

    Apply it with ``state.permute(order)``: neighbours then sit close in memory, which speeds up
    every gather of a pair pass, and a ``find_pairs`` call with that cutoff on the permuted particles
    skips its reorder back to the caller's indices (the solver calls it at every list rebuild).
    """
    bounds = _check_inputs(position, cell_size, None)
    _check_batch(batch, position)
    if position.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=position.device)
    with torch.no_grad():
        rows = default_rows_per_cutoff(position.shape[1])
        return _row_index(position.detach(), float(cell_size), domain, rows, batch, bounds).order
