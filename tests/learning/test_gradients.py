"""Gradients through the EISPH step, the integrators and ``rollout`` (float64 ``gradcheck``).

The scene is the tiny dam break of ``conftest.py``: 24 fluid particles, 29 wall particles, a free
surface. The gradcheck variables are made O(1) (positions in dx, velocities in sqrt(g a), pressure
in rho g a, viscosity in units of 1e-4 m^2/s): in SI the pressures are ~1e3 Pa, and a central
difference with gradcheck's eps = 1e-6 then carries ~3e-4 of round-off, above its atol = 1e-5.
The change of variables is linear and leaves what is checked unchanged.

The step is only piecewise smooth: the free-surface fade clamps ``(∇·r - (θ - 0.25)) / 0.5`` to
[0, 1], and wall pressures are clamped at 0 from below. ``gradcheck`` is valid where no particle
sits within its perturbation of a kink; ``_assert_away_from_kinks`` checks that for every step of
the runs below (the jittered start keeps ∇·r > 3e-3 from the fade's ends and |p_wall| > 50 Pa,
while eps moves them by ~1e-4 and ~1e-2 Pa).
"""

from __future__ import annotations

import pytest
import torch

from torchsph.eisph import EISPHStep, PhysicalParameters
from torchsph.eisph.particle_walls import adami_wall_state
from torchsph.integrate.integrators import RK4, Heun, integrator_from_name
from torchsph.integrate.loop import simulate
from torchsph.learning import rebuild_pairs, rollout
from torchsph.neighbours import find_pairs
from torchsph.neighbours.pairs import pair_distance
from torchsph.particles import ParticleState
from torchsph.sph.operators import pair_geometry

F64 = torch.float64
NU_REF = 1e-4  # [m^2/s]: 100 x water, so the viscous term is visible in five steps


def _assert_away_from_kinks(step: EISPHStep, state: ParticleState, num_steps: int, dt: float) -> None:
    pairs_fn = rebuild_pairs(step.support_radius)
    threshold = step.config.surface_threshold(state.dim)
    kernel = step.kernel
    with torch.no_grad():
        for _ in range(num_steps):
            pairs = pairs_fn(state).at(state.position)
            acc = step.acceleration(state, pairs, dt)
            div_r = acc.fields.position_divergence[state.is_fluid]
            margin = torch.minimum((div_r - (threshold - 0.25)).abs(), (div_r - (threshold + 0.25)).abs())
            assert float(margin.min()) > 1e-3
            geometry = pair_geometry(pairs, kernel, eta_sq=step.config.eta_sq_ratio * kernel.smoothing_length**2)
            density = torch.full_like(state.mass, step.config.rest_density)
            g = step.body_force(state.position)
            wall = adami_wall_state(state.pressure, state.velocity, density, g, state.is_fluid, geometry)
            touched = torch.zeros_like(state.is_fluid)
            touched[pairs.receiver[state.is_fluid[pairs.sender] & (geometry.w_ij > 0)]] = True
            assert float(wall.pressure[touched & ~state.is_fluid].abs().min()) > 1.0
            state = step(state, pairs, dt).state


def _scaled_rollout(tiny, num_steps: int, integrator=None):
    """``(x / dx, u / U, nu / NU_REF) -> (x_T / dx, u_T / U, p_T / (rho g a))``."""
    base = tiny.state

    def f(x_hat, u_hat, nu_hat):
        state = base.replace(position=x_hat * tiny.spacing, velocity=u_hat * tiny.speed)
        step = tiny.step.replace(physical_parameters=PhysicalParameters(viscosity=nu_hat * NU_REF))
        stepper = step if integrator is None else integrator(step)
        end = rollout(stepper, state, num_steps, dt=tiny.dt).state
        return end.position / tiny.spacing, end.velocity / tiny.speed, end.pressure / tiny.pressure

    inputs = ((base.position / tiny.spacing).requires_grad_(), (base.velocity / tiny.speed).requires_grad_(),
              torch.tensor(1.0, dtype=F64, requires_grad=True))
    return f, inputs


@pytest.mark.parametrize("num_steps", [1, 5])
def test_gradcheck_positions_velocities_viscosity(tiny, num_steps: int) -> None:
    # One step and a five-step rollout (pairs rebuilt every step), every particle's position and
    # velocity (walls included) and the viscosity, against central differences.
    step = tiny.step.replace(physical_parameters=PhysicalParameters(viscosity=torch.tensor(NU_REF, dtype=F64)))
    _assert_away_from_kinks(step, tiny.state, num_steps, tiny.dt)
    f, inputs = _scaled_rollout(tiny, num_steps)
    assert torch.autograd.gradcheck(f, inputs)


@pytest.mark.parametrize("integrator", [Heun, RK4])
def test_gradcheck_runge_kutta_step(tiny, integrator) -> None:
    # Every RK stage re-evaluates the chain; fast mode (random projections) keeps this cheap.
    f, inputs = _scaled_rollout(tiny, 1, integrator)
    assert torch.autograd.gradcheck(f, inputs, fast_mode=True)


def test_gradcheck_physical_parameters(tiny) -> None:
    # rest density, gravity vector, smoothing length and viscosity, all at once, through two steps.
    state = tiny.state
    h0 = tiny.step.kernel.smoothing_length
    # The pairs must cover the support at every h gradcheck tries: search with a 10 % margin.
    pairs_fn = rebuild_pairs(1.1 * tiny.step.kernel.support_radius)

    def f(rho_hat, g_hat, h_hat, nu_hat):
        params = PhysicalParameters(rest_density=1000.0 * rho_hat, gravity=9.81 * g_hat, smoothing_length=h0 * h_hat,
                                    viscosity=NU_REF * nu_hat)
        end = rollout(tiny.step.replace(physical_parameters=params), state, 2, dt=tiny.dt, pairs_fn=pairs_fn).state
        return end.position / tiny.spacing, end.velocity / tiny.speed, end.pressure / tiny.pressure

    inputs = tuple(torch.tensor(value, dtype=F64, requires_grad=True) for value in (1.0, [0.0, -1.0], 1.0, 1.0))
    assert torch.autograd.gradcheck(f, inputs)


def test_tensor_parameters_reproduce_the_float_step(tiny) -> None:
    # The same values as tensors give the float step's results (to rounding: the scaled kernel
    # evaluates h^-d W_1(r/h) instead of W(r; h)).
    params = PhysicalParameters.from_step(tiny.step)
    assert [name for name, _ in params.named_parameters()] == ["viscosity", "gravity", "rest_density",
                                                                "smoothing_length"]
    pairs = find_pairs(tiny.state.position, cutoff=tiny.step.support_radius)
    reference = tiny.step(tiny.state, pairs, tiny.dt).state
    result = tiny.step.replace(physical_parameters=params)(tiny.state, pairs, tiny.dt).state
    for name in ("position", "velocity", "pressure", "density"):
        torch.testing.assert_close(getattr(result, name), getattr(reference, name), rtol=1e-11, atol=1e-9)


def test_gradient_accumulates_on_nn_parameters(tiny) -> None:
    params = PhysicalParameters.from_step(tiny.step, ["viscosity", "gravity"])
    step = tiny.step.replace(physical_parameters=params)
    assert {name for name, _ in step.named_parameters()} == {"physical_parameters.viscosity",
                                                            "physical_parameters.gravity"}
    end = rollout(step, tiny.state, 3, dt=tiny.dt).state
    end.position[end.is_fluid].sum().backward()
    assert params.viscosity.grad is not None and params.gravity.grad is not None
    assert bool(torch.isfinite(params.gravity.grad).all()) and float(params.gravity.grad.abs().sum()) > 0


def test_float32_state_with_float64_parameters(tiny) -> None:
    # Parameters are cast to the positions' dtype at use: a float32 run stays float32.
    state = tiny.state.to(dtype=torch.float32)
    step = tiny.step.replace(physical_parameters=PhysicalParameters.from_step(tiny.step))
    pairs = find_pairs(state.position, cutoff=step.support_radius)
    end = step(state, pairs, tiny.dt).state
    for name in ("position", "velocity", "pressure", "density"):
        assert getattr(end, name).dtype == torch.float32, name


# ------------------------------------------------------------------------------------------ r = 0


def test_pair_distance_has_a_finite_gradient_at_zero() -> None:
    r = torch.zeros(3, 2, dtype=F64, requires_grad=True)
    (grad,) = torch.autograd.grad(pair_distance(r).sum(), r)
    assert bool(torch.isfinite(grad).all()) and float(grad.abs().max()) == 0.0
    # Away from 0 it is the unit vector.
    r = torch.tensor([[3.0, 4.0]], dtype=F64, requires_grad=True)
    (grad,) = torch.autograd.grad(pair_distance(r).sum(), r)
    torch.testing.assert_close(grad, torch.tensor([[0.6, 0.8]], dtype=F64))


def test_coincident_particles_give_finite_gradients(tiny) -> None:
    # Two fluid particles on top of each other: their pair has r = 0 (not a self pair), and the
    # whole step's gradient stays finite.
    state = tiny.state
    fluid = state.is_fluid.nonzero().squeeze(1)
    position = state.position.clone()
    position[fluid[1]] = position[fluid[0]]
    position = position.requires_grad_()
    velocity = state.velocity.clone().requires_grad_()
    start = state.replace(position=position, velocity=velocity)
    pairs = find_pairs(position, cutoff=tiny.step.support_radius)
    assert bool((pairs.dist == 0).any())
    end = tiny.step(start, pairs, tiny.dt).state
    loss = end.position.square().sum() + end.velocity.square().sum() + (end.pressure / tiny.pressure).square().sum()
    grad_x, grad_u = torch.autograd.grad(loss, (position, velocity))
    assert bool(torch.isfinite(grad_x).all()) and bool(torch.isfinite(grad_u).all())


# ------------------------------------------------------------------------------------------ no graph


def test_simulate_builds_no_graph(tiny) -> None:
    params = PhysicalParameters.from_step(tiny.step, ["viscosity"])
    step = tiny.step.replace(physical_parameters=params)
    start = tiny.state.replace(position=tiny.state.position.clone().requires_grad_())
    frames = list(simulate(tiny.scene, state=start, t_end=3 * tiny.dt, dt=tiny.dt, progress=False,
                           integrator=integrator_from_name(tiny.scene.solver.integrator, step)))
    assert len(frames) >= 2
    for frame in frames[1:]:
        assert not frame.position.requires_grad and frame.position.grad_fn is None
