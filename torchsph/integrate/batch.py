"""Batches of independent scenes: particles concatenated with a scene index, PyG style.

One EISPH step then advances every scene at once. Pair sums never mix scenes (``find_pairs(...,
batch=state.batch)`` joins no two scenes), and the only scene-wide reduction of the step, the pinned
mean pressure of a closed or periodic box, is taken per scene. The scenes share the step module
(scheme, kernel, body force), the domain and the time step.

    states = [torchsph.build_scene(cfg).state for cfg in configs]
    batch = concatenate_states(states)
    pairs = find_pairs(batch.position, cutoff=support, domain=domain, batch=batch.batch)
    batch = integrator(batch, pairs, dt).state
    scenes = split_states(batch)          # back to one state per scene, rows in particle_id order
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch

from torchsph.neighbours import Domain, find_pairs
from torchsph.particles.state import ParticleState

__all__ = ["concatenate_states", "split_states", "run_batched"]


def concatenate_states(states: Sequence[ParticleState]) -> ParticleState:
    """One state holding ``states`` as scenes ``0 .. B-1`` (``batch`` set, ``particle_id`` offset).

    Raises:
        ValueError: no states, states already batched, or differing dimension, dtype, device or time.
    """
    if not states:
        raise ValueError("concatenate_states needs at least one state")
    first = states[0]
    for k, s in enumerate(states):
        if s.batch is not None:
            raise ValueError(f"states[{k}] is already a batch; split it first")
        if (s.dim, s.position.dtype, s.position.device) != (first.dim, first.position.dtype, first.position.device):
            raise ValueError(f"states[{k}] has d = {s.dim}, {s.position.dtype} on {s.position.device}; "
                             f"states[0] has d = {first.dim}, {first.position.dtype} on {first.position.device}")
        if s.time != first.time:
            raise ValueError(f"states[{k}].time = {s.time} differs from states[0].time = {first.time}")
    offsets, total = [], 0
    for s in states:
        offsets.append(total)
        total += s.num_particles

    def cat(name: str) -> torch.Tensor:
        return torch.cat([getattr(s, name) for s in states])

    ids = torch.cat([s.particle_id + off for s, off in zip(states, offsets)])
    batch = torch.cat([torch.full((s.num_particles,), k, dtype=torch.int64, device=first.position.device)
                       for k, s in enumerate(states)])
    return ParticleState(position=cat("position"), velocity=cat("velocity"), mass=cat("mass"),
                         density=cat("density"), pressure=cat("pressure"), kind=cat("kind"), particle_id=ids,
                         time=first.time, batch=batch)


def split_states(state: ParticleState) -> list[ParticleState]:
    """The scenes of a batched ``state``, each with its own ``particle_id`` from 0, rows in id order."""
    if state.batch is None:
        raise ValueError("split_states needs a batched state (state.batch is None)")
    ordered = state.in_id_order()
    scenes = []
    for k in range(int(ordered.batch.max()) + 1):
        rows = (ordered.batch == k).nonzero().squeeze(1)
        fields = {name: getattr(ordered, name).index_select(0, rows)
                  for name in ("position", "velocity", "mass", "density", "pressure", "kind", "particle_id")}
        fields["particle_id"] = fields["particle_id"] - fields["particle_id"].min()
        scenes.append(ParticleState(**fields, time=ordered.time))
    return scenes


def run_batched(
    step: Callable,
    states: Sequence[ParticleState],
    *,
    num_steps: int,
    dt: float,
    cutoff: float,
    domain: Domain | None = None,
) -> list[ParticleState]:
    """Advance independent scenes ``num_steps`` steps of ``dt`` [s] together; one state per scene back.

    ``step`` is an integrator or ``EISPHStep`` (``step(state, pairs, dt).state``); pairs are searched
    every step within ``cutoff`` [m] (the kernel support). Equal to running each scene alone with
    the same ``dt`` (to round-off: the per-scene mean pressure sums in another order).
    """
    state = concatenate_states(states)
    with torch.no_grad():
        for _ in range(num_steps):
            pairs = find_pairs(state.position, cutoff=cutoff, domain=domain, batch=state.batch)
            state = step(state, pairs, dt).state
    return split_states(state)
