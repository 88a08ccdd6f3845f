"""Neighbour lists reused while valid: built with ``cutoff + skin``, rebuilt after ``skin / 2`` of motion."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torchsph.backend import PairIndexCache, gather_rows, indices_at_most, row_pointer_dtype, sorted_insertion_points
from torchsph.neighbours.csr import receiver_row_pointer, sorted_receiver_row_pointer
from torchsph.neighbours.distance import distance_sq_threshold, safe_sqrt, squared_pair_distance
from torchsph.neighbours.domain import Domain
from torchsph.neighbours.pairs import NeighbourPairs, SearchOrder, _find_pairs, find_pairs

__all__ = ["VerletList", "build_verlet_list"]


@dataclass(frozen=True)
class VerletList:
    """Pairs within ``cutoff + skin`` of the positions they were built at.

    Between rebuilds, ``at(position)`` re-evaluates ``r_ij`` and ``dist`` on the same index lists.
    The list still holds every pair closer than ``cutoff`` as long as no particle moved more than
    ``skin / 2`` since the build (two particles approach by at most ``skin``); ``needs_rebuild``
    says when that no longer holds. Pairs between ``cutoff`` and ``cutoff + skin`` stay in the list:
    compactly supported kernels give them zero weight.

    Attributes:
        pairs: the pairs at build time.
        reference_position: ``[N, d]`` positions at build time [m].
        cutoff: the interaction radius [m].
        skin: the extra search distance [m].
    """

    pairs: NeighbourPairs
    reference_position: Tensor
    cutoff: float
    skin: float

    @property
    def domain(self) -> Domain | None:
        return self.pairs.domain

    def max_displacement(self, position: Tensor) -> float:
        """Largest distance any particle moved since the build [m] (minimum image on periodic axes)."""
        if position.shape != self.reference_position.shape:
            raise ValueError(
                f"position has shape {tuple(position.shape)}, the list was built for "
                f"{tuple(self.reference_position.shape)}"
            )
        if position.shape[0] == 0:
            return 0.0
        moved = position.detach() - self.reference_position
        if self.domain is not None:
            moved = self.domain.minimum_image(moved)
        squares = moved * moved
        # In 2D the two columns added: the sum over rows of two (a reduction along a short last axis
        # costs several times more), the same number.
        sq = squares[:, 0] + squares[:, 1] if squares.shape[1] == 2 else squares.sum(dim=1)
        return float(sq.max().sqrt())

    def needs_rebuild(self, position: Tensor) -> bool:
        """True once some particle moved more than ``skin / 2`` since the build."""
        return self.max_displacement(position) > 0.5 * self.skin

    def at(self, position: Tensor) -> NeighbourPairs:
        """The build's index lists with geometry at ``position`` ``[N, d]``."""
        return self.pairs.at(position)

    def within(self, position: Tensor, radius: float) -> NeighbourPairs:
        """The pairs of the list closer than ``radius`` [m] at ``position`` ``[N, d]``, in list order.

        The skin holds about (1 + skin / cutoff)^d times the pairs within the cutoff (twice as many
        at skin = 0.4 cutoff in 2D); every pair pass of a step pays for them although the kernel
        gives them zero weight. A step whose particles move by at most ``delta`` needs the pairs
        within ``cutoff + 2 delta``: compacting to those once per step halves the pair passes.
        """
        listed = self.pairs
        if listed._evaluated_at(position):  # the build's own positions: its distances hold
            keep = indices_at_most(listed.dist, _largest_below(float(radius), listed.dist.dtype))
            r_kept = gather_rows(listed.r_ij, keep)
            dist = gather_rows(listed.dist, keep)
        else:
            r_ij = listed.displacement(position)
            # Filter on |r|^2 (exactly |r| < radius, see distance_sq_threshold): the square root is
            # taken for the kept pairs only.
            sq = squared_pair_distance(r_ij)
            keep = indices_at_most(sq, distance_sq_threshold(float(radius), sq.dtype))
            r_kept = gather_rows(r_ij, keep)
            dist = safe_sqrt(gather_rows(sq, keep))
        return NeighbourPairs(gather_rows(listed.receiver, keep), gather_rows(listed.sender, keep),
                              r_kept, dist, listed.num_particles, float(radius), listed.domain, position,
                              position._version, _kept_index_cache(listed, keep))


@functools.lru_cache(maxsize=64)
def _largest_below(radius: float, dtype: torch.dtype) -> Tensor:
    """The largest ``s`` of ``dtype`` below ``radius``: ``dist <= s`` is ``dist < radius`` (a 0-d CPU
    tensor; cached, do not modify)."""
    # On the CPU explicitly: a 0-d CPU tensor meets tensors of any device, and a cached one made under a
    # torch.device context would otherwise live on that context's device.
    return torch.nextafter(torch.tensor(radius, dtype=dtype, device="cpu"),
                           torch.tensor(-math.inf, dtype=dtype, device="cpu"))


def _kept_index_cache(listed: NeighbourPairs, keep: Tensor) -> PairIndexCache:
    """The index cache of the pairs ``keep`` (ascending) of ``listed``, with the receivers' CSR row
    pointer where ``listed`` has one (``receiver_row_pointer``, built once per list): the kept pairs
    of receiver ``i`` begin after the kept pairs before ``listed``'s row ``i``, one binary search per
    particle instead of a sortedness check, a count and a cumulative sum over the kept pairs (the
    same pointer)."""
    cache = PairIndexCache()
    rows = receiver_row_pointer(listed)
    if rows is not None and keep.shape[0] > 0:
        dtype = row_pointer_dtype(keep.shape[0], listed.num_particles)
        cache.row_pointer = sorted_insertion_points(keep, rows.to(keep.dtype), dtype)
    return cache


def build_verlet_list(position: Tensor, *, cutoff: float, skin: float, domain: Domain | None = None,
                      batch: Tensor | None = None, passive: Tensor | None = None,
                      ordered: SearchOrder | None = None) -> VerletList:
    """Search pairs within ``cutoff + skin`` and remember the positions [m].

    ``batch``: optional ``[N]`` scene index, as in ``find_pairs`` (no pair joins two scenes).
    ``passive``: optional ``[N]`` bool; pairs whose receiver and sender are both passive are left out
    (wall particles, where no sum of the step reads a wall-wall pair), by the search itself. The
    other pairs keep their order, so every row of an active receiver is the same as without ``passive``.
    ``ordered``: the ``search_order(..., cutoff=cutoff + skin)`` that ``position`` was permuted by
    (no batch): the search reuses its structure.

    Raises:
        ValueError: ``skin < 0``, a ``passive`` of another shape or dtype, an ``ordered`` made for
            another search, or any input ``find_pairs`` rejects.
    """
    if not skin >= 0:
        raise ValueError(f"skin must be >= 0, got {skin!r}")
    if passive is not None and (not isinstance(passive, Tensor) or passive.shape != (position.shape[0],)
                                or passive.dtype != torch.bool):
        raise ValueError(f"passive must be a bool tensor of shape [{position.shape[0]}], got "
                         f"{getattr(passive, 'dtype', type(passive))} {tuple(getattr(passive, 'shape', ()))}")
    if ordered is not None and batch is not None:
        raise ValueError("build_verlet_list: ordered= is for unbatched particles")
    pairs = _find_pairs(position, cutoff=cutoff + skin, domain=domain, batch=batch, passive=passive, ordered=ordered)
    # The search sorts by receiver: its CSR row pointer is one binary search per particle.
    sorted_receiver_row_pointer(pairs)
    return VerletList(pairs, position.detach().clone(), float(cutoff), float(skin))

