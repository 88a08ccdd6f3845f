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
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import torch

from torchsph.backend import PairIndexCache, row_pointer_dtype
from torchsph.checks import require
from torchsph.integrate.integrators import integrator_from_name
from torchsph.integrate.loop import _check_resumable, _restore, _stage_reach
from torchsph.integrate.policies import (CheckpointPolicy, FluidGuard, FrameSchedule, NeighbourRebuild, PairSearch,
                                         TimeStepRule)
from torchsph.integrate.setup import build_step, step_config
from torchsph.neighbours import Domain
from torchsph.neighbours.csr import receiver_row_pointer
from torchsph.neighbours.pairs import NeighbourPairs
from torchsph.particles.state import ParticleState
from torchsph.scene.scene import Scene
from torchsph.trajectory import Frame, LoopCheckpoint, RunStats, SimulationError, frame_of

__all__ = ["concatenate_states", "split_states", "run_batched", "simulate_batched", "SceneFrame", "SceneFailure",
           "joined_pairs"]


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


# ---------------------------------------------------------------------------------------------- runs


@dataclass(frozen=True)
class SceneFrame:
    """A frame of scene ``scene`` (its index in the batch's input) of :func:`simulate_batched`."""

    scene: int
    frame: Frame


@dataclass(frozen=True)
class SceneFailure:
    """Scene ``scene`` blew up (``error``) and has left the batch; the others go on unchanged."""

    scene: int
    error: SimulationError


class _SceneRun:
    """One scene's loop policies, as ``simulate`` holds them for a run of its own."""

    def __init__(self, index: int, scene: Scene, step, t_end: float, frame_interval: float, dt: float | None,
                 stage_reach: float, stats: RunStats, state: ParticleState | None,
                 checkpoint: LoopCheckpoint | None, on_checkpoint) -> None:
        self.index = index
        self.stats = stats
        kernel = step.kernel
        self.time_step = TimeStepRule(smoothing_length=kernel.smoothing_length, reference_speed=scene.reference_speed,
                                      viscosity=step.config.viscosity,
                                      max_body_acceleration=scene.max_body_acceleration, cfl=scene.solver.cfl,
                                      fixed_dt=dt if dt is not None else scene.solver.dt)
        self.neighbours = NeighbourRebuild(support=kernel.support_radius,
                                           skin=scene.solver.skin_ratio * kernel.support_radius,
                                           domain=scene.domain, stage_reach=stage_reach)
        self.guard = FluidGuard(bounds=scene.bounds, spill_height=scene.spill_height,
                                particle_spacing=scene.particle_spacing, reference_speed=scene.reference_speed)
        callback = None if on_checkpoint is None else (lambda c, k=index: on_checkpoint(k, c))
        if checkpoint is None:
            self.state = scene.state if state is None else state
            stats.num_particles = self.state.num_particles
            self.step = 0
            self.frames = FrameSchedule(t_end, frame_interval, next_time=float(self.state.time))
            self.checkpoints = CheckpointPolicy(callback, earlier_wall_time=0.0)
        else:
            _check_resumable(checkpoint, scene, t_end, frame_interval)
            self.state, self.step, self.frames = _restore(checkpoint, scene, stats, self.neighbours, self.guard)
            self.checkpoints = CheckpointPolicy(callback, earlier_wall_time=checkpoint.stats.wall_time)
        self.max_speed = 0.0

    def checked(self) -> None:
        """The guard after a step (or at the start): spills taken out, the speed for the next step."""
        self.state, self.max_speed, taken_out = self.guard(self.state, self.step, self.stats)
        if taken_out:
            self.neighbours.invalidate()


def simulate_batched(
    scenes: Sequence[Scene],
    *,
    t_end: float,
    frame_interval: float,
    dt: float | None = None,
    states: Sequence[ParticleState | None] | None = None,
    resume_from: Sequence[LoopCheckpoint | None] | None = None,
    on_checkpoint: Callable[[int, LoopCheckpoint], None] | None = None,
    stats: Sequence[RunStats] | None = None,
    integrator: str | None = None,
) -> Iterator[SceneFrame | SceneFailure]:
    """Run independent ``scenes`` as one batched state; yield each scene's frames and blow-ups.

    Every scene keeps the loop policies ``simulate`` gives a run of its own: its own neighbour list
    (built, reused and cell-ordered by its own motion alone), blow-up guard, frame schedule and
    checkpoints. Only the step runs on the batch: the scenes' rows and their pair lists joined, so
    each particle's pair sums see the same pairs in the same order as in its scene alone, and the
    pinned mean pressure is taken per scene. A scene's arrays therefore do not depend on which
    scenes share its batch, nor on how many (bitwise on one CPU thread: the sums over a receiver
    run in pair order on its row alone). A scene that blows up is reported (:class:`SceneFailure`)
    and leaves the batch; the others go on as if it had never been there.

    The scenes share the step module (``build_step`` of the first: scheme, kernel, body force, map
    walls) and must step together: the same start time and fixed ``dt`` [s] (or the same adaptive
    step, which only equal scenes give). Frames are yielded scene by scene after each step that is
    a frame for them (:class:`SceneFrame`); ``on_checkpoint(scene, checkpoint)`` gets each scene's
    ``LoopCheckpoint`` once its frame has been consumed (``simulate``'s contract, so
    ``resume_from`` continues a scene bitwise, in any batch of scenes at the same step).

    Args:
        scenes: built scenes of one recipe (equal step configuration and domain).
        t_end, frame_interval: as ``simulate`` [s]. dt: fixed step [s], default the scenes' ``solver.dt``.
        states: start states instead of the scenes' (``None`` entries: the scene's own).
        resume_from: one ``LoopCheckpoint`` or ``None`` per scene; excludes the state of that scene.
        stats: one ``RunStats`` per scene to fill in.
        integrator: an integrator name, default the first scene's ``solver.integrator``.

    Raises:
        ValueError: no scenes, scenes with different steps or domains, states or checkpoints not one
            per scene, or scenes whose times or steps differ.
    """
    if not scenes:
        raise ValueError("simulate_batched needs at least one scene")
    count = len(scenes)
    states = list(states) if states is not None else [None] * count
    resume_from = list(resume_from) if resume_from is not None else [None] * count
    stats = list(stats) if stats is not None else [RunStats() for _ in scenes]
    for name, values in (("states", states), ("resume_from", resume_from), ("stats", stats)):
        if len(values) != count:
            raise ValueError(f"{name} must have one entry per scene ({count}), got {len(values)}")
    step = build_step(scenes[0])
    for k, scene in enumerate(scenes[1:], 1):
        if step_config(scene.physics, scene.solver, scene.particle_spacing) != step.config or scene.domain != scenes[0].domain \
                or scene.map_walls != scenes[0].map_walls or not _same_force(scene.body_force, scenes[0].body_force):
            raise ValueError(f"scenes[{k}] needs another step (physics, solver, walls, body force or domain) "
                             "than scenes[0]; a batch runs one step module")
    stepper = integrator_from_name(integrator or scenes[0].solver.integrator, step)
    reach = _stage_reach(stepper)
    t_end, frame_interval = float(t_end), float(frame_interval)
    require(math.isfinite(t_end), "t_end", "a finite number [s]", t_end)
    require(math.isfinite(frame_interval) and frame_interval > 0, "frame_interval", "a finite number > 0 [s]",
            frame_interval)
    runs = [_SceneRun(k, scene, step, t_end, frame_interval, dt, reach, stats[k], states[k], resume_from[k],
                      on_checkpoint) for k, scene in enumerate(scenes)]
    starts = {(float(run.state.time), run.step) for run in runs}
    if len(starts) > 1:
        raise ValueError(f"the scenes of a batch must start at the same time and step; got {sorted(starts)}")
    alive: list[_SceneRun] = []
    with torch.no_grad():
        for run in runs:
            try:
                run.checked()
                alive.append(run)
            except SimulationError as exc:
                yield SceneFailure(run.index, exc)
        while alive:
            lead = alive[0]
            time, index = float(lead.state.time), lead.step
            done = time >= t_end * (1 - 1e-12)
            if lead.frames.due(time, index, done):
                for run in alive:
                    run.stats.frames += 1
                    yield SceneFrame(run.index, frame_of(run.state, run.guard.spilled, run.step))
                    run.frames.taken(time, index)
                    kept = run.state if on_checkpoint is None else _own_rows(run.state)
                    run.checkpoints.after_frame(kept, run.step, run.frames, run.neighbours, run.stats,
                                                run.guard.spilled)
            if done:
                break
            steps = []
            for run in alive:
                steps.append(run.time_step(run.max_speed, time=time, next_frame=run.frames.next_time, t_end=t_end,
                                           first=index == 0, step=index))
            step_dt = steps[0][0]
            if any(s[0] != step_dt for s in steps):
                raise ValueError(f"the scenes of a batch took different time steps at step {index} "
                                 f"({sorted({s[0] for s in steps})}); batch only scenes with one fixed dt")
            pairs, failed = [], []
            for run in alive:
                try:
                    run.state, listed, rebuilt = run.neighbours.pairs(run.state, step_dt, run.max_speed)
                except ValueError as exc:
                    failed.append((run, SimulationError(index, time, str(exc))))
                    continue
                run.stats.rebuilds += rebuilt
                pairs.append(listed)
            for run, exc in failed:
                alive.remove(run)
                yield SceneFailure(run.index, exc)
            if not alive:
                break
            batch = concatenate_states([run.state for run in alive])
            advanced = stepper(batch, joined_pairs(pairs, batch.position), step_dt).state
            offset = 0
            for run in list(alive):
                n = run.state.num_particles
                run.state = _scene_rows(advanced, offset, n, run.state.particle_id)
                offset += n
                run.step = index + 1
                run.stats.steps = run.step
                run.stats.min_dt = min(run.stats.min_dt, step_dt)
                run.stats.max_dt = max(run.stats.max_dt, step_dt)
                try:
                    run.checked()
                except SimulationError as exc:
                    alive.remove(run)
                    yield SceneFailure(run.index, exc)
    for run in runs:
        run.stats.wall_time = run.checkpoints.wall_time()


def _same_force(a, b) -> bool:
    """Whether two body forces are the same rule: equal, or of one class with equal attributes (the
    force classes define no equality of their own)."""
    if a is b or a == b:
        return True
    return type(a) is type(b) and hasattr(a, "__dict__") and vars(a) == vars(b)


def _own_rows(state: ParticleState) -> ParticleState:
    """``state`` with tensors of its own (a scene's rows are views into the batch's: a checkpoint
    would otherwise save every scene's rows)."""
    return state.replace(**{name: getattr(state, name).clone() for name in
                            ("position", "velocity", "mass", "density", "pressure", "kind", "particle_id")})


def _scene_rows(state: ParticleState, start: int, length: int, particle_id: torch.Tensor) -> ParticleState:
    """Rows ``start .. start + length`` of a batched ``state`` as a scene of its own (views, no copy)."""
    def rows(t: torch.Tensor) -> torch.Tensor:
        return t.narrow(0, start, length)

    time = state.time if not isinstance(state.time, torch.Tensor) else float(state.time[0])
    return ParticleState(position=rows(state.position), velocity=rows(state.velocity), mass=rows(state.mass),
                         density=rows(state.density), pressure=rows(state.pressure), kind=rows(state.kind),
                         particle_id=particle_id, time=time)


def joined_pairs(pairs: Sequence[NeighbourPairs], position: torch.Tensor) -> NeighbourPairs:
    """The pair lists of consecutive scenes as one list on their concatenated rows ``position``
    ``[sum N_k, d]``: indices offset by the rows before, geometry as evaluated per scene, and the
    receivers' CSR row pointer joined from the scenes' (each scene's rows keep their own pairs, in
    their own order)."""
    receivers, senders, offsets, total = [], [], [], 0
    for p in pairs:
        offsets.append(total)
        total += p.num_particles
    if len(pairs) == 1:
        p = pairs[0]
        return NeighbourPairs(p.receiver, p.sender, p.r_ij, p.dist, total, p.cutoff, p.domain, position,
                              position._version, p.index_cache)
    receivers = torch.cat([p.receiver + off for p, off in zip(pairs, offsets)])
    senders = torch.cat([p.sender + off for p, off in zip(pairs, offsets)])
    cache = PairIndexCache()
    rows = [receiver_row_pointer(p) for p in pairs]
    if all(r is not None for r in rows):
        start, parts = 0, [rows[0][:1].to(torch.int64)]
        for p, r in zip(pairs, rows):
            parts.append(r[1:].to(torch.int64) + start)
            start += p.num_pairs
        cache.row_pointer = torch.cat(parts).to(row_pointer_dtype(start, total))
    return NeighbourPairs(receivers, senders, torch.cat([p.r_ij for p in pairs]), torch.cat([p.dist for p in pairs]),
                          total, max(p.cutoff for p in pairs), pairs[0].domain, position, position._version, cache)
