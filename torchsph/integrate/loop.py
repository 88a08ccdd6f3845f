"""The run loop: a short loop over the policies of ``torchsph.integrate.policies`` (neighbour-list
reuse, time steps, frames, checkpoints, blow-ups and spills).

The loop does no I/O: it hands out frames (``torchsph.trajectory.Frame``) and, through
``on_checkpoint``, ``LoopCheckpoint``s; writers and checkpoint files belong to the caller.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Iterator

import torch
from tqdm.auto import tqdm

from torchsph.checks import require
from torchsph.eisph.step import EISPHStep
from torchsph.integrate.compile import CompiledStep, compile_step
from torchsph.integrate.integrators import Integrator, integrator_from_name
from torchsph.integrate.policies import (SPEED_LIMIT_FACTOR, CheckpointPolicy, FluidGuard, FrameSchedule,
                                         NeighbourRebuild, TimeStepRule)
from torchsph.particles.state import ParticleState
from torchsph.integrate.setup import build_step
from torchsph.scene.scene import Scene
from torchsph.trajectory import Frame, LoopCheckpoint, RunStats, SimulationError, frame_of

__all__ = ["SimulationError", "RunStats", "LoopCheckpoint", "SPEED_LIMIT_FACTOR", "simulate"]


def simulate(
    scene: Scene,
    *,
    step: torch.nn.Module | None = None,
    t_end: float | None = None,
    frame_interval: float | None = None,
    integrator: Integrator | str | None = None,
    dt: float | None = None,
    max_steps: int | None = None,
    progress: bool = True,
    stats: RunStats | None = None,
    state: ParticleState | None = None,
    resume_from: LoopCheckpoint | None = None,
    on_checkpoint: Callable[[LoopCheckpoint], None] | None = None,
    compile: bool = False,
) -> Iterator[Frame]:
    """Run ``scene`` and yield frames (rows in ``particle_id`` order), the first at t = 0.

    The neighbour list is built with a skin and reused until some particle moved more than half
    of it; particles are kept in cell order for memory locality (frames are written in id order).
    Runs without autograd. Raises ``SimulationError`` naming the step and cause on a blow-up
    (non-finite values, speeds beyond ``SPEED_LIMIT_FACTOR`` x the reference speed, fluid leaving
    the scene's closed bounds). Fluid that leaves the bounds above ``scene.spill_height`` (over the
    walls of an open tank) is taken out of the run instead: the steps no longer see it, the frames
    keep its row at rest where it left, and ``stats.spilled`` counts it.

    Args:
        scene: a built ``Scene``.
        step: the EISPH step to integrate (an ``EISPHStep``); default the scene's.
        t_end: end time [s]; default ``scene.t_end``.
        frame_interval: simulated time between frames [s]; default t_end / 100. A frame is the state
            at the first step at or after each multiple of it (``Frame.time`` is that step's time);
            the steps never depend on it (only the last one is shortened, to land on ``t_end``).
        integrator: an ``Integrator``, a name, or ``None`` for the scene's setting.
        dt: fixed time step [s]; default adaptive (``scene.solver.dt`` if set).
        max_steps: stop after this many steps in all (a resumed run counts the steps before it).
        progress: show a tqdm bar over simulated time.
        stats: a ``RunStats`` to fill in.
        state: start from this state instead of ``scene.state``.
        resume_from: continue from a ``LoopCheckpoint`` an earlier ``simulate`` of the same scene handed
            out; the frames up to it are not yielded again. Excludes ``state``; ``t_end`` and
            ``frame_interval`` must be the checkpoint's.
        on_checkpoint: called with a ``LoopCheckpoint`` after each frame, once the consumer has taken
            it (the generator only resumes then), e.g. to save it for a resume.
        compile: run the integrator under ``torch.compile`` (``torchsph.integrate.compile.compile_step``: one
            graph, no recompiles across steps or list rebuilds; equal to eager within rounding).

    Raises:
        ValueError: ``t_end`` not finite or not after the start time, ``frame_interval`` not finite and
            > 0, ``state`` together with ``resume_from``, or a checkpoint that does not fit the scene or
            the requested times.
    """
    t_end = scene.t_end if t_end is None else float(t_end)
    frame_interval = t_end / 100.0 if frame_interval is None else float(frame_interval)
    if resume_from is not None:
        if state is not None:
            raise ValueError("simulate: pass either state or resume_from, not both")
        _check_resumable(resume_from, scene, t_end, frame_interval)
    elif state is not None and not t_end > state.time:
        raise ValueError(f"t_end = {t_end!r} must be after the start time {state.time!r}")
    # An infinite end or interval would never close the frame schedule: rejected with the others.
    require(math.isfinite(t_end), "t_end", "a finite number [s]", t_end)
    require(math.isfinite(frame_interval) and frame_interval > 0, "frame_interval", "a finite number > 0 [s]",
            frame_interval)
    step = build_step(scene) if step is None else step  # built once per run
    if integrator is None:
        integrator = scene.solver.integrator
    if isinstance(integrator, str):
        integrator = integrator_from_name(integrator, step)
    if compile and not isinstance(integrator, CompiledStep):
        integrator = compile_step(integrator)
    stats = stats if stats is not None else RunStats()
    kernel = step.kernel
    time_step = TimeStepRule(smoothing_length=kernel.smoothing_length, reference_speed=scene.reference_speed,
                             viscosity=step.config.viscosity, max_body_acceleration=scene.max_body_acceleration,
                             cfl=scene.solver.cfl, fixed_dt=dt if dt is not None else scene.solver.dt,
                             particle_spacing=scene.particle_spacing, support_radius=kernel.support_radius,
                             domain=scene.domain)
    neighbours = NeighbourRebuild(support=kernel.support_radius, skin=scene.solver.skin_ratio * kernel.support_radius,
                                  domain=scene.domain, stage_reach=_stage_reach(integrator),
                                  skip_wall_pairs=not _reads_wall_pairs(integrator))
    guard = FluidGuard(bounds=scene.bounds, spill_height=scene.spill_height,
                       particle_spacing=scene.particle_spacing, reference_speed=scene.reference_speed)
    if resume_from is None:
        state = scene.state if state is None else state
        stats.num_particles = state.num_particles
        step_index = 0
        frames = FrameSchedule(t_end, frame_interval, next_time=state.time)  # a restart's first frame: its start
        checkpoints = CheckpointPolicy(on_checkpoint, earlier_wall_time=0.0)
    else:
        state, step_index, frames = _restore(resume_from, scene, stats, neighbours, guard)
        checkpoints = CheckpointPolicy(on_checkpoint, earlier_wall_time=resume_from.stats.wall_time)
    bar = tqdm(total=t_end, initial=state.time, unit="s", disable=not progress, leave=False, desc=scene.name,
               bar_format="{l_bar}{bar}| {n:.3g}/{total:.3g} s [{elapsed}<{remaining}]")
    try:
        with torch.no_grad():
            # On a resume this recomputes, bitwise, the speed the interrupted run had here.
            state, max_speed, taken_out = guard(state, step_index, stats)
            if taken_out:
                neighbours.invalidate()
            while True:
                done = state.time >= t_end * (1 - 1e-12) or (max_steps is not None and step_index >= max_steps)
                if frames.due(state.time, step_index, done):
                    stats.frames += 1
                    yield frame_of(state, guard.spilled, step_index)
                    frames.taken(state.time, step_index)
                    checkpoints.after_frame(state, step_index, frames, neighbours, stats, guard.spilled)
                if done:
                    break
                step_dt, limiting = time_step(max_speed, time=state.time, next_frame=frames.next_time, t_end=t_end,
                                               first=step_index == 0, step=step_index, state=state)
                if limiting is not None:
                    stats.limiting[limiting] = stats.limiting.get(limiting, 0) + 1
                try:
                    state, pairs, rebuilt = neighbours.pairs(state, step_dt, max_speed)
                except ValueError as exc:  # particles the search cannot place: moved there by the run itself
                    raise SimulationError(step_index, state.time, str(exc)) from exc
                stats.rebuilds += rebuilt
                state = integrator(state, pairs, step_dt).state
                step_index += 1
                stats.steps = step_index
                stats.min_dt = min(stats.min_dt, step_dt)
                stats.max_dt = max(stats.max_dt, step_dt)
                state, max_speed, taken_out = guard(state, step_index, stats)
                if taken_out:
                    neighbours.invalidate()
                bar.update(step_dt)
    finally:
        bar.close()
        stats.wall_time = checkpoints.wall_time()


def _restore(checkpoint: LoopCheckpoint, scene: Scene, stats: RunStats, neighbours: NeighbourRebuild,
             guard: FluidGuard) -> tuple[ParticleState, int, FrameSchedule]:
    """Set the policies and ``stats`` to where ``checkpoint`` left the run; its state, step and frames."""
    device = scene.state.position.device
    guard.spilled = None if checkpoint.spilled is None else checkpoint.spilled.to(device=device)
    for f in dataclasses.fields(RunStats):
        setattr(stats, f.name, getattr(checkpoint.stats, f.name))
    stats.limiting = dict(checkpoint.stats.limiting)
    if checkpoint.verlet_reference_position is not None:
        neighbours.restore(checkpoint.verlet_reference_position.to(device), checkpoint.state.is_fluid.to(device))
    # The checkpoint was taken right after this step's frame.
    frames = FrameSchedule(checkpoint.t_end, checkpoint.frame_interval, next_time=checkpoint.next_frame_time,
                           last_step=checkpoint.step)
    return checkpoint.state.to(device=device), checkpoint.step, frames


def _stage_reach(integrator: torch.nn.Module) -> float:
    """``Integrator.stage_reach`` of ``integrator`` (or of the one a ``CompiledStep`` wraps); 1 when
    it does not say (a whole step: safe for any explicit scheme)."""
    inner = integrator.module if isinstance(integrator, CompiledStep) else integrator
    return float(getattr(inner, "stage_reach", 1.0))


def _reads_wall_pairs(integrator: torch.nn.Module) -> bool:
    """Whether the step ``integrator`` (or the one a ``CompiledStep`` wraps) evaluates may read a pair
    between two wall particles (``EISPHStep.reads_wall_pairs``); true when it does not say."""
    inner = integrator.module if isinstance(integrator, CompiledStep) else integrator
    step = inner if isinstance(inner, EISPHStep) else getattr(inner, "step", None)
    return not isinstance(step, EISPHStep) or step.reads_wall_pairs


def _check_resumable(checkpoint: LoopCheckpoint, scene: Scene, t_end: float, frame_interval: float) -> None:
    """Raise ``ValueError`` naming the field where ``checkpoint`` cannot continue a run of ``scene``."""
    s, ref = checkpoint.state, scene.state
    every = s if checkpoint.spilled is None else s.joined(checkpoint.spilled)
    if (every.num_particles, s.dim, s.position.dtype) != (ref.num_particles, ref.dim, ref.position.dtype):
        raise ValueError(f"resume_from.state and .spilled have {every.num_particles} particles in {s.dim}D "
                         f"({s.position.dtype}), the scene {ref.num_particles} in {ref.dim}D ({ref.position.dtype})")
    if not torch.equal(torch.sort(every.particle_id.cpu()).values, torch.sort(ref.particle_id.cpu()).values):
        raise ValueError("resume_from.state and .spilled: their particle_id must be a permutation of the scene's "
                         "particle ids")
    ref_pos = checkpoint.verlet_reference_position
    if ref_pos is not None and tuple(ref_pos.shape) != tuple(s.position.shape):
        raise ValueError(f"resume_from.verlet_reference_position must have shape {list(s.position.shape)}, "
                         f"got {list(ref_pos.shape)}")
    # Exact comparisons: the same float arithmetic gives the same value, and any other value would
    # move the frame times (and so the steps) away from the interrupted run's.
    for name, value in (("t_end", t_end), ("frame_interval", frame_interval)):
        if getattr(checkpoint, name) != value:
            raise ValueError(f"{name} = {value!r} s, but the run being resumed used {name} = "
                             f"{getattr(checkpoint, name)!r} s; resume with the same value")
