"""The run loop: neighbour-list reuse, adaptive time steps, frames, blow-up detection."""

from __future__ import annotations

import logging
import math
import time as wall_clock
from dataclasses import dataclass, field
from typing import Iterator

import torch
from tqdm.auto import tqdm

from torchsph.integrate.integrators import Integrator, integrator_from_name
from torchsph.integrate.timestep import check_time_step, time_step_limits
from torchsph.io.runfile import Frame
from torchsph.neighbours.pairs import cell_order
from torchsph.neighbours.verlet import VerletList, build_verlet_list
from torchsph.particles.state import ParticleState
from torchsph.scene.scenes import Scene

__all__ = ["SimulationError", "RunStats", "simulate"]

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

    @property
    def particle_steps_per_second(self) -> float:
        return self.steps * self.num_particles / self.wall_time if self.wall_time > 0 else 0.0


def _frame(state: ParticleState, step: int) -> Frame:
    ordered = state.in_id_order()
    return Frame(time=state.time, step=step, position=ordered.position, velocity=ordered.velocity,
                 pressure=ordered.pressure, density=ordered.density)


def _check(state: ParticleState, scene: Scene, step: int) -> float:
    """Raise ``SimulationError`` on a blow-up; return the largest fluid speed [m/s]."""
    fluid = state.is_fluid
    speed = state.velocity[fluid].norm(dim=1) if bool(fluid.any()) else state.velocity.new_zeros(1)
    max_speed = float(speed.max()) if speed.numel() else 0.0
    if not math.isfinite(max_speed) or not bool(torch.isfinite(state.position).all()) \
            or not bool(torch.isfinite(state.pressure).all()):
        raise SimulationError(step, state.time, "non-finite position, velocity or pressure")
    if max_speed > SPEED_LIMIT_FACTOR * scene.reference_speed:
        raise SimulationError(step, state.time, f"fluid speed {max_speed:.3g} m/s exceeds {SPEED_LIMIT_FACTOR:g} x "
                                                f"the reference speed {scene.reference_speed:.3g} m/s")
    if scene.bounds is not None:
        lower = torch.tensor(scene.bounds[0], dtype=state.position.dtype, device=state.position.device)
        upper = torch.tensor(scene.bounds[1], dtype=state.position.dtype, device=state.position.device)
        slack = 0.5 * scene.particle_spacing
        x = state.position[fluid]
        outside = ((x < lower - slack) | (x > upper + slack)).any(dim=1)
        if bool(outside.any()):
            raise SimulationError(step, state.time, f"{int(outside.sum())} fluid particle(s) left the closed domain "
                                                    f"{scene.bounds}")
    return max_speed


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
) -> Iterator[Frame]:
    """Run ``scene`` and yield frames (rows in ``particle_id`` order), the first at t = 0.

    The neighbour list is built with a skin and reused until some particle moved more than half
    of it; particles are kept in cell order for memory locality (frames are written in id order).
    Runs without autograd. Raises ``SimulationError`` naming the step and cause on a blow-up
    (non-finite values, speeds beyond ``SPEED_LIMIT_FACTOR`` x the reference speed, fluid leaving
    the scene's closed bounds).

    Args:
        scene: a built ``Scene``.
        t_end: end time [s]; default ``scene.t_end``.
        frame_interval: simulated time between frames [s]; default t_end / 100.
        integrator: an ``Integrator``, a name, or ``None`` for the scene's setting.
        dt: fixed time step [s]; default adaptive (``scene.solver.dt`` if set).
        max_steps: stop after this many steps (smoke tests).
        progress: show a tqdm bar over simulated time.
        stats: a ``RunStats`` to fill in.
        state: start from this state instead of ``scene.state``.
    """
    t_end = scene.t_end if t_end is None else float(t_end)
    frame_interval = t_end / 100.0 if frame_interval is None else float(frame_interval)
    if state is not None and not t_end > state.time:
        raise ValueError(f"t_end = {t_end!r} must be after the start time {state.time!r}")
    if not frame_interval > 0:
        raise ValueError(f"frame_interval must be > 0, got {frame_interval!r}")
    if integrator is None:
        integrator = scene.solver.integrator
    if isinstance(integrator, str):
        integrator = integrator_from_name(integrator, scene.step)
    fixed_dt = dt if dt is not None else scene.solver.dt
    stats = stats if stats is not None else RunStats()
    kernel = scene.step.kernel
    support = kernel.support_radius
    skin = scene.solver.skin_ratio * support
    h = kernel.smoothing_length
    viscosity = scene.step.config.viscosity

    state = scene.state if state is None else state
    stats.num_particles = state.num_particles
    step_index = 0
    next_frame = state.time  # a restart writes its first frame at its start time
    verlet: VerletList | None = None
    started = wall_clock.perf_counter()
    bar = tqdm(total=t_end, unit="s", disable=not progress, leave=False, desc=scene.name,
               bar_format="{l_bar}{bar}| {n:.3g}/{total:.3g} s [{elapsed}<{remaining}]")
    try:
        with torch.no_grad():
            max_speed = _check(state, scene, 0)
            last_frame_step = -1
            while True:
                done = state.time >= t_end * (1 - 1e-12) or (max_steps is not None and step_index >= max_steps)
                if state.time >= next_frame - 1e-12 * max(1.0, t_end) or (done and last_frame_step != step_index):
                    stats.frames += 1
                    last_frame_step = step_index
                    yield _frame(state, step_index)
                    while next_frame <= state.time + 1e-12 * max(1.0, t_end):
                        next_frame += frame_interval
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
                # Rebuild when the list might miss a pair within this step (RK stages included).
                margin = 1.5 * step_dt * max_speed
                if verlet is None or verlet.max_displacement(state.position) + margin > 0.5 * skin:
                    # The search order of the list below: its build then skips the reorder.
                    order = cell_order(state.position, cell_size=support + skin, domain=scene.domain)
                    state = state.permute(order)
                    verlet = build_verlet_list(state.position, cutoff=support, skin=skin, domain=scene.domain)
                    stats.rebuilds += 1
                result = integrator(state, verlet.pairs, step_dt)
                state = result.state
                step_index += 1
                stats.steps = step_index
                stats.min_dt = min(stats.min_dt, step_dt)
                stats.max_dt = max(stats.max_dt, step_dt)
                max_speed = _check(state, scene, step_index)
                bar.update(step_dt)
    finally:
        bar.close()
        stats.wall_time = wall_clock.perf_counter() - started
