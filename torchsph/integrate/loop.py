"""The run loop: neighbour-list reuse, adaptive time steps, frames, blow-up detection, checkpoints."""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time as wall_clock
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import torch
from tqdm.auto import tqdm

from torchsph.compile import CompiledStep, compile_step
from torchsph.integrate.integrators import Integrator, integrator_from_name
from torchsph.integrate.timestep import check_time_step, time_step_limits
from torchsph.io.atomic import building
from torchsph.io.runfile import Frame
from torchsph.neighbours.pairs import cell_order
from torchsph.neighbours.verlet import VerletList, build_verlet_list
from torchsph.particles.state import ParticleState
from torchsph.integrate.setup import build_step
from torchsph.scene.scene import Scene

__all__ = ["SimulationError", "RunStats", "LoopCheckpoint", "simulate"]

logger = logging.getLogger(__name__)

#: a fluid speed this many times the scene's reference speed is a blow-up
SPEED_LIMIT_FACTOR = 20.0


class SimulationError(RuntimeError):
    """The run blew up; the message names the step, the time and the cause."""

    def __init__(self, step: int, time: float, cause: str) -> None:
        super().__init__(f"simulation failed at step {step} (t = {time:.6g} s): {cause}")
        self.step = step
        self.time = time
        self.cause = cause


@dataclass
class RunStats:
    """Counters of a run, filled in while ``simulate`` iterates."""

    steps: int = 0
    rebuilds: int = 0
    frames: int = 0
    wall_time: float = 0.0
    num_particles: int = 0
    min_dt: float = math.inf
    max_dt: float = 0.0
    limiting: dict[str, int] = field(default_factory=dict)
    #: fluid particles taken out of the run over an open tank's walls (``Scene.spill_height``)
    spilled: int = 0

    @property
    def particle_steps_per_second(self) -> float:
        return self.steps * self.num_particles / self.wall_time if self.wall_time > 0 else 0.0


#: version of the on-disk layout written by ``LoopCheckpoint.save``
_CHECKPOINT_FORMAT = 1
_STATE_TENSORS = ("position", "velocity", "mass", "density", "pressure", "kind", "particle_id")


@dataclass(frozen=True)
class LoopCheckpoint:
    """What ``simulate`` needs to continue a run bitwise as if it had not stopped.

    ``simulate`` hands one out right after each frame has been consumed (written); passing it back
    as ``resume_from`` continues from there. The particles stay in the loop's cell order and the
    neighbour list is rebuilt from exactly the positions it was built at, so the pair lists, the
    rebuild schedule and every later step are the same as in the uninterrupted run.

    Attributes:
        state: the particles at the frame, in the loop's (cell) order, full precision; ``state.time`` [s].
        step: steps taken so far.
        next_frame_time: time of the next frame [s].
        verlet_reference_position: ``[N, d]`` positions [m] the current neighbour list was built at, rows
            as in ``state``; ``None`` before the first build.
        t_end: the run's end time [s]; a resume must ask for the same.
        frame_interval: the run's time between frames [s]; a resume must ask for the same.
        stats: the run's counters so far (``stats.frames`` frames handed out, ``stats.wall_time`` [s]).
        spilled: the fluid taken out of the run over an open tank's walls, frozen where it left; ``None``
            while there is none. ``state`` and ``spilled`` together hold every particle of the scene.
    """

    state: ParticleState
    step: int
    next_frame_time: float
    verlet_reference_position: torch.Tensor | None
    t_end: float
    frame_interval: float
    stats: RunStats
    spilled: ParticleState | None = None

    @property
    def frames(self) -> int:
        """Frames handed out before this checkpoint."""
        return self.stats.frames

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write to ``path`` atomically: a temporary file beside it, fsync, ``os.replace``.

        A crash leaves at ``path`` the complete old checkpoint or the complete new one.
        """
        path = Path(path)
        s = self.state
        payload = {
            "format": _CHECKPOINT_FORMAT,
            "state": _state_payload(s),
            "state_time": float(s.time),
            "state_batch": None if s.batch is None else s.batch.cpu(),
            "step": int(self.step),
            "next_frame_time": float(self.next_frame_time),
            "verlet_reference_position": (None if self.verlet_reference_position is None
                                          else self.verlet_reference_position.detach().cpu()),
            "t_end": float(self.t_end),
            "frame_interval": float(self.frame_interval),
            "stats": dataclasses.asdict(self.stats),
            "spilled": None if self.spilled is None else _state_payload(self.spilled),
        }
        with building(path) as temporary:
            torch.save(payload, temporary)

    @classmethod
    def load(cls, path: str | os.PathLike[str], device: torch.device | str | None = None) -> "LoopCheckpoint":
        """Read a checkpoint written by ``save`` (tensors onto ``device``; default CPU).

        Raises:
            ValueError: the file is not a checkpoint of this format (names the file and what is wrong).
        """
        try:
            payload = torch.load(Path(path), map_location=device or "cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same clear message
            raise ValueError(f"{path}: not a readable torchsph loop checkpoint ({exc})") from exc
        if not isinstance(payload, dict) or payload.get("format") != _CHECKPOINT_FORMAT:
            found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
            raise ValueError(f"{path}: loop checkpoint format must be {_CHECKPOINT_FORMAT}, got {found!r}")
        state = ParticleState(**payload["state"], time=payload["state_time"], batch=payload["state_batch"])
        spilled = payload.get("spilled")  # absent from checkpoints written before spills were taken out
        if spilled is not None:
            spilled = ParticleState(**spilled, time=payload["state_time"])
        return cls(state=state, step=payload["step"], next_frame_time=payload["next_frame_time"],
                   verlet_reference_position=payload["verlet_reference_position"],
                   t_end=payload["t_end"], frame_interval=payload["frame_interval"],
                   stats=RunStats(**payload["stats"]), spilled=spilled)


def _state_payload(state: ParticleState) -> dict[str, torch.Tensor]:
    return {name: getattr(state, name).detach().cpu() for name in _STATE_TENSORS}


def _frame(state: ParticleState, spilled: ParticleState | None, step: int) -> Frame:
    ordered = (state if spilled is None else state.joined(spilled)).in_id_order()
    return Frame(time=state.time, step=step, position=ordered.position, velocity=ordered.velocity,
                 pressure=ordered.pressure, density=ordered.density)


def _check(state: ParticleState, scene: Scene, step: int) -> tuple[float, torch.Tensor | None]:
    """Raise ``SimulationError`` on a blow-up.

    Returns the largest speed [m/s] of the fluid that stays in the run, and the ``[N]`` mask of the
    fluid that went over an open tank's walls (outside ``scene.bounds`` above ``scene.spill_height``),
    or ``None`` where there is none.
    """
    if not (bool(torch.isfinite(state.position).all()) and bool(torch.isfinite(state.velocity).all())
            and bool(torch.isfinite(state.pressure).all())):
        raise SimulationError(step, state.time, "non-finite position, velocity or pressure")
    fluid = state.is_fluid
    over_wall = None
    if scene.bounds is not None:
        x = state.position
        lower = torch.tensor(scene.bounds[0], dtype=x.dtype, device=x.device)
        upper = torch.tensor(scene.bounds[1], dtype=x.dtype, device=x.device)
        slack = 0.5 * scene.particle_spacing
        outside = fluid & ((x < lower - slack) | (x > upper + slack)).any(dim=1)
        if bool(outside.any()):
            if scene.spill_height is not None:
                over_wall = outside & (x[:, -1] > scene.spill_height)
                outside &= ~over_wall
                fluid = fluid & ~over_wall
                over_wall = over_wall if bool(over_wall.any()) else None
            if bool(outside.any()):
                raise SimulationError(step, state.time, f"{int(outside.sum())} fluid particle(s) left the closed "
                                                        f"domain {scene.bounds}")
    speed = state.velocity.norm(dim=1)
    max_speed = float(torch.where(fluid, speed, 0.0).max()) if speed.numel() else 0.0
    if max_speed > SPEED_LIMIT_FACTOR * scene.reference_speed:
        raise SimulationError(step, state.time, f"fluid speed {max_speed:.3g} m/s exceeds {SPEED_LIMIT_FACTOR:g} x "
                                                f"the reference speed {scene.reference_speed:.3g} m/s")
    return max_speed, over_wall


def _take_out(state: ParticleState, over_wall: torch.Tensor, spilled: ParticleState | None, step: int,
              stats: RunStats) -> tuple[ParticleState, ParticleState]:
    """Move the rows ``over_wall`` of ``state`` to ``spilled``, at rest where they left (as the fluid
    a tank loses is gone for the flow in it; the frames keep every row)."""
    gone = state.select(over_wall)
    gone = gone.replace(velocity=torch.zeros_like(gone.velocity), pressure=torch.zeros_like(gone.pressure))
    spilled = gone if spilled is None else spilled.joined(gone)
    stats.spilled = spilled.num_particles
    logger.warning("step %d (t = %.6g s): %d fluid particle(s) went over the tank's walls and left the run "
                   "(%d in all)", step, float(state.time), gone.num_particles, spilled.num_particles)
    return state.select(~over_wall), spilled


def _scene_step(scene: Scene) -> torch.nn.Module:
    """The step that runs ``scene`` (built once per run)."""
    return build_step(scene)


def simulate(
    scene: Scene,
    *,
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
        t_end: end time [s]; default ``scene.t_end``.
        frame_interval: simulated time between frames [s]; default t_end / 100.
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
        compile: run the integrator under ``torch.compile`` (``torchsph.compile.compile_step``: one
            graph, no recompiles across steps or list rebuilds; equal to eager within rounding).

    Raises:
        ValueError: ``t_end`` not after the start time, ``frame_interval <= 0``, ``state`` together with
            ``resume_from``, or a checkpoint that does not fit the scene or the requested times.
    """
    t_end = scene.t_end if t_end is None else float(t_end)
    frame_interval = t_end / 100.0 if frame_interval is None else float(frame_interval)
    if resume_from is not None:
        if state is not None:
            raise ValueError("simulate: pass either state or resume_from, not both")
        _check_resumable(resume_from, scene, t_end, frame_interval)
    elif state is not None and not t_end > state.time:
        raise ValueError(f"t_end = {t_end!r} must be after the start time {state.time!r}")
    if not frame_interval > 0:
        raise ValueError(f"frame_interval must be > 0, got {frame_interval!r}")
    if integrator is None:
        integrator = scene.solver.integrator
    if isinstance(integrator, str):
        integrator = integrator_from_name(integrator, _scene_step(scene))
    if compile and not isinstance(integrator, CompiledStep):
        integrator = compile_step(integrator)
    fixed_dt = dt if dt is not None else scene.solver.dt
    stage_reach = _stage_reach(integrator)
    stats = stats if stats is not None else RunStats()
    kernel = scene.kernel
    support = kernel.support_radius
    skin = scene.solver.skin_ratio * support
    h = kernel.smoothing_length
    viscosity = scene.physics.viscosity

    verlet: VerletList | None = None
    spilled: ParticleState | None = None  # fluid gone over the walls, frozen where it left
    if resume_from is None:
        state = scene.state if state is None else state
        stats.num_particles = state.num_particles
        step_index = 0
        next_frame = state.time  # a restart writes its first frame at its start time
        last_frame_step = -1
        earlier_wall_time = 0.0
    else:
        device = scene.state.position.device
        state = resume_from.state.to(device=device)
        spilled = None if resume_from.spilled is None else resume_from.spilled.to(device=device)
        for f in dataclasses.fields(RunStats):
            setattr(stats, f.name, getattr(resume_from.stats, f.name))
        stats.limiting = dict(resume_from.stats.limiting)
        step_index = resume_from.step
        next_frame = resume_from.next_frame_time
        last_frame_step = step_index  # the checkpoint was taken right after this step's frame
        earlier_wall_time = resume_from.stats.wall_time
        if resume_from.verlet_reference_position is not None:
            # Rebuilt from the very positions of the interrupted run's last build: the same pairs in
            # the same order, and the same rebuild schedule from here on (bitwise identical steps).
            verlet = build_verlet_list(resume_from.verlet_reference_position.to(device), cutoff=support, skin=skin,
                                       domain=scene.domain)
    started = wall_clock.perf_counter()
    bar = tqdm(total=t_end, initial=state.time, unit="s", disable=not progress, leave=False, desc=scene.name,
               bar_format="{l_bar}{bar}| {n:.3g}/{total:.3g} s [{elapsed}<{remaining}]")
    try:
        with torch.no_grad():
            # On a resume this recomputes, bitwise, the speed the interrupted run had here.
            max_speed, over_wall = _check(state, scene, step_index)
            if over_wall is not None:
                state, spilled = _take_out(state, over_wall, spilled, step_index, stats)
                verlet = None  # its index lists name the rows taken out
            while True:
                done = state.time >= t_end * (1 - 1e-12) or (max_steps is not None and step_index >= max_steps)
                if state.time >= next_frame - 1e-12 * max(1.0, t_end) or (done and last_frame_step != step_index):
                    stats.frames += 1
                    last_frame_step = step_index
                    yield _frame(state, spilled, step_index)
                    while next_frame <= state.time + 1e-12 * max(1.0, t_end):
                        next_frame += frame_interval
                    if on_checkpoint is not None:
                        counters = dataclasses.replace(stats, limiting=dict(stats.limiting),
                                                       wall_time=earlier_wall_time + wall_clock.perf_counter() - started)
                        on_checkpoint(LoopCheckpoint(
                            state=state, step=step_index, next_frame_time=next_frame,
                            verlet_reference_position=None if verlet is None else verlet.reference_position,
                            t_end=t_end, frame_interval=frame_interval, stats=counters, spilled=spilled))
                if done:
                    break
                limits = time_step_limits(smoothing_length=h, max_speed=max_speed,
                                          reference_speed=scene.reference_speed, viscosity=viscosity,
                                          max_body_acceleration=scene.max_body_acceleration, cfl=scene.solver.cfl)
                if fixed_dt is not None:
                    if step_index == 0:
                        check_time_step(fixed_dt, limits)
                    step_dt = fixed_dt
                else:
                    step_dt = limits.dt
                    stats.limiting[limits.limiting] = stats.limiting.get(limits.limiting, 0) + 1
                # Land on frame times and the end time by spreading the remaining interval over whole
                # steps: never one tiny step, since the explicit pressure scales as (div u*) / dt.
                remaining = min(next_frame, t_end) - state.time
                if remaining > 0:
                    step_dt = remaining / max(math.ceil(remaining / step_dt - 1e-9), 1)
                # Rebuild when the list might miss a pair within this step: RK stages evaluate at
                # positions up to about dt * speed away (1.5x for the speed-up within the step); the
                # projection step evaluates at x^n only, so the skin alone decides.
                margin = 1.5 * stage_reach * step_dt * max_speed
                if verlet is None or verlet.max_displacement(state.position) + margin > 0.5 * skin:
                    # The search order of the list below: its build then skips the reorder.
                    order = cell_order(state.position, cell_size=support + skin, domain=scene.domain)
                    state = state.permute(order)
                    verlet = build_verlet_list(state.position, cutoff=support, skin=skin, domain=scene.domain)
                    stats.rebuilds += 1
                # Only pairs that can come within the support during this step (each particle moves
                # less than `margin`): half the skin list, and the sums see exactly the same terms.
                result = integrator(state, verlet.within(state.position, support + 2.0 * margin), step_dt)
                state = result.state
                step_index += 1
                stats.steps = step_index
                stats.min_dt = min(stats.min_dt, step_dt)
                stats.max_dt = max(stats.max_dt, step_dt)
                max_speed, over_wall = _check(state, scene, step_index)
                if over_wall is not None:
                    state, spilled = _take_out(state, over_wall, spilled, step_index, stats)
                    verlet = None  # its index lists name the rows taken out
                bar.update(step_dt)
    finally:
        bar.close()
        stats.wall_time = earlier_wall_time + wall_clock.perf_counter() - started


def _stage_reach(integrator: torch.nn.Module) -> float:
    """``Integrator.stage_reach`` of ``integrator`` (or of the one a ``CompiledStep`` wraps); 1 when
    it does not say (a whole step: safe for any explicit scheme)."""
    inner = integrator.module if isinstance(integrator, CompiledStep) else integrator
    return float(getattr(inner, "stage_reach", 1.0))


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
