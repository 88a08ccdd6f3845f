"""No-penetration contact of fluid particles with particle walls.

The pressure of a particle wall (Adami et al. 2012) stops fluid only through the compression it
sees: the density is reset every step, so nothing in the scheme remembers how far a particle has
already gone into the wall, and kernel gradients vanish as a fluid particle reaches a wall
particle. A fast front that hits a wall (or a particle that creeps along one under pressure noise)
at a large time step then passes between the wall particles. The contact below is the particle-wall
counterpart of the map boundaries' projection (``MapBoundaryStage.project``): after the position
update, a fluid particle closer than the contact distance ``r_c`` to a wall particle is moved back
out to ``r_c`` and its velocity into the wall (relative to the wall's) is dropped, a perfectly
inelastic contact like the position-based contacts of Müller et al. (2007). At rest fluid sits one
spacing from the first wall layer, so ``r_c`` below that leaves a resting or gently moving fluid
untouched (and its steps bitwise the same).

With ``r_c > dx / sqrt(2)`` (wall spacing dx) a particle cannot pass between two wall particles of a
layer: midway between them it is ``dx / 2`` from the layer's line and ``sqrt(s^2 + dx^2 / 4)`` from each,
so it is held at least ``sqrt(r_c^2 - dx^2 / 4)`` from the line, on the fluid side of the wall face.

References:
    Müller, Heidelberger, Hennix & Ratcliff (2007), Position based dynamics, J. Vis. Commun. Image
    Represent. 18:109, doi:10.1016/j.jvcir.2007.01.005 (projection of contact constraints, Jacobi
    summed pushes); Monaghan & Kajtar (2009), SPH particle boundary forces for arbitrary boundaries,
    Comput. Phys. Commun. 180:1811, doi:10.1016/j.cpc.2009.05.008 (wall particles as contact sites).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchsph.backend import gather_rows, true_indices, where_rows
from torchsph.eisph.particle_walls import pair_fluid_flags
from torchsph.neighbours.pairs import NeighbourPairs
from torchsph.particles.state import ParticleState

__all__ = ["WALL_CONTACT_ITERATIONS", "NORMAL_RADIUS", "COMPILED_MOVES", "MAX_MOVES", "wall_contact"]

#: Jacobi passes of the projection: a particle held by several wall particles gets the sum of their
#: pushes, close to the needed move between two particles of a flat layer, more in a corner (it only ends
#: further out), so a few passes settle it
WALL_CONTACT_ITERATIONS = 4

#: the wall normal at a contact is taken over the wall particles within this many r_c
NORMAL_RADIUS = 3.0

#: moves of a step's displacement under torch.compile (eager counts them from the longest path)
COMPILED_MOVES = 3

#: the most moves of a step's displacement in eager (then each longer than r_c / 2)
MAX_MOVES = 128


def wall_contact(state: ParticleState, pairs: NeighbourPairs, distance: float, *,
                 previous_position: Tensor | None = None, iterations: int = WALL_CONTACT_ITERATIONS) -> ParticleState:
    """``state`` (after a position update) with fluid particles moved out to ``distance`` [m] from every
    wall particle and their velocity into the walls dropped; ``state`` itself when none came that close.

    With ``previous_position`` (the start of the step) the step's displacement is replayed in moves of
    at most ``distance / 2``, each projected, so a particle that travels further than a wall layer's
    gap in one step (ballistic spray at its own time step) meets the first layer instead of landing
    behind it, where the projection would push it further in.

    Args:
        state: the state after the step's position update (walls at their fixed positions).
        pairs: the step's neighbour pairs: any list holding every fluid-wall pair within ``distance``
            of a particle's path (the step's list, within the support of the start, does for a travel
            up to support - r_c); their geometry is evaluated here. The wall normal sums the wall
            particles of the list within ``NORMAL_RADIUS distance`` of the end (one missing tilts it).
        distance: the contact distance r_c [m], > 0.
        previous_position: ``[N, d]`` positions at the start of the step [m], or ``None``.
        iterations: Jacobi passes of the projection after each move.
    """
    fluid = state.is_fluid
    if not torch.compiler.is_compiling() and state.all_fluid:
        return state  # no wall particles (periodic boxes, map walls)
    x_end = state.position
    if previous_position is None:
        travel = torch.zeros_like(x_end)
    else:
        # Only the fluid rows of the travel are read (the receivers of the fluid-wall pairs; a wall row
        # is never pushed, so never touched), so the walls' rows need no zeroing.
        travel = _offset(pairs, x_end, previous_position)
    travel_length = torch.linalg.vector_norm(travel, dim=-1)
    receiver, sender = pairs.receiver, pairs.sender
    receiver_fluid, sender_fluid = pair_fluid_flags(pairs, fluid)
    fluid_wall = receiver_fluid > sender_fluid  # fluid receiver, wall sender
    if not torch.compiler.is_compiling():
        # Only the fluid-wall pairs that the path can bring within reach (a small subset of the list).
        idx = true_indices(fluid_wall)
        receiver, sender = gather_rows(receiver, idx), gather_rows(sender, idx)
        wall_receiver, wall_sender, wall_use = receiver, sender, None
        reach = distance + gather_rows(travel_length, receiver)
        near = torch.linalg.vector_norm(_displacement(pairs, x_end, receiver, sender), dim=-1) < reach
        if not bool(near.any()):
            return state
        idx = true_indices(near)
        receiver, sender = gather_rows(receiver, idx), gather_rows(sender, idx)
        # A path longer than the list's reach cannot be followed on it (the run's guard reports such a
        # step); the moves are capped so that a tiny r_c or a runaway travel cannot stall the step.
        longest = float(gather_rows(travel_length, receiver).max())
        longest = min(longest, pairs.cutoff) if math.isfinite(longest) else pairs.cutoff
        moves = min(max(1, math.ceil(longest / (0.5 * distance))), MAX_MOVES)
        use = None
        # The projection runs on the rows of the particles in reach alone (``rows``, the receivers
        # renumbered into them; the other particles keep their state): each row gets the same pushes
        # in the same order, so the same values.
        rows, receiver = torch.unique(receiver, sorted=True, return_inverse=True)
        in_reach = torch.zeros_like(fluid).index_fill_(0, rows, True)
        kept = true_indices(gather_rows(in_reach, wall_receiver))
        wall_receiver = torch.searchsorted(rows, gather_rows(wall_receiver, kept))
        wall_sender = gather_rows(wall_sender, kept)
        end, travel, velocity = gather_rows(x_end, rows), gather_rows(travel, rows), gather_rows(state.velocity, rows)
    else:  # a fixed count (no data-dependent loop in a graph): travel up to COMPILED_MOVES r_c / 2
        moves, use = COMPILED_MOVES, fluid_wall
        wall_receiver, wall_sender, wall_use = receiver, sender, fluid_wall
        rows, end, velocity = None, x_end, state.velocity
    n, d = end.shape
    wall_position = gather_rows(x_end, sender)
    x = end - travel
    pushed = torch.zeros_like(end)
    weight = None
    for move in range(moves):
        x = x + travel / moves
        for _ in range(iterations):
            r = _offset(pairs, gather_rows(x, receiver), wall_position)
            dist = torch.linalg.vector_norm(r, dim=-1)
            deficit = (distance - dist).clamp_min(0.0)
            if use is not None:
                deficit = torch.where(use, deficit, torch.zeros_like(deficit))
            touching = deficit > 0
            if use is None and weight is not None and not bool(touching.any()):
                break  # nothing within r_c: the move's remaining passes would add zeros
            weight = touching if weight is None else weight | touching  # has the pair touched in any pass
            # A particle exactly on a wall particle has no direction to be pushed along (that pair adds nothing).
            safe = torch.where(dist > 0, dist, 1.0)
            push = x.new_zeros((n, d)).index_add(0, receiver, (deficit / safe).unsqueeze(1) * r)
            x = x + push
            pushed = pushed + push
    # The velocity into the wall, relative to the touching wall particles' mean velocity, is dropped
    # along the wall's normal: the kernel-weighted mean direction from the wall particles within
    # NORMAL_RADIUS r_c (exact for a flat wall wherever the particle meets it; the direction of a
    # single wall particle's push is not, and would turn part of the impact into sliding). Where that
    # sum vanishes, the push's direction.
    push_length = torch.linalg.vector_norm(pushed, dim=-1)
    touched = push_length > 0
    if use is None and not bool(touched.any()):
        return state  # within reach, never closer than r_c
    r = _offset(pairs, gather_rows(x, wall_receiver), gather_rows(x_end, wall_sender))
    q = (torch.linalg.vector_norm(r, dim=-1) / (NORMAL_RADIUS * distance)).clamp_max(1.0)
    w = (1.0 - q) ** 4 * (1.0 + 4.0 * q)  # Wendland C2 profile
    if wall_use is not None:
        w = torch.where(wall_use, w, torch.zeros_like(w))
    outward = x.new_zeros((n, d)).index_add(0, wall_receiver, w.unsqueeze(1) * r)
    outward_length = torch.linalg.vector_norm(outward, dim=-1)
    direction = torch.where((outward_length > 0).unsqueeze(1), outward, pushed)
    length = torch.linalg.vector_norm(direction, dim=-1)
    normal = direction / torch.where(length > 0, length, 1.0).unsqueeze(1)
    weight = weight.to(x.dtype)
    wall_velocity = x.new_zeros((n, d)).index_add(0, receiver, weight.unsqueeze(1) * gather_rows(state.velocity, sender))
    contacts = x.new_zeros(n).index_add(0, receiver, weight)
    wall_velocity = wall_velocity / contacts.clamp_min(1.0).unsqueeze(1)
    into = ((velocity - wall_velocity) * normal).sum(-1).clamp_max(0.0)
    velocity = where_rows(touched, velocity - into.unsqueeze(1) * normal, velocity)
    # Untouched particles keep their positions bitwise (the replayed path only rounds back to them).
    position = where_rows(touched, x, end)
    if rows is not None:
        velocity = state.velocity.index_copy(0, rows, velocity)
        position = x_end.index_copy(0, rows, position)
    if pairs.domain is not None:
        position = pairs.domain.wrap(position)
    return state.replace(position=position, velocity=velocity)


def _offset(pairs: NeighbourPairs, x_i: Tensor, x_j: Tensor) -> Tensor:
    return x_i - x_j if pairs.domain is None else pairs.domain.displacement(x_i, x_j)


def _displacement(pairs: NeighbourPairs, position: Tensor, receiver: Tensor, sender: Tensor) -> Tensor:
    return _offset(pairs, gather_rows(position, receiver), gather_rows(position, sender))
