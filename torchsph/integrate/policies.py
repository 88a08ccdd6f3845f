"""The run loop's decisions, one small policy each: neighbour rebuilds, time steps, frames,
checkpoints, blow-ups and spills.

``simulate`` (``torchsph.integrate.loop``) is a short loop over these; the batched runner and the
differentiable rollout reuse the pair search. Each policy holds only what its decision needs, so a
resume restores a policy from a ``LoopCheckpoint`` field instead of re-running the decisions.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time as wall_clock
from dataclasses import dataclass
from typing import Callable

import torch

from torchsph.integrate.timestep import ballistic_radius, check_time_step, split_speeds, time_step_limits
from torchsph.neighbours.domain import Domain
from torchsph.neighbours.pairs import NeighbourPairs, find_pairs, search_order
from torchsph.neighbours.verlet import VerletList, build_verlet_list
from torchsph.particles.state import ParticleState
from torchsph.trajectory import LoopCheckpoint, RunStats, SimulationError

__all__ = ["SPEED_LIMIT_FACTOR", "LAST_STEP_STRETCH", "FIXED_STEP_LANDING", "PairSearch", "NeighbourRebuild",
           "TimeStepRule", "FrameSchedule", "CheckpointPolicy", "FluidGuard"]

logger = logging.getLogger("torchsph.integrate.loop")

#: a fluid speed this many times the scene's reference speed is a blow-up
SPEED_LIMIT_FACTOR = 20.0


@dataclass(frozen=True)
class PairSearch:
    """Pairs searched afresh at every step within ``cutoff`` [m] (no skin, nothing kept between steps).

    Deterministic in the positions it is given, so a differentiable rollout may call it again while
    it recomputes a checkpointed segment; ``state.batch`` keeps the scenes of a batch apart.
    """

    cutoff: float
    domain: Domain | None = None

    def __call__(self, state: ParticleState) -> NeighbourPairs:
        return find_pairs(state.position.detach(), cutoff=self.cutoff, domain=self.domain, batch=state.batch)


class NeighbourRebuild:
    """A Verlet list built with a skin and reused until a pair within the support might be missing.

    The particles are put in cell order at every rebuild (memory locality; the list's search then
    skips its own reorder), so ``pairs`` hands back the state it may have permuted.

    Args:
        support: the kernel's support radius [m].
        skin: extra search distance [m].
        domain: periodic axes, or ``None``.
        stage_reach: how far past one step's motion an integrator's stages evaluate (``Integrator.stage_reach``).
        skip_wall_pairs: leave the pairs between two wall particles out of the list (for a step
            that never reads them: ``EISPHStep.reads_wall_pairs``).
    """

    def __init__(self, *, support: float, skin: float, domain: Domain | None, stage_reach: float,
                 skip_wall_pairs: bool = False) -> None:
        self.support = support
        self.skin = skin
        self.domain = domain
        self.stage_reach = stage_reach
        self.skip_wall_pairs = skip_wall_pairs
        self.verlet: VerletList | None = None

    @property
    def reference_position(self) -> torch.Tensor | None:
        """``[N, d]`` positions [m] the current list was built at, or ``None`` before a build."""
        return None if self.verlet is None else self.verlet.reference_position

    def restore(self, reference_position: torch.Tensor | None, is_fluid: torch.Tensor | None = None) -> None:
        """Rebuild the list a checkpoint names from the very positions of its build (``is_fluid``: the
        checkpoint state's): the same pairs in the same order, and the same rebuild schedule from
        there on (bitwise identical steps)."""
        self.verlet = None if reference_position is None else build_verlet_list(
            reference_position, cutoff=self.support, skin=self.skin, domain=self.domain,
            passive=self._passive(is_fluid))

    def _passive(self, is_fluid: torch.Tensor | None) -> torch.Tensor | None:
        return ~is_fluid if self.skip_wall_pairs and is_fluid is not None else None

    def invalidate(self) -> None:
        """Forget the list (rows were taken out of the state: its index lists no longer fit)."""
        self.verlet = None

    def pairs(self, state: ParticleState, dt: float, max_speed: float) -> tuple[ParticleState, NeighbourPairs, bool]:
        """The state (cell-ordered at a rebuild), the pairs one step of ``dt`` [s] needs, and whether
        the list was rebuilt.

        Rebuild when the list might miss a pair within this step: RK stages evaluate at positions up
        to about dt * speed away (1.5x for the speed-up within the step); the projection step
        evaluates at x^n only, so the skin alone decides. Only pairs that can come within the support
        during the step (each particle moves less than the margin) are handed on: half the skin
        list, and the sums see exactly the same terms.
        """
        margin = 1.5 * self.stage_reach * dt * max_speed
        rebuilt = self.verlet is None or self.verlet.max_displacement(state.position) + margin > 0.5 * self.skin
        if rebuilt:
            # The cell order and the search structure of the permuted particles from one pass.
            ordered = search_order(state.position, cutoff=self.support + self.skin, domain=self.domain)
            state = state.permute(ordered.order)
            self.verlet = build_verlet_list(state.position, cutoff=self.support, skin=self.skin, domain=self.domain,
                                            passive=self._passive(state.is_fluid), ordered=ordered)
        return state, self.verlet.within(state.position, self.support + 2.0 * margin), rebuilt


#: the last step may exceed the step limit by this fraction to land on the end time instead of
#: leaving a sliver of a step after it (the explicit pressure and the artificial viscosity scale as 1/dt)
LAST_STEP_STRETCH = 0.25

#: a fixed step lands on a frame only where that changes it by rounding (by at most this fraction)
FIXED_STEP_LANDING = 1e-6


@dataclass(frozen=True)
class TimeStepRule:
    """The step [s]: the adaptive stability limit (``time_step_limits``) or a fixed one; only the
    last step is shortened (or stretched by up to ``LAST_STEP_STRETCH``) to land on the end time.

    The output cadence never sets a step: frames are taken at the first step that reaches their
    time, so the step sequence of a run does not depend on its frame interval, and its end time
    changes only its last step. A fixed step whose frame interval is a whole number of steps (a
    dataset's ``dt * write_every``) still lands on each frame by spreading the interval over its
    steps, which changes the step by rounding only and keeps the frame times on the multiples of
    the interval.

    With ``particle_spacing`` and ``support_radius`` set and the ``state`` handed to each call, ballistic
    spray (``torchsph.integrate.timestep.split_speeds``: fluid particles with at most two fluid
    neighbours within the support plus two steps' travel) does not set the advective limit of everyone:
    the Courant number applies to the rest, and spray faster than the rest gets the ballistic limit
    instead (it moves at most ``BALLISTIC_DISPLACEMENT`` dx per step: its pressure is 0, so only its
    displacement needs bounding). The wall contact (``torchsph.eisph.wall_contact``) replays that
    displacement in short moves, so spray meets a wall's first layer, and the neighbour radius keeps it
    outside the bulk's support until the bulk's own step takes over. A function of the state only: the
    frame cadence and a resume change nothing.

    Attributes:
        smoothing_length: h [m]. reference_speed: U_ref [m/s]. viscosity: nu [m^2/s].
        max_body_acceleration: largest body-force magnitude [m/s^2]. cfl: the Courant number.
        fixed_dt: a fixed step [s] (checked against the limits at the first step), or ``None``.
        particle_spacing: dx [m], or ``None`` (every fluid particle's speed sets the advective limit).
        support_radius: the kernel's support radius [m] (with ``particle_spacing``).
        domain: the periodic axes (minimum image of the neighbour distances), or ``None``.
    """

    smoothing_length: float
    reference_speed: float
    viscosity: float
    max_body_acceleration: float
    cfl: float
    fixed_dt: float | None = None
    particle_spacing: float | None = None
    support_radius: float | None = None
    domain: Domain | None = None

    def speeds(self, max_speed: float, state: ParticleState | None) -> tuple[float, float]:
        """``(U_max, U_spray)`` [m/s] the advective and ballistic limits take: ``(max_speed, 0)`` unless
        spray is told apart and some fluid moves faster than the reference speed."""
        if (state is None or self.particle_spacing is None or self.support_radius is None or self.fixed_dt is not None
                or not max_speed > self.reference_speed):
            return max_speed, 0.0
        displacement = None if self.domain is None else self.domain.displacement
        return split_speeds(state.position, state.velocity, state.is_fluid, above=self.reference_speed,
                            radius=ballistic_radius(self.support_radius, self.particle_spacing),
                            displacement=displacement, batch=state.batch)

    def __call__(self, max_speed: float, *, time: float, next_frame: float, t_end: float,
                 first: bool, step: int = 0, state: ParticleState | None = None) -> tuple[float, str | None]:
        """The step from ``time`` [s] and the limit that set it (``None`` when fixed); ``next_frame``
        [s] is the time of the next frame, ``t_end`` [s] the end of the run; ``max_speed`` [m/s] is the
        largest fluid speed of ``state`` (the state itself tells spray apart, see the class).

        Raises ``SimulationError`` (at ``step``) when the step underflows to 0 or the steps to ``t_end``
        are beyond counting: the run could never reach it."""
        bulk_speed, spray_speed = self.speeds(max_speed, state)
        limits = time_step_limits(smoothing_length=self.smoothing_length, max_speed=bulk_speed,
                                  reference_speed=self.reference_speed, viscosity=self.viscosity,
                                  max_body_acceleration=self.max_body_acceleration, cfl=self.cfl,
                                  spray_speed=spray_speed, particle_spacing=self.particle_spacing)
        if self.fixed_dt is not None:
            if first:
                check_time_step(self.fixed_dt, limits)
            dt, limiting = self.fixed_dt, None
        else:
            dt, limiting = limits.dt, limits.limiting
        to_end = t_end - time
        if not (dt > 0 and math.isfinite(to_end / dt)):
            raise SimulationError(step, time, f"time step dt = {dt:.3g} s ({limiting or 'solver.dt'}) cannot cover "
                                  f"{to_end:.3g} s in a countable number of steps; check solver.dt, solver.cfl, "
                                  "the viscosity and t_end")
        if self.fixed_dt is not None:
            to_frame = min(next_frame, t_end) - time
            if to_frame > 0:
                landing = to_frame / max(math.ceil(to_frame / dt - 1e-9), 1)
                if abs(landing - dt) <= FIXED_STEP_LANDING * dt:
                    return landing, limiting
        if 0 < to_end <= (1.0 + LAST_STEP_STRETCH) * dt:
            dt = to_end
        return dt, limiting


@dataclass
class FrameSchedule:
    """Frames at the first step at or after each multiple of ``interval`` [s] from the start, and
    one at the end (``t_end`` or the last step); each frame carries the time it was taken at.

    Attributes:
        t_end: the run's end time [s]. interval: time between frames [s].
        next_time: time of the next frame [s]. last_step: step of the last frame handed out (-1: none).
    """

    t_end: float
    interval: float
    next_time: float
    last_step: int = -1

    @property
    def _slack(self) -> float:
        return 1e-12 * max(1.0, self.t_end)

    def due(self, time: float, step: int, done: bool) -> bool:
        """Whether the state at ``time`` [s] after ``step`` steps is a frame (the last state always is)."""
        return time >= self.next_time - self._slack or (done and self.last_step != step)

    def taken(self, time: float, step: int) -> None:
        """Record the frame at ``time`` [s], ``step``; move ``next_time`` past it (a step longer than
        the interval passes frame times without a frame of their own)."""
        self.last_step = step
        if self.next_time > time + self._slack:  # a last frame before its time (max_steps)
            return
        self.next_time += self.interval
        behind = (time + self._slack - self.next_time) / self.interval
        if behind >= 0 and math.isfinite(behind):  # passed several: jump, not one interval at a time
            self.next_time += math.floor(behind + 1.0) * self.interval
        for _ in range(4):  # rounding of the jump
            if self.next_time > time + self._slack:
                return
            self.next_time += self.interval
        # An interval below the schedule's time resolution (the slack, or the float spacing at this
        # time): adding it changes nothing. The next frame is then just past this one.
        self.next_time = math.nextafter(time + self._slack, math.inf)


class CheckpointPolicy:
    """Hands ``on_checkpoint`` a ``LoopCheckpoint`` after each frame (the generator resumes only once
    the consumer has taken the frame, so the checkpoint counts a frame already written).

    Args:
        on_checkpoint: the consumer (it saves the checkpoint, e.g. ``LoopCheckpoint.save``), or ``None``.
        earlier_wall_time: wall time [s] of the sessions before a resume.
    """

    def __init__(self, on_checkpoint: Callable[[LoopCheckpoint], None] | None, *, earlier_wall_time: float) -> None:
        self.on_checkpoint = on_checkpoint
        self.earlier_wall_time = earlier_wall_time
        self.started = wall_clock.perf_counter()

    def wall_time(self) -> float:
        """Wall time of the run so far, all sessions [s]."""
        return self.earlier_wall_time + wall_clock.perf_counter() - self.started

    def after_frame(self, state: ParticleState, step: int, frames: FrameSchedule, neighbours: NeighbourRebuild,
                    stats: RunStats, spilled: ParticleState | None) -> None:
        if self.on_checkpoint is None:
            return
        counters = dataclasses.replace(stats, limiting=dict(stats.limiting), wall_time=self.wall_time())
        self.on_checkpoint(LoopCheckpoint(
            state=state, step=step, next_frame_time=frames.next_time,
            verlet_reference_position=neighbours.reference_position, t_end=frames.t_end,
            frame_interval=frames.interval, stats=counters, spilled=spilled))


class FluidGuard:
    """Blow-up detection and the fluid that spills over an open tank's walls.

    A blow-up (non-finite values, a fluid speed beyond ``SPEED_LIMIT_FACTOR`` x the reference speed,
    fluid leaving the closed ``bounds``) raises ``SimulationError``. Fluid outside ``bounds`` above
    ``spill_height`` is taken out of the run instead, at rest where it left, into ``spilled`` (the
    frames keep every row).

    Args:
        bounds: ``(lower, upper)`` corners of the tank [m], or ``None`` for no bounds check.
        spill_height: height [m] above which fluid outside the bounds went over the walls, or ``None``.
        particle_spacing: dx [m]; the bounds are checked with dx / 2 of slack.
        reference_speed: U_ref [m/s].
        spilled: fluid already taken out (a resume), or ``None``.
    """

    def __init__(self, *, bounds, spill_height: float | None, particle_spacing: float, reference_speed: float,
                 spilled: ParticleState | None = None) -> None:
        self.bounds = bounds
        self.spill_height = spill_height
        self.particle_spacing = particle_spacing
        self.reference_speed = reference_speed
        self.spilled = spilled

    def __call__(self, state: ParticleState, step: int, stats: RunStats) -> tuple[ParticleState, float, bool]:
        """The state without the fluid gone over the walls, the largest speed [m/s] of the fluid that
        stays, and whether rows were taken out (the neighbour list then no longer fits)."""
        max_speed, over_wall = self._check(state, step)
        if over_wall is None:
            return state, max_speed, False
        gone = state.select(over_wall)
        gone = gone.replace(velocity=torch.zeros_like(gone.velocity), pressure=torch.zeros_like(gone.pressure))
        self.spilled = gone if self.spilled is None else self.spilled.joined(gone)
        stats.spilled = self.spilled.num_particles
        logger.warning("step %d (t = %.6g s): %d fluid particle(s) went over the tank's walls and left the run "
                       "(%d in all)", step, float(state.time), gone.num_particles, self.spilled.num_particles)
        return state.select(~over_wall), max_speed, True

    def _check(self, state: ParticleState, step: int) -> tuple[float, torch.Tensor | None]:
        # x * 0 is exactly 0 for every finite x and NaN otherwise: one sum decides all three tensors.
        zeros = (state.position * 0).sum() + (state.velocity * 0).sum() + (state.pressure * 0).sum()
        if not bool(torch.isfinite(zeros)):
            raise SimulationError(step, state.time, "non-finite position, velocity or pressure")
        fluid = state.is_fluid
        over_wall = None
        if self.bounds is not None:
            x = state.position
            lower, upper = self._limits(x)
            outside = fluid & ((x < lower) | (x > upper)).any(dim=1)
            if bool(outside.any()):
                if self.spill_height is not None:
                    over_wall = outside & (x[:, -1] > self.spill_height)
                    outside &= ~over_wall
                    fluid = fluid & ~over_wall
                    over_wall = over_wall if bool(over_wall.any()) else None
                if bool(outside.any()):
                    raise SimulationError(step, state.time, f"{int(outside.sum())} fluid particle(s) left the "
                                                            f"closed domain {self.bounds}")
        speed = state.velocity.norm(dim=1)
        max_speed = float(torch.where(fluid, speed, 0.0).max()) if speed.numel() else 0.0
        if max_speed > SPEED_LIMIT_FACTOR * self.reference_speed:
            raise SimulationError(step, state.time, f"fluid speed {max_speed:.3g} m/s exceeds "
                                                    f"{SPEED_LIMIT_FACTOR:g} x the reference speed "
                                                    f"{self.reference_speed:.3g} m/s")
        return max_speed, over_wall

    def _limits(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The bounds less and plus dx / 2 of slack, as tensors like ``x`` (made once per dtype and device)."""
        key = (x.dtype, x.device)
        if getattr(self, "_limits_for", None) != key:
            slack = 0.5 * self.particle_spacing
            lower = torch.tensor(self.bounds[0], dtype=x.dtype, device=x.device)
            upper = torch.tensor(self.bounds[1], dtype=x.dtype, device=x.device)
            self._limits_tensors = (lower - slack, upper + slack)
            self._limits_for = key
        return self._limits_tensors
