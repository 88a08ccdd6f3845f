"""Time-step limits (pure functions of the current state and the scheme's parameters)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

__all__ = ["TimeStepLimits", "time_step_limits", "check_time_step"]


@dataclass(frozen=True)
class TimeStepLimits:
    """The stability limits of an EISPH step [s], each already scaled by its safety factor.

    Attributes:
        advective: ``C_cfl h / max(U_max, U_ref)`` (CFL with the reference-speed cap of
            ``docs/scheme.md`` §6 and §10: in EISPH the effective sound speed is about
            ``1 / (dt sqrt(S))``, so a slow flow must not grow dt, or the fluid turns compressible).
        viscous: ``0.125 h^2 / nu`` (Morris et al. 1997).
        body_force: ``0.25 sqrt(h / |a|_max)`` (Monaghan 1992).
    """

    advective: float
    viscous: float
    body_force: float

    @property
    def dt(self) -> float:
        return min(self.advective, self.viscous, self.body_force)

    @property
    def limiting(self) -> str:
        """Name of the limit that sets ``dt``."""
        return min(("advective", self.advective), ("viscous", self.viscous), ("body_force", self.body_force),
                   key=lambda item: item[1])[0]


def time_step_limits(
    *,
    smoothing_length: float,
    max_speed: float,
    reference_speed: float,
    viscosity: float,
    max_body_acceleration: float,
    cfl: float = 0.1,
    safety: float = 1.0,
) -> TimeStepLimits:
    """Advective, viscous and body-force limits [s].

    Args:
        smoothing_length: h [m].
        max_speed: largest fluid speed now [m/s].
        reference_speed: the scene's reference speed U_ref [m/s] (e.g. sqrt(2 g H)); caps dt in slow phases.
        viscosity: kinematic viscosity [m^2/s].
        max_body_acceleration: largest body-force magnitude [m/s^2].
        cfl: the advective Courant number C_cfl.
        safety: extra factor (<= 1) applied to every limit.

    References:
        Morris, Fox & Zhu (1997), J. Comput. Phys. 136:214 (viscous limit); Monaghan (1992), Annu.
        Rev. Astron. Astrophys. 30:543 (body-force limit); ``docs/scheme.md`` §6, §10 (reference speed).
    """
    h = smoothing_length
    speed = max(max_speed, reference_speed)
    advective = safety * cfl * h / speed if speed > 0 else math.inf
    viscous = safety * 0.125 * h * h / viscosity if viscosity > 0 else math.inf
    body = safety * 0.25 * math.sqrt(h / max_body_acceleration) if max_body_acceleration > 0 else math.inf
    return TimeStepLimits(advective, viscous, body)


def check_time_step(dt: float, limits: TimeStepLimits) -> None:
    """Warn (naming the limit) when a user's fixed ``dt`` exceeds a stability limit."""
    for name in ("advective", "viscous", "body_force"):
        limit = getattr(limits, name)
        if dt > limit * (1.0 + 1e-9):
            warnings.warn(
                f"dt = {dt:.3e} s exceeds the {name} stability limit {limit:.3e} s", RuntimeWarning, stacklevel=3
            )
