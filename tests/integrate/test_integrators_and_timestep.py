"""Tests for torchsph.integrate.integrators (names, stages, convergence order) and
torchsph.integrate.timestep (the stability limits and the fixed-dt warning)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from torchsph.eisph import EISPHConfig, EISPHStep
from torchsph.integrate.integrators import INTEGRATORS, RK4, Heun, SymplecticEuler, integrator_from_name
from torchsph.integrate.timestep import TimeStepLimits, check_time_step, time_step_limits
from torchsph.neighbours import find_pairs
from torchsph.particles import ParticleState
from torchsph.sph.kernels import kernel_from_name

F64 = torch.float64
OMEGA = 2.0 * math.pi  # period T = 1 s


def _step(body_force=None) -> EISPHStep:
    kernel = kernel_from_name("wendland_c2", 0.05, 2)
    return EISPHStep(EISPHConfig(rest_density=1.0), kernel, body_force=body_force)


# ---------------------------------------------------------------------------------------------- names


@pytest.mark.parametrize("name, cls, stages", [("symplectic-euler", SymplecticEuler, 1), ("rk2", Heun, 2),
                                               ("rk4", RK4, 4)])
def test_integrator_from_name(name: str, cls: type, stages: int) -> None:
    step = _step()
    integrator = integrator_from_name(name, step)
    assert type(integrator) is cls
    assert integrator.stages == stages
    assert integrator.step is step
    assert isinstance(integrator, torch.nn.Module)


def test_unknown_integrator_lists_valid_names() -> None:
    with pytest.raises(ValueError) as info:
        integrator_from_name("leapfrog", _step())
    message = str(info.value)
    assert "leapfrog" in message
    for name in ("symplectic-euler", "rk2", "rk4"):
        assert name in message
    assert set(INTEGRATORS) == {"symplectic-euler", "rk2", "rk4"}


# ---------------------------------------------------------------------------------------------- order


def _harmonic(position: torch.Tensor) -> torch.Tensor:
    """Body force -omega^2 x along x only: each particle oscillates on its own horizontal line."""
    a = torch.zeros_like(position)
    a[:, 0] = -(OMEGA**2) * position[:, 0]
    return a


# Three particles on lines y = 0, 1, 2, far beyond the support radius (0.1 m) of each other at all times:
# no pairs, so the explicit pressure is 0 and the EISPH step is the bare ODE x'' = -omega^2 x.
X0 = torch.tensor([[0.3, 0.0], [-0.5, 1.0], [0.1, 2.0]], dtype=F64)
V0 = torch.tensor([[0.0, 0.0], [1.0, 0.0], [-2.0, 0.0]], dtype=F64)


def _oscillator_error(name: str, steps: int, t_end: float) -> float:
    integrator = integrator_from_name(name, _step(_harmonic))
    state = ParticleState.create(X0.clone(), mass=1.0, density=1.0, velocity=V0.clone())
    kernel = integrator.step.kernel
    pairs = find_pairs(state.position, cutoff=kernel.support_radius)
    assert pairs.num_pairs == 0
    dt = t_end / steps
    for _ in range(steps):
        result = integrator(state, pairs, dt)
        state = result.state
        assert bool((state.pressure == 0).all())
    assert state.time == pytest.approx(t_end, rel=1e-12)
    c, s = math.cos(OMEGA * t_end), math.sin(OMEGA * t_end)
    exact_x, exact_v = X0.clone(), V0.clone()  # y: at rest on its line
    exact_x[:, 0] = X0[:, 0] * c + V0[:, 0] / OMEGA * s
    exact_v[:, 0] = -X0[:, 0] * OMEGA * s + V0[:, 0] * c
    err = torch.cat([state.position - exact_x, (state.velocity - exact_v) / OMEGA], dim=1)
    return float(err.norm(dim=1).max())


def _slope(name: str, t_end: float, base_steps: int = 50) -> float:
    counts = [base_steps, 2 * base_steps, 4 * base_steps]
    errors = [_oscillator_error(name, n, t_end) for n in counts]
    assert errors[0] > errors[1] > errors[2] > 0
    dts = [t_end / n for n in counts]
    return float(np.polyfit(np.log(dts), np.log(errors), 1)[0])


@pytest.mark.parametrize("name, min_slope", [("symplectic-euler", 0.8), ("rk2", 1.8), ("rk4", 3.5)])
def test_convergence_order_on_harmonic_oscillator(name: str, min_slope: float) -> None:
    """Error after one period against the exact solution over dt, dt/2, dt/4.

    Measured slopes: symplectic Euler 2.0 (first order in general, but over a whole period of a linear
    oscillator its O(dt) orbit distortion closes and only the O(dt^2) phase error is left), RK2 2.0,
    RK4 4.0.
    """
    slope = _slope(name, 1.0)
    assert slope > min_slope
    assert slope < min_slope + 1.5  # not accidentally exact (e.g. a step that does nothing)


def test_symplectic_euler_is_first_order_off_period() -> None:
    """At a quarter period the O(dt) distortion of the symplectic-Euler orbit shows: slope ≈ 1."""
    slope = _slope("symplectic-euler", 0.25, base_steps=25)
    assert 0.8 < slope < 1.3


# ---------------------------------------------------------------------------------------------- limits


def test_time_step_limits_match_formulas() -> None:
    h, umax, uref, nu, amax, cfl, safety = 0.01, 2.0, 1.0, 1e-3, 9.81, 0.2, 0.5
    limits = time_step_limits(smoothing_length=h, max_speed=umax, reference_speed=uref, viscosity=nu,
                              max_body_acceleration=amax, cfl=cfl, safety=safety)
    assert isinstance(limits, TimeStepLimits)
    assert limits.advective == pytest.approx(safety * cfl * h / umax, rel=1e-14)  # 5e-4
    assert limits.viscous == pytest.approx(safety * 0.125 * h * h / nu, rel=1e-14)  # 6.25e-3
    assert limits.body_force == pytest.approx(safety * 0.25 * math.sqrt(h / amax), rel=1e-14)  # 3.99e-3
    assert limits.dt == limits.advective
    assert limits.limiting == "advective"


def test_reference_speed_caps_the_advective_step() -> None:
    """A slow (or resting) fluid does not grow dt beyond C h / U_ref."""
    slow = time_step_limits(smoothing_length=0.01, max_speed=0.0, reference_speed=2.0, viscosity=0.0,
                            max_body_acceleration=0.0)
    assert slow.advective == pytest.approx(0.1 * 0.01 / 2.0, rel=1e-14)  # default cfl 0.1, safety 1
    assert slow.viscous == math.inf and slow.body_force == math.inf
    nothing = time_step_limits(smoothing_length=0.01, max_speed=0.0, reference_speed=0.0, viscosity=0.0,
                               max_body_acceleration=0.0)
    assert nothing.dt == math.inf


@pytest.mark.parametrize(
    "nu, amax, expected",
    [(1.0, 9.81, "viscous"), (0.0, 1e6, "body_force"), (1e-6, 9.81, "advective")],
)
def test_limiting_names_the_smallest(nu: float, amax: float, expected: str) -> None:
    limits = time_step_limits(smoothing_length=0.01, max_speed=1.0, reference_speed=1.0, viscosity=nu,
                              max_body_acceleration=amax)
    assert limits.limiting == expected
    assert limits.dt == getattr(limits, expected)
    assert limits.dt == min(limits.advective, limits.viscous, limits.body_force)


def test_check_time_step_warns_naming_the_limit() -> None:
    limits = TimeStepLimits(advective=1e-3, viscous=1e-5, body_force=5e-3)
    with pytest.warns(RuntimeWarning, match="viscous") as record:
        check_time_step(2e-5, limits)
    messages = [str(w.message) for w in record if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1  # only the viscous limit is exceeded
    assert "advective" not in messages[0] and "body_force" not in messages[0]
    # several exceeded limits: one warning each
    with pytest.warns(RuntimeWarning) as record:
        check_time_step(2e-3, limits)
    text = " ".join(str(w.message) for w in record)
    assert "viscous" in text and "advective" in text and "body_force" not in text


@pytest.mark.parametrize("dt", [5e-6, 1e-5])  # below and exactly at the smallest limit
def test_check_time_step_silent_below_the_limits(dt: float) -> None:
    limits = TimeStepLimits(advective=1e-3, viscous=1e-5, body_force=5e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_time_step(dt, limits)
