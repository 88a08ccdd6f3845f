"""Time-step limits (pure functions of the current state and the scheme's parameters)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["TimeStepLimits", "time_step_limits", "check_time_step", "BALLISTIC_DISPLACEMENT", "SPRAY_NEIGHBOURS",
           "ballistic_radius", "split_speeds"]

#: a ballistic particle moves at most this many particle spacings per step (``TimeStepLimits.ballistic``)
BALLISTIC_DISPLACEMENT = 1.0

#: a fluid particle with at most this many other fluid particles within ``ballistic_radius`` is
#: ballistic spray: its pressure is faded to 0 (its position divergence is far below the surface
#: threshold), so nothing but gravity and a little viscosity acts on it
SPRAY_NEIGHBOURS = 2


@dataclass(frozen=True)
class TimeStepLimits:
    """The stability limits of an EISPH step [s], each already scaled by its safety factor.

    Attributes:
        advective: ``C_cfl h / max(U_max, U_ref)`` (CFL with the reference-speed cap of
            ``docs/scheme.md`` §6 and §10: in EISPH the effective sound speed is about
            ``1 / (dt sqrt(S))``, so a slow flow must not grow dt, or the fluid turns compressible).
        viscous: ``0.125 h^2 / nu`` (Morris et al. 1997).
        body_force: ``0.25 sqrt(h / |a|_max)`` (Monaghan 1992).
        ballistic: ``BALLISTIC_DISPLACEMENT dx / U_spray``: ballistic spray (``split_speeds``), left out
            of ``U_max`` in the advective limit, moves at most that far per step (inf: no spray faster
            than the rest).
    """

    advective: float
    viscous: float
    body_force: float
    ballistic: float = math.inf

    @property
    def dt(self) -> float:
        return min(self.advective, self.viscous, self.body_force, self.ballistic)

    @property
    def limiting(self) -> str:
        """Name of the limit that sets ``dt``."""
        return min(("advective", self.advective), ("viscous", self.viscous), ("body_force", self.body_force),
                   ("ballistic", self.ballistic), key=lambda item: item[1])[0]


def time_step_limits(
    *,
    smoothing_length: float,
    max_speed: float,
    reference_speed: float,
    viscosity: float,
    max_body_acceleration: float,
    cfl: float = 0.1,
    safety: float = 1.0,
    spray_speed: float = 0.0,
    particle_spacing: float | None = None,
) -> TimeStepLimits:
    """Advective, viscous, body-force and ballistic limits [s].

    Args:
        smoothing_length: h [m].
        max_speed: largest fluid speed now [m/s].
        reference_speed: the scene's reference speed U_ref [m/s] (e.g. sqrt(2 g H)); caps dt in slow phases.
        viscosity: kinematic viscosity [m^2/s].
        max_body_acceleration: largest body-force magnitude [m/s^2].
        cfl: the advective Courant number C_cfl.
        safety: extra factor (<= 1) applied to every limit.
        spray_speed: largest speed of ballistic spray left out of ``max_speed`` [m/s] (``split_speeds``).
        particle_spacing: dx [m], needed for the ballistic limit when ``spray_speed > 0``.

    References:
        Morris, Fox & Zhu (1997), J. Comput. Phys. 136:214 (viscous limit); Monaghan (1992), Annu.
        Rev. Astron. Astrophys. 30:543 (body-force limit); ``docs/scheme.md`` §6, §10 (reference speed).
    """
    h = smoothing_length
    speed = max(max_speed, reference_speed)
    advective = safety * cfl * h / speed if speed > 0 else math.inf
    viscous = safety * 0.125 * h * h / viscosity if viscosity > 0 else math.inf
    body = safety * 0.25 * math.sqrt(h / max_body_acceleration) if max_body_acceleration > 0 else math.inf
    ballistic = (safety * BALLISTIC_DISPLACEMENT * particle_spacing / spray_speed
                 if spray_speed > 0 and particle_spacing is not None else math.inf)
    return TimeStepLimits(advective, viscous, body, ballistic)


def ballistic_radius(support_radius: float, particle_spacing: float) -> float:
    """Distance [m] within which ``split_speeds`` counts a particle's fluid neighbours: the kernel's
    support plus the ``BALLISTIC_DISPLACEMENT`` dx that it and a neighbour may each move in a step, so
    two particles that are spray now are still outside each other's support after the step."""
    return support_radius + 2.0 * BALLISTIC_DISPLACEMENT * particle_spacing


def split_speeds(position: Tensor, velocity: Tensor, is_fluid: Tensor, *, above: float, radius: float,
                 displacement=None, batch: Tensor | None = None, chunk: int = 16) -> tuple[float, float]:
    """``(U_bulk, U_spray)`` [m/s]: the largest speed of fluid particles that are not ballistic spray,
    and the largest speed of spray faster than that (0 if none).

    A fluid particle is spray when at most ``SPRAY_NEIGHBOURS`` other fluid particles (of its scene)
    lie within ``radius`` [m] (``ballistic_radius``). Only particles faster than ``above`` [m/s] (the
    reference speed, below which the advective limit does not depend on the speed) are examined,
    fastest first, ``chunk`` at a time against all fluid particles, until the first that is not
    spray: its speed is ``U_bulk`` (``above`` at most, if every one is spray).

    Args:
        position, velocity: ``[N, d]`` [m], [m/s]. is_fluid: ``[N]`` bool.
        above: speeds at or below this are not examined [m/s].
        radius: neighbour radius [m].
        displacement: ``(x_i, x_j) -> x_i - x_j`` with the minimum image on periodic axes, or ``None``.
        batch: ``[N]`` scene index of a batched state, or ``None``.
        chunk: particles examined per pass.
    """
    speed = torch.where(is_fluid, torch.linalg.vector_norm(velocity, dim=-1), torch.zeros((), dtype=velocity.dtype,
                                                                                           device=velocity.device))
    fast = torch.nonzero(speed > above).flatten()
    if fast.numel() == 0:
        return (float(speed.max()) if speed.numel() else 0.0), 0.0
    order = fast[torch.argsort(speed.index_select(0, fast), descending=True, stable=True)]
    fluid_rows = torch.nonzero(is_fluid).flatten()
    fluid_x = position.index_select(0, fluid_rows)
    fluid_batch = None if batch is None else batch.index_select(0, fluid_rows)
    spray_max = 0.0
    for start in range(0, order.numel(), chunk):
        rows = order[start:start + chunk]
        x = position.index_select(0, rows)
        x_i, x_j = x.unsqueeze(1), fluid_x.unsqueeze(0)
        r = x_i - x_j if displacement is None else displacement(x_i, x_j)
        close = torch.linalg.vector_norm(r, dim=-1) < radius
        if batch is not None:
            close &= batch.index_select(0, rows).unsqueeze(1) == fluid_batch.unsqueeze(0)
        others = close.sum(dim=1) - 1  # itself
        bulk = torch.nonzero(others > SPRAY_NEIGHBOURS).flatten()
        if bulk.numel():
            first = int(bulk[0])
            if first > 0:
                spray_max = max(spray_max, float(speed[rows[0]]))
            return float(speed[rows[first]]), spray_max
        spray_max = max(spray_max, float(speed[rows[0]]))
    return above, spray_max


def check_time_step(dt: float, limits: TimeStepLimits) -> None:
    """Warn (naming the limit) when a user's fixed ``dt`` exceeds a stability limit."""
    for name in ("advective", "viscous", "body_force"):
        limit = getattr(limits, name)
        if dt > limit * (1.0 + 1e-9):
            warnings.warn(
                f"dt = {dt:.3e} s exceeds the {name} stability limit {limit:.3e} s", RuntimeWarning, stacklevel=3
            )
