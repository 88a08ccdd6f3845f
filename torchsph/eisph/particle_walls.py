"""Particle walls: the generalised wall boundary condition of Adami, Hu & Adams (2012)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchsph.backend import gather_rows, true_indices, where_rows
from torchsph.neighbours.csr import receiver_row_pointer
from torchsph.neighbours.pairs import NeighbourPairs
from torchsph.sph.operators import PairGeometry, rowwise_dot
from torchsph.sph.scatter import sum_over_neighbours

__all__ = ["WallState", "adami_wall_state", "wall_fluid_pairs", "pair_fluid_flags", "ramped_wall_velocity"]


@dataclass(frozen=True)
class WallState:
    """Extrapolated wall quantities, per particle (meaningful on wall particles only).

    Attributes:
        pressure: ``[N]`` wall pressure p_w [Pa].
        ghost_velocity: ``[N, d]`` no-slip ghost velocity 2 u_w - ũ_w [m/s] used by viscosity.
    """

    pressure: Tensor
    ghost_velocity: Tensor


def adami_wall_state(
    pressure: Tensor,
    velocity: Tensor,
    density: Tensor,
    body_acceleration: Tensor,
    is_fluid: Tensor,
    geometry: PairGeometry,
) -> WallState:
    """Wall pressure and ghost velocity from the fluid neighbours of each wall particle.

    ``p_w = (sum_f p_f W_wf + (g - a_w) · sum_f rho_f r_wf W_wf) / sum_f W_wf`` and
    ``u_ghost = 2 u_w - sum_f u_f W_wf / sum_f W_wf``, with ``r_wf = x_w - x_f``. Walls are taken as
    unaccelerated (a_w = 0). In EISPH the wall pressure is computed from the previous fluid
    pressures, before the fluid pressure update (the explicit formula reads the neighbours' p^n).

    Args:
        pressure: ``[N]`` current pressures p^n [Pa].
        velocity: ``[N, d]`` velocities; walls hold the prescribed wall velocity [m/s].
        density: ``[N]`` fluid densities used in the hydrostatic term [kg/m^3].
        body_acceleration: ``[N, d]`` body force per unit mass at each particle [m/s^2].
        is_fluid: ``[N]`` bool.
        geometry: pair geometry; only pairs with a wall receiver and a fluid sender are used.

    References:
        Adami, Hu & Adams (2012), A generalized wall boundary condition for smoothed particle
        hydrodynamics, J. Comput. Phys. 231:7057, doi:10.1016/j.jcp.2012.05.005, eqs. (22), (23), (27).
    """
    pairs = geometry.pairs
    n, d = velocity.shape
    if torch.compiler.is_compiling():
        # torch.compile: mask instead of selecting (nonzero's data-dependent size breaks the graph);
        # the other pairs add exact zeros, so the sums are the same.
        use = _wall_fluid_mask(pairs, is_fluid)
        recv, send, r_wf = pairs.receiver, pairs.sender, pairs.r_ij
        w = torch.where(use, geometry.w_ij, torch.zeros_like(geometry.w_ij))
    else:
        idx = wall_fluid_pairs(pairs, is_fluid)
        recv = gather_rows(pairs.receiver, idx)
        send = gather_rows(pairs.sender, idx)
        w = gather_rows(geometry.w_ij, idx)
        r_wf = gather_rows(pairs.r_ij, idx)
    # One gather of the senders' fields [p, rho, u]; their products with W_wf are the sums' columns.
    sender_fields = gather_rows(torch.cat([pressure.unsqueeze(1), density.unsqueeze(1), velocity], dim=1), send)
    weighted = w.unsqueeze(1) * sender_fields
    values = torch.cat([w.unsqueeze(1), weighted[:, :1], weighted[:, 1:2] * r_wf, weighted[:, 2:]], dim=1)
    # Compiled: a sum over every pair (CSR where the compiled step prepared it); eager: the subset.
    sums = (sum_over_neighbours(values, pairs, n) if torch.compiler.is_compiling()
            else velocity.new_zeros((n, 2 + 2 * d)).index_add(0, recv, values))
    w_sum = sums[:, 0]
    has_fluid = w_sum > 0
    safe = torch.where(has_fluid, w_sum, 1.0)
    hydrostatic = rowwise_dot(body_acceleration, sums[:, 2:2 + d])
    p_wall = torch.where(has_fluid, (sums[:, 1] + hydrostatic) / safe, 0.0)
    smoothed = sums[:, 2 + d:] / safe.unsqueeze(1)
    ghost = where_rows(has_fluid, 2.0 * velocity - smoothed, velocity)
    return WallState(pressure=p_wall, ghost_velocity=ghost)


#: Pairs from which ``wall_fluid_pairs`` walks the walls' CSR rows (``docs/performance.md`` §6).
_ROWS_FROM_PAIRS = 100_000


def pair_fluid_flags(pairs: NeighbourPairs, is_fluid: Tensor) -> tuple[Tensor, Tensor]:
    """``([E], [E])`` bool: whether each pair's receiver, and its sender, is a fluid particle.

    Made once per pair list and ``is_fluid`` tensor (unchanged since) and kept with the list's index
    cache: the walls' pressure and the wall contact of a step read the same flags."""
    if torch.compiler.is_compiling():
        return gather_rows(is_fluid, pairs.receiver), gather_rows(is_fluid, pairs.sender)
    cached = pairs.index_cache.fluid_flags
    if cached is not None and cached[0] is is_fluid and cached[1] == is_fluid._version:
        return cached[2], cached[3]
    flags = gather_rows(is_fluid, pairs.receiver), gather_rows(is_fluid, pairs.sender)
    pairs.index_cache.fluid_flags = (is_fluid, is_fluid._version, *flags)
    return flags


def _wall_fluid_mask(pairs: NeighbourPairs, is_fluid: Tensor) -> Tensor:
    """``[E]`` bool: the pair's receiver is a wall particle and its sender a fluid one."""
    # False < True: one comparison for the negation and the conjunction.
    receiver_fluid, sender_fluid = pair_fluid_flags(pairs, is_fluid)
    return receiver_fluid < sender_fluid


def wall_fluid_pairs(pairs: NeighbourPairs, is_fluid: Tensor) -> Tensor:
    """``[P]`` int64 indices, in pair order, of the pairs with a wall receiver and a fluid sender.

    With the receivers' CSR rows (``torchsph.neighbours.csr.receiver_row_pointer``) and at least 1e5
    pairs, only the walls' rows are read, O(wall pairs) instead of two gathers and a mask over all E
    pairs; the same indices either way.
    """
    # The row walk is about 18 small ops against 3 over all pairs: it pays only on large systems
    # (docs/performance.md §6, wall rows).
    rows = receiver_row_pointer(pairs) if pairs.num_pairs >= _ROWS_FROM_PAIRS else None
    if rows is None:
        return true_indices(_wall_fluid_mask(pairs, is_fluid))
    walls = true_indices(~is_fluid)
    start = rows.index_select(0, walls).long()
    count = rows.index_select(0, walls + 1).long() - start
    total = int(count.sum())
    # Each wall's row start, minus the pairs listed before it, repeated over its row: + arange.
    first = start - (torch.cumsum(count, 0) - count)
    idx = torch.repeat_interleave(first, count, output_size=total) + torch.arange(total, device=first.device)
    sender_fluid = pair_fluid_flags(pairs, is_fluid)[1]  # the flags the wall contact reads too
    return gather_rows(idx, true_indices(gather_rows(sender_fluid, idx)))


def ramped_wall_velocity(velocity: Tensor, is_fluid: Tensor, time: float | Tensor, ramp_time: float,
                         batch: Tensor | None = None) -> Tensor:
    """``velocity`` ``[N, d]`` [m/s] with the wall rows' prescribed velocity scaled by
    ``sin^2(pi t / (2 T))`` before ``t = ramp_time`` T [s] (in full after); fluid rows unchanged.

    A lid started impulsively is a velocity jump against the side walls at rest, which the pressure
    answers in the first steps with a spike in the two top corners. The steady flow (what Ghia, Ghia
    & Shin 1982 tabulate, doi:10.1016/0021-9991(82)90058-4) does not depend on how the lid started;
    the smooth start has zero slope at both ends, so neither its start nor its end is a jump in the
    lid's acceleration.

    ``time`` is a float, a 0-d tensor, or ``[B]`` per scene with ``batch`` ``[N]`` (a batched state).
    """
    if isinstance(time, Tensor) and time.dim() == 1 and batch is not None:
        time = time.to(velocity.dtype).index_select(0, batch).unsqueeze(1)
    phase = torch.clamp(torch.as_tensor(time, dtype=velocity.dtype, device=velocity.device) / ramp_time, 0.0, 1.0)
    factor = torch.sin(0.5 * torch.pi * phase) ** 2
    return where_rows(is_fluid, velocity, velocity * factor)
