"""Batches of independent scenes: particles concatenated with a scene index, PyG style.

One EISPH step then advances every scene at once. Pair sums never mix scenes (``find_pairs(...,
batch=state.batch)`` joins no two scenes), and the only scene-wide reduction of the step, the pinned
mean pressure of a closed or periodic box, is taken per scene. The scenes share the step module
(scheme, kernel, body force) and the domain; the time step is shared (a float) or one per scene (a
``[B]`` tensor ``dt``, each particle then advancing by its scene's; ``state.time`` becomes the
``[B]`` tensor of the scenes' times).

    states = [torchsph.build_scene(cfg).state for cfg in configs]
    batch = concatenate_states(states)
    pairs = find_pairs(batch.position, cutoff=support, domain=domain, batch=batch.batch)
    batch = integrator(batch, pairs, dt).state
    scenes = split_states(batch)          # back to one state per scene, rows in particle_id order

    dt = torch.tensor([1e-3, 5e-4, ...])  # or one time step per scene
    batch = integrator(batch, pairs, dt).state
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch

from torchsph.checks import require
from torchsph.integrate.policies import PairSearch
from torchsph.neighbours import Domain
from torchsph.particles.state import ParticleState

__all__ = ["concatenate_states", "split_states", "run_batched"]


def concatenate_states(states: Sequence[ParticleState]) -> ParticleState:
    """One state holding ``states`` as scenes ``0 .. B-1`` (``batch`` set, ``particle_id`` offset).

    The batch's ``time`` is the scenes' common time (a float), or the ``[B]`` float64 tensor of their
    times when they differ.

    Raises:
        ValueError: no states, states already batched, or differing dimension, dtype or device.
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
    offsets, total = [], 0
    for s in states:
        offsets.append(total)
        total += s.num_particles

    def cat(name: str) -> torch.Tensor:
        return torch.cat([getattr(s, name) for s in states])

    ids = torch.cat([s.particle_id + off for s, off in zip(states, offsets)])
    batch = torch.cat([torch.full((s.num_particles,), k, dtype=torch.int64, device=first.position.device)
                       for k, s in enumerate(states)])
    times = [float(s.time) for s in states]
    time = times[0] if all(t == times[0] for t in times) else torch.tensor(times, dtype=torch.float64)
    return ParticleState(position=cat("position"), velocity=cat("velocity"), mass=cat("mass"),
                         density=cat("density"), pressure=cat("pressure"), kind=cat("kind"), particle_id=ids,
                         time=time, batch=batch)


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
        time = float(ordered.time[k]) if isinstance(ordered.time, torch.Tensor) else ordered.time
        scenes.append(ParticleState(**fields, time=time))
    return scenes


def run_batched(
    step: Callable,
    states: Sequence[ParticleState],
    *,
    num_steps: int,
    dt: float | Sequence[float],
    cutoff: float,
    domain: Domain | None = None,
) -> list[ParticleState]:
    """Advance independent scenes ``num_steps`` steps together; one state per scene back.

    ``step`` is an integrator or ``EISPHStep`` (``step(state, pairs, dt).state``); pairs are searched
    every step within ``cutoff`` [m] (the kernel support). ``dt`` [s] is shared, or one per scene.
    Equal to running each scene alone with its ``dt`` (to round-off: the per-scene mean pressure
    sums in another order).

    Raises:
        ValueError: ``dt`` not positive and finite, or not one per scene.
    """
    if isinstance(dt, (int, float)):
        values = [float(dt)]
    else:
        values = [float(v) for v in dt]
        if len(values) != len(states):
            raise ValueError(f"dt must be a float or one time step per scene ({len(states)}), got {len(values)}")
    bad = [v for v in values if not (v > 0 and math.isfinite(v))]
    require(not bad, "dt", "positive and finite", bad[0] if bad else None)
    state = concatenate_states(states)
    if not isinstance(dt, (int, float)):
        dt = torch.tensor(values, dtype=state.position.dtype, device=state.position.device)
    search = PairSearch(cutoff, domain)  # the loop's policy; state.batch keeps the scenes apart
    with torch.no_grad():
        for _ in range(num_steps):
            state = step(state, search(state), dt).state
    return split_states(state)
