"""Tests for the EISPH step (torchsph.eisph): purity, conservation, operators against analytic fields,
the explicit pressure, free-surface detection, the hydrostatic start, config validation, hooks and dtype.

Everything runs in float64 on small lattices unless a test says otherwise.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.cases.taylor_green import TaylorGreenConfig
from torchsph.eisph import EISPHConfig, EISPHStep, StepResult, ViscosityForm
from torchsph.eisph.forces import viscous_acceleration
from torchsph.eisph.pressure import explicit_pressure, velocity_and_position_divergence
from torchsph.integrate.integrators import Integrator, integrator_from_name
from torchsph.integrate.setup import build_step
from torchsph.neighbours import Domain, NeighbourPairs, find_pairs
from torchsph.particles import ParticleState
from torchsph.scene.sampling import jitter, lattice_block
from torchsph.scene.scene import SolverSettings
from torchsph.sph.kernels import kernel_from_name
from torchsph.sph.operators import pair_geometry

F64 = torch.float64
F32 = torch.float32
TWO_PI = 2.0 * math.pi
INTEGRATOR_NAMES = ("symplectic-euler", "rk2", "rk4")


def _tensors_of_state(state: ParticleState) -> dict[str, torch.Tensor]:
    return {name: getattr(state, name) for name in
            ("position", "velocity", "mass", "density", "pressure", "kind", "particle_id")}


def _tensors_of_pairs(pairs: NeighbourPairs) -> dict[str, torch.Tensor]:
    return {"receiver": pairs.receiver, "sender": pairs.sender, "r_ij": pairs.r_ij, "dist": pairs.dist}


def _pairs(scene, state: ParticleState) -> NeighbourPairs:
    return find_pairs(state.position, cutoff=scene.kernel.support_radius, domain=scene.domain)


def _periodic_lattice(n: int, h_over_dx: float):
    """``n x n`` cell-centred lattice on the periodic unit box, Wendland C2 with ``h = h_over_dx dx``."""
    dx = 1.0 / n
    x = lattice_block([0.0, 0.0], [1.0, 1.0], dx, dtype=F64)
    kernel = kernel_from_name("wendland_c2", h_over_dx * dx, 2)
    pairs = find_pairs(x, cutoff=kernel.support_radius, domain=Domain.unit_box(2, periodic=True))
    volume = torch.full((x.shape[0],), dx * dx, dtype=F64)
    return x, kernel, pairs, volume


@pytest.fixture(scope="module")
def dam_break_8():
    return build_scene(DamBreakConfig(resolution=8))


# ---------------------------------------------------------------------------------------------- purity


@pytest.mark.parametrize("viscosity", [0.0, 1e-3])
def test_forward_is_pure(dam_break_8, viscosity: float) -> None:
    """forward reads its inputs, changes none of them in place and keeps nothing on the module."""
    scene = dam_break_8
    step = EISPHStep(EISPHConfig(viscosity=viscosity), scene.kernel, body_force=(0.0, -9.81))
    # a non-trivial state: moving fluid and a non-zero pressure everywhere
    g = torch.Generator().manual_seed(1)
    fluid = scene.state.is_fluid.unsqueeze(1)
    velocity = torch.where(fluid, 0.1 * torch.randn(scene.state.velocity.shape, generator=g, dtype=F64),
                           scene.state.velocity)
    state = scene.state.replace(velocity=velocity)
    pairs = _pairs(scene, state)
    state_before = {k: v.clone() for k, v in _tensors_of_state(state).items()}
    pairs_before = {k: v.clone() for k, v in _tensors_of_pairs(pairs).items()}
    dict_before = dict(step.__dict__)
    buffers_before = list(step.buffers())
    params_before = list(step.parameters())

    result = step(state, pairs, 2e-4)

    assert isinstance(result, StepResult)
    for name, before in state_before.items():
        assert torch.equal(getattr(state, name), before), f"state.{name} changed in place"
    for name, before in pairs_before.items():
        assert torch.equal(getattr(pairs, name), before), f"pairs.{name} changed in place"
    # the result is a new state, not the input mutated
    assert result.state is not state
    assert not torch.equal(result.state.velocity, state.velocity)
    # nothing stored on the module
    assert step.__dict__.keys() == dict_before.keys()
    for key, value in step.__dict__.items():
        assert value is dict_before[key], f"module attribute {key!r} was rebound"
        assert not isinstance(value, torch.Tensor), f"tensor attribute {key!r} on the module"
    assert list(step.buffers()) == buffers_before == []
    assert list(step.parameters()) == params_before == []
    assert step._buffers == {} and step._parameters == {}
    assert list(step.state_dict().keys()) == []


# ---------------------------------------------------------------------------------------------- conservation


def test_total_mass_constant_over_dam_break_steps(dam_break_8) -> None:
    scene = dam_break_8
    integrator = integrator_from_name("symplectic-euler", build_step(scene))
    state = scene.state
    mass0 = float(state.mass.sum())
    n_fluid0 = int(state.is_fluid.sum())
    wall = state.is_wall
    wall_position0 = state.position[wall].clone()
    for _ in range(20):
        state = integrator(state, _pairs(scene, state), 3e-4).state
        assert float(state.mass.sum()) == mass0  # exactly: EISPH never changes the particle masses
        assert state.num_particles == scene.state.num_particles
        assert int(state.is_fluid.sum()) == n_fluid0
        assert bool(torch.isfinite(state.position).all() and torch.isfinite(state.velocity).all())
    assert float((state.position - scene.state.position).abs().max()) > 0.0  # the column did move
    assert torch.equal(state.position[wall], wall_position0)  # walls are not advanced
    assert abs(state.time - 20 * 3e-4) < 1e-15


@pytest.mark.parametrize("form", ["cleary", "morris", "normalised"])
@pytest.mark.parametrize("name", INTEGRATOR_NAMES)
def test_momentum_conserved_in_periodic_box(name: str, form: str) -> None:
    """Pressure and viscous pair forces are antisymmetric: sum m u is constant to round-off.

    Taylor–Green start (no walls, periodic box) with jittered positions and random velocities, so the
    pressure and viscous terms are far from any symmetric cancellation of the regular lattice.
    Shifting is off: its Taylor correction of the velocity is not a pair force.
    """
    scene = build_scene(TaylorGreenConfig(resolution=16, shifting=0.0, solver=SolverSettings(viscosity_form=form)))
    g = torch.Generator().manual_seed(7)
    s0 = scene.state
    position = scene.domain.wrap(jitter(s0.position, 0.1 * scene.particle_spacing, g))
    velocity = s0.velocity + 0.1 * torch.randn(s0.velocity.shape, generator=g, dtype=F64)
    state = s0.replace(position=position, velocity=velocity)
    integrator = integrator_from_name(name, build_step(scene))

    momentum0 = (state.mass.unsqueeze(1) * state.velocity).sum(dim=0)
    scale = float((state.mass * state.velocity.norm(dim=1)).sum())
    u0 = state.velocity.clone()
    for _ in range(10):
        state = integrator(state, _pairs(scene, state), 2e-3).state
        momentum = (state.mass.unsqueeze(1) * state.velocity).sum(dim=0)
        assert float((momentum - momentum0).abs().max()) <= 1e-12 * scale
    # not vacuous: the particles' momenta did change by far more than the tolerance
    change = float((state.mass * (state.velocity - u0).norm(dim=1)).sum())
    assert change > 1e-3 * scale
    assert float(state.pressure.abs().max()) > 0.0


def test_cleary_conserves_angular_momentum() -> None:
    """CLEARY viscous and pressure pair forces are central (along r_ij), so a free block of fluid (no walls,
    no body force) keeps sum m x × u; symplectic Euler keeps it exactly, since x^{n+1} - x^n is parallel
    to u^{n+1}. MORRIS (pair force along u_ij) does not: measured drift 3e-5 of sum m |x| |u|."""
    dx = 0.1
    g = torch.Generator().manual_seed(0)
    x = jitter(lattice_block([0.0, 0.0], [1.0, 1.0], dx, dtype=F64), 0.1 * dx, g) - 0.5
    u = 0.1 * torch.randn(x.shape, generator=g, dtype=F64)
    kernel = kernel_from_name("wendland_c2", 1.3 * dx, 2)

    def angular(s: ParticleState) -> float:
        return float((s.mass * (s.position[:, 0] * s.velocity[:, 1] - s.position[:, 1] * s.velocity[:, 0])).sum())

    drift = {}
    for form in ("cleary", "morris"):
        state = ParticleState.create(x, mass=1000.0 * dx * dx, density=1000.0, velocity=u)
        step = EISPHStep(EISPHConfig(viscosity=1e-2, viscosity_form=form), kernel)
        scale = float((state.mass * state.position.norm(dim=1) * state.velocity.norm(dim=1)).sum())
        l0, worst = angular(state), 0.0
        for _ in range(10):
            state = step(state, find_pairs(state.position, cutoff=kernel.support_radius), 1e-3).state
            worst = max(worst, abs(angular(state) - l0) / scale)
        assert float(state.pressure.abs().max()) > 0.0
        drift[form] = worst
    assert drift["cleary"] < 1e-13
    assert drift["morris"] > 1e-7


# ---------------------------------------------------------------------------------------------- operators


def _quadratic_lattice_factor(form: ViscosityForm, h_over_dx: float, eta_sq_ratio: float) -> float:
    """The lattice sum of the viscous Laplacian: ∇²(y²/2) = 1 at the interior of a regular lattice."""
    dx = 1.0 / 20
    x = lattice_block([0.0, 0.0], [1.0, 1.0], dx, dtype=F64)
    kernel = kernel_from_name("wendland_c2", h_over_dx * dx, 2)
    h = kernel.smoothing_length
    pairs = find_pairs(x, cutoff=kernel.support_radius)
    geometry = pair_geometry(pairs, kernel, eta_sq=eta_sq_ratio * h * h)
    u = torch.stack([0.5 * (x[:, 1] - 0.5) ** 2, torch.zeros_like(x[:, 0])], dim=1)
    volume = torch.full((x.shape[0],), dx * dx, dtype=F64)
    a = viscous_acceleration(u, u, volume, geometry, viscosity=1.0, form=form)
    centre = (x - 0.5).abs().max(dim=1).values < 0.15
    return float(a[centre, 0].mean())


@pytest.mark.parametrize("form, factor", [(ViscosityForm.CLEARY, 0.96), (ViscosityForm.MORRIS, 0.999)])
def test_viscous_lattice_factor_matches_design(form: ViscosityForm, factor: float) -> None:
    """The design's lattice check (no eta clip): CLEARY ≈ 0.96, MORRIS ≈ 0.999 at h/dx = 2 in 2D."""
    assert _quadratic_lattice_factor(form, 2.0, 0.0) == pytest.approx(factor, abs=0.003)


# Tolerances of the sine test, relative to the amplitude nu (2 pi)^2.
#  * lattice factor (test above, eta = 0): CLEARY 0.959 (4.1 % low), MORRIS 0.9992 (0.1 %);
#  * kernel smoothing of the mode: the SPH Laplacian of sin(k y) is -k^2 (1 - c (k h)^2 + ...);
#    at 32 x 32, h = 2 dx, k h = 0.39 and the measured extra deficit is 1.1 % (it falls 4x at 64 x 64,
#    test below), so the Morris sine error is 1.15 % and the 1 % of the brief is not reachable at
#    this resolution whatever the implementation: the bound is 1.5 %;
#  * the solver's clip eta^2 = 0.01 h^2 weights the nearest neighbours (r = dx = h/2) by
#    r^2 / (r^2 + eta^2) = 0.96: with it the factors drop to CLEARY 0.948, MORRIS 0.985.
SINE_TOLERANCE = {  # (eta_sq_ratio, form): max |a - exact| / amplitude allowed  (measured)
    (0.0, ViscosityForm.CLEARY): 0.06,    # 0.048
    (0.0, ViscosityForm.MORRIS): 0.015,   # 0.0115
    (0.01, ViscosityForm.CLEARY): 0.07,   # 0.059
    (0.01, ViscosityForm.MORRIS): 0.03,   # 0.026
}


@pytest.mark.parametrize("eta_sq_ratio, form", list(SINE_TOLERANCE), ids=lambda v: str(v))
def test_viscous_acceleration_against_analytic_laplacian(eta_sq_ratio: float, form: ViscosityForm) -> None:
    """u = (sin 2πy, 0) (divergence free) on a periodic 32 x 32 lattice: nu ∇²u = -nu (2π)² sin 2πy."""
    x, kernel, pairs, volume = _periodic_lattice(32, 2.0)
    h = kernel.smoothing_length
    geometry = pair_geometry(pairs, kernel, eta_sq=eta_sq_ratio * h * h)
    nu = 0.3
    u = torch.stack([torch.sin(TWO_PI * x[:, 1]), torch.zeros_like(x[:, 0])], dim=1)
    a = viscous_acceleration(u, u, volume, geometry, viscosity=nu, form=form)
    amplitude = nu * TWO_PI**2
    exact = -amplitude * torch.sin(TWO_PI * x[:, 1])
    error = float((a[:, 0] - exact).abs().max()) / amplitude
    assert error < SINE_TOLERANCE[(eta_sq_ratio, form)]
    assert float(a[:, 1].abs().max()) < 1e-12 * amplitude  # shear flow: no cross-stream acceleration
    # the operator is an underestimate (lattice factor < 1), never an overshoot
    ratio = float((a[:, 0] @ exact) / (exact @ exact))
    assert 0.9 < ratio < 1.0


def test_viscous_sine_residual_is_kernel_smoothing_error() -> None:
    """Morris at eta = 0: the sine deficit beyond the lattice factor falls ~4x from 32² to 64² (O((kh)²))."""
    deficits = []
    for n in (32, 64):
        x, kernel, pairs, volume = _periodic_lattice(n, 2.0)
        geometry = pair_geometry(pairs, kernel, eta_sq=0.0)
        u = torch.stack([torch.sin(TWO_PI * x[:, 1]), torch.zeros_like(x[:, 0])], dim=1)
        a = viscous_acceleration(u, u, volume, geometry, viscosity=1.0, form=ViscosityForm.MORRIS)
        exact = -(TWO_PI**2) * torch.sin(TWO_PI * x[:, 1])
        deficits.append(1.0 - float((a[:, 0] @ exact) / (exact @ exact)))
    assert deficits[1] < 0.005
    assert 3.0 < deficits[0] / deficits[1] < 5.0


def test_position_divergence_on_periodic_lattice() -> None:
    """∇·r = d = 2 up to the lattice error of the kernel gradient sum (0.1 % at h = 2 dx, 2.6 % at 1.3 dx)."""
    for h_over_dx, tol in ((2.0, 0.005), (1.3, 0.03)):
        x, kernel, pairs, volume = _periodic_lattice(32, h_over_dx)
        geometry = pair_geometry(pairs, kernel, eta_sq=0.01 * kernel.smoothing_length**2)
        _, div_r = velocity_and_position_divergence(torch.zeros_like(x), volume, geometry)
        assert float((div_r - 2.0).abs().max()) < tol * 2.0, h_over_dx
        # a perfect lattice: every particle sees the same neighbourhood
        assert float(div_r.max() - div_r.min()) < 1e-12


def test_velocity_divergence_on_periodic_lattice() -> None:
    """∇·u of u = (sin 2πx, 0) is 2π cos 2πx; measured 2.2 % (of 2π) at 32 x 32, h = 2 dx: bound 3 %."""
    x, kernel, pairs, volume = _periodic_lattice(32, 2.0)
    geometry = pair_geometry(pairs, kernel, eta_sq=0.01 * kernel.smoothing_length**2)
    u = torch.stack([torch.sin(TWO_PI * x[:, 0]), torch.zeros_like(x[:, 0])], dim=1)
    div_u, div_r = velocity_and_position_divergence(u, volume, geometry)
    exact = TWO_PI * torch.cos(TWO_PI * x[:, 0])
    assert float((div_u - exact).abs().max()) < 0.03 * TWO_PI
    # a divergence-free field gives zero
    u_shear = torch.stack([torch.sin(TWO_PI * x[:, 1]), torch.zeros_like(x[:, 0])], dim=1)
    div_shear, _ = velocity_and_position_divergence(u_shear, volume, geometry)
    assert float(div_shear.abs().max()) < 1e-12


# ---------------------------------------------------------------------------------------------- pressure


def _strip_lattice():
    """A 20 x 10 lattice on [0, 2] x [0, 1], periodic in y, closed in x; h = 1.3 dx."""
    dx = 0.1
    x = lattice_block([0.0, 0.0], [2.0, 1.0], dx, dtype=F64)
    kernel = kernel_from_name("wendland_c2", 1.3 * dx, 2)
    domain = Domain((0.0, 0.0), (2.0, 1.0), (False, True))
    pairs = find_pairs(x, cutoff=kernel.support_radius, domain=domain)
    geometry = pair_geometry(pairs, kernel, eta_sq=0.01 * kernel.smoothing_length**2)
    rho0 = 1000.0
    mass = torch.full((x.shape[0],), rho0 * dx * dx, dtype=F64)
    interior = (x[:, 0] > 3 * dx) & (x[:, 0] < 2.0 - 3 * dx)  # full support inside the strip
    return x, geometry, mass, rho0, interior, pairs


def test_explicit_pressure_linear_field_is_a_fixed_point() -> None:
    """With rho* = rho0 the source vanishes and one Jacobi sweep reproduces any linear pressure."""
    x, geometry, mass, rho0, interior, _ = _strip_lattice()
    rho_star = torch.full_like(mass, rho0)
    # p = a + b x (a slope along y would not be periodic on the y-periodic strip), and a constant
    for field in (3.0e3 + 5.0e2 * x[:, 0], torch.full_like(mass, 1234.5)):
        out = explicit_pressure(field, rho_star, mass, geometry, rest_density=rho0, dt=1e-3)
        assert float((out - field)[interior].abs().max()) < 1e-10 * float(field.abs().max())


def test_explicit_pressure_rises_at_a_compressed_particle() -> None:
    x, geometry, mass, rho0, interior, pairs = _strip_lattice()
    p = 3.0e3 + 5.0e2 * x[:, 0]
    i0 = int((x - torch.tensor([1.05, 0.55], dtype=F64)).norm(dim=1).argmin())
    neighbours = pairs.sender[pairs.receiver == i0]
    for delta, sign in ((+0.5, +1.0), (-0.5, -1.0)):
        rho_star = torch.full_like(mass, rho0)
        rho_star[i0] = rho0 + delta  # compressed (rho* > rho0) or expanded
        out = explicit_pressure(p, rho_star, mass, geometry, rest_density=rho0, dt=1e-3)
        neighbour_mean = float(p[neighbours].mean())
        assert sign * (float(out[i0]) - neighbour_mean) > 0.0
        assert sign * (float(out[i0]) - float(p[i0])) > 0.0
        # a point source: the other particles' sweeps read only p^n and rho* of their own
        others = interior.clone()
        others[i0] = False
        others[neighbours] = False
        assert float((out - p)[others].abs().max()) < 1e-8


def _poisson_inputs(sweeps: int):
    """A periodic 12 x 12 lattice with a zero-mean density error: the stage and the dense system."""
    from torchsph.eisph.stages import ExplicitPressure, PressureInputs
    from torchsph.eisph.pressure import poisson_system

    x, kernel, pairs, volume = _periodic_lattice(12, 1.3)
    rho0, dt = 1000.0, 1e-3
    n = x.shape[0]
    mass = volume * rho0
    g = torch.Generator().manual_seed(3)
    rho_star = rho0 + torch.randn(n, generator=g, dtype=F64)
    rho_star = rho_star - rho_star.mean() + rho0  # a consistent (zero-mean) source on a periodic box
    geometry = pair_geometry(pairs, kernel, eta_sq=0.01 * kernel.smoothing_length**2)
    state = ParticleState.create(x, mass=float(mass[0]), density=rho0)
    cfg = EISPHConfig(free_surface=False, pressure_sweeps=sweeps)
    zeros = torch.zeros(n, dtype=F64)
    inputs = PressureInputs(state=state, geometry=geometry, previous_pressure=zeros, density_star=rho_star,
                            velocity_divergence=zeros, position_divergence=zeros + 2.0, rest_density=rho0, dt=dt)
    system = poisson_system(rho_star, mass, geometry, rest_density=rho0, dt=dt)
    return ExplicitPressure(cfg), inputs, system


def _poisson_residual(system, p: torch.Tensor) -> float:
    """max |B_i - sum_j A_ij (p_i - p_j)| / max |B|."""
    pairs = system.pairs
    lhs = torch.zeros_like(p).index_add(0, pairs.receiver, system.a_ij * (p[pairs.receiver] - p[pairs.sender]))
    return float((system.source - lhs).abs().max() / system.source.abs().max())


def test_pressure_sweeps_converge_to_the_solution_of_the_poisson_equation() -> None:
    """k Jacobi sweeps on one system: the residual falls with k, and many sweeps give the dense solve."""
    residuals = []
    for k in (1, 2, 4, 8, 32):
        stage, inputs, system = _poisson_inputs(k)
        residuals.append(_poisson_residual(system, stage(inputs)))
    assert all(later < earlier for earlier, later in zip(residuals, residuals[1:])), residuals
    stage, inputs, system = _poisson_inputs(600)
    p = stage(inputs)
    pairs, n = system.pairs, p.shape[0]
    laplacian = torch.zeros(n, n, dtype=F64)
    laplacian.index_put_((pairs.receiver, pairs.sender), -system.a_ij, accumulate=True)
    laplacian.diagonal().add_(system.a_sum)
    # the mean is pinned (background pressure 0): add the constraint sum_i p_i = 0 as one more row
    rows = torch.cat([laplacian, torch.ones(1, n, dtype=F64)])
    exact = torch.linalg.lstsq(rows, torch.cat([system.source, torch.zeros(1, dtype=F64)]).unsqueeze(1)).solution[:, 0]
    assert _poisson_residual(system, exact) < 1e-10
    assert float((p - exact).abs().max() / exact.abs().max()) < 1e-6


def test_one_pressure_sweep_is_the_explicit_pressure() -> None:
    stage, inputs, system = _poisson_inputs(1)
    swept = explicit_pressure(inputs.previous_pressure, inputs.density_star, inputs.state.mass, inputs.geometry,
                              rest_density=inputs.rest_density, dt=inputs.dt)
    torch.testing.assert_close(stage(inputs), swept - swept.mean(), rtol=0, atol=1e-9 * float(swept.abs().max()))


def test_free_surface_of_a_fluid_block() -> None:
    """A 10 x 10 block without walls: the top row is on the free surface (p = 0), the interior is not."""
    dx = 0.1
    x = lattice_block([0.0, 0.0], [1.0, 1.0], dx, dtype=F64)
    state = ParticleState.create(x, mass=1000.0 * dx * dx, density=1000.0,
                                 pressure=1000.0 * 9.81 * (1.0 - x[:, 1]))
    kernel = kernel_from_name("wendland_c2", 1.3 * dx, 2)
    step = EISPHStep(EISPHConfig(), kernel, body_force=(0.0, -9.81))
    acc = step.acceleration(state, find_pairs(x, cutoff=kernel.support_radius), 1e-3)
    surface = acc.fields.free_surface
    top = x[:, 1] > 1.0 - dx
    interior = ((x > 2 * dx) & (x < 1.0 - 2 * dx)).all(dim=1)
    assert bool(surface[top].all())
    assert not bool(surface[interior].any())
    assert bool((acc.pressure[top] == 0).all())  # Dirichlet p = 0 on the surface
    assert float(acc.fields.position_divergence[top].max()) < 1.5
    assert float(acc.fields.position_divergence[interior].min()) > 1.9


def test_hydrostatic_start_is_nearly_at_rest() -> None:
    """One step of the dam break from the hydrostatic pressure: the interior barely accelerates.

    Away from the column faces and the surface (3 dx) the hydrostatic gradient should balance g
    exactly; what is left is the gradient-consistency error of the symmetric SPH pressure gradient at
    h = 1.3 dx (the lattice sum -sum V_j r_ij ∇W_ij is 1.95, not 2, per axis pair; see the
    ∇·r test) plus the one-sweep pressure update. Measured: 0.027 g at resolution 10; bound 0.1 g.
    One sweep, alpha = 0.1 (the old default): more sweeps carry the free faces' p = 0 further into
    the column within the step (the collapse's own pressure field, not an error).
    """
    scene = build_scene(DamBreakConfig(resolution=10, solver=SolverSettings(artificial_viscosity=0.1)))
    state = scene.state
    dx = scene.particle_spacing
    dt = 1e-4
    result = build_step(scene)(state, _pairs(scene, state), dt)
    a = (result.state.velocity - state.velocity) / dt
    x = state.position
    width, height = scene.config.column_width, scene.config.height
    interior = state.is_fluid & (x[:, 0] > 3 * dx) & (x[:, 0] < width - 3 * dx) \
        & (x[:, 1] > 3 * dx) & (x[:, 1] < height - 3 * dx)
    assert int(interior.sum()) >= 40
    g = scene.config.gravity
    assert float(a[interior].norm(dim=1).max()) < 0.1 * g
    # and the same through acceleration(): du/dt is what the step applied
    acc = build_step(scene).acceleration(state, _pairs(scene, state), dt)
    assert torch.allclose(acc.du_dt[interior], a[interior], rtol=1e-9, atol=1e-9 * g)


# ---------------------------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "field, value",
    [
        ("rest_density", 0.0),
        ("rest_density", -1.0),
        ("rest_density", math.inf),
        ("viscosity", -1e-6),
        ("viscosity", math.nan),
        ("eta_sq_ratio", 0.0),
        ("eta_sq_ratio", 1.0),
        ("eta_sq_ratio", -0.01),
        ("pressure_relaxation", 0.0),
        ("pressure_relaxation", 1.5),
        ("free_surface_threshold", 0.0),
        ("free_surface_threshold", 3.0),
        ("background_pressure", math.inf),
        ("pressure_sweeps", 0),
        ("pressure_sweeps", 2.0),
        ("pressure_sweeps", True),
    ],
)
def test_config_validation_names_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=rf"EISPHConfig\.{field}"):
        EISPHConfig(**{field: value})


def test_free_surface_threshold_must_be_below_dimension() -> None:
    cfg = EISPHConfig(free_surface_threshold=2.5)  # fine in 3D
    assert cfg.surface_threshold(3) == 2.5
    with pytest.raises(ValueError, match="free_surface_threshold"):
        cfg.surface_threshold(2)
    # and the step refuses it in 2D
    dx = 0.1
    x = lattice_block([0.0, 0.0], [0.5, 0.5], dx, dtype=F64)
    kernel = kernel_from_name("wendland_c2", 1.3 * dx, 2)
    state = ParticleState.create(x, mass=1000.0 * dx * dx, density=1000.0)
    with pytest.raises(ValueError, match="free_surface_threshold"):
        EISPHStep(cfg, kernel)(state, find_pairs(x, cutoff=kernel.support_radius), 1e-3)
    assert EISPHConfig().surface_threshold(2) == 1.5 and EISPHConfig().surface_threshold(3) == 2.4


def test_config_coerces_enum_strings() -> None:
    cfg = EISPHConfig(viscosity_form="morris", wall_slip="free-slip")
    assert cfg.viscosity_form is ViscosityForm.MORRIS
    with pytest.raises(ValueError):
        EISPHConfig(viscosity_form="nope")


# ---------------------------------------------------------------------------------------------- hooks, dtype


def test_forward_hooks_fire_with_step_result(dam_break_8) -> None:
    scene = dam_break_8
    pairs = _pairs(scene, scene.state)
    seen: list[tuple] = []

    def hook(name):
        return lambda module, inputs, output: seen.append((name, module, inputs, output))

    step = build_step(scene)
    handle = step.register_forward_hook(hook("step"))
    try:
        out = step(scene.state, pairs, 1e-4)
    finally:
        handle.remove()
    assert len(seen) == 1
    name, module, inputs, output = seen[0]
    assert module is step and output is out and isinstance(output, StepResult)
    assert inputs[0] is scene.state and inputs[1] is pairs

    for integrator_name in INTEGRATOR_NAMES:
        seen.clear()
        integrator = integrator_from_name(integrator_name, build_step(scene))
        assert isinstance(integrator, Integrator)
        handle = integrator.register_forward_hook(hook(integrator_name))
        try:
            out = integrator(scene.state, pairs, 1e-4)
        finally:
            handle.remove()
        fired = [s for s in seen if s[0] == integrator_name]
        assert len(fired) == 1, integrator_name
        assert fired[0][3] is out and isinstance(out, StepResult)
        assert isinstance(out.state, ParticleState) and out.dt == 1e-4


@pytest.mark.parametrize("name", INTEGRATOR_NAMES)
def test_float32_state_gives_float32_results(dam_break_8, name: str) -> None:
    scene = dam_break_8
    state = scene.state.to(dtype=F32)
    pairs = find_pairs(state.position, cutoff=scene.kernel.support_radius)
    result = integrator_from_name(name, build_step(scene))(state, pairs, 1e-4)
    for field in ("position", "velocity", "mass", "density", "pressure"):
        value = getattr(result.state, field)
        assert value.dtype == F32, field
        assert bool(torch.isfinite(value).all()), field
    for field in ("kind", "particle_id"):
        assert getattr(result.state, field).dtype == torch.int64, field
    for field in ("velocity_star", "density_star", "velocity_divergence", "position_divergence",
                  "non_pressure_acceleration", "pressure_acceleration"):
        assert getattr(result.fields, field).dtype == F32, field
    assert result.fields.free_surface.dtype == torch.bool
    # float32 agrees with float64 to single precision
    ref = integrator_from_name(name, build_step(scene))(scene.state, _pairs(scene, scene.state), 1e-4)
    scale = float(ref.state.velocity.abs().max())
    assert float((result.state.velocity.double() - ref.state.velocity).abs().max()) < 1e-3 * scale


# ---------------------------------------------------------------------------------------------- wall pairs


def test_the_default_step_reads_no_wall_wall_pair(dam_break_8) -> None:
    """Leaving the pairs between two wall particles out changes no fluid value, bitwise, nor a wall's
    pressure, velocity or density: the default stages never read them (``reads_wall_pairs``)."""
    from torchsph.neighbours.verlet import build_verlet_list

    scene = dam_break_8
    step = build_step(scene)
    assert not step.reads_wall_pairs
    state = scene.state
    # A state that moved: a few steps of the dam break, so that pressures and velocities are not trivial.
    pairs = _pairs(scene, state)
    for _ in range(5):
        state = step(state, pairs, 2e-4).state
    support = scene.kernel.support_radius
    full = build_verlet_list(state.position, cutoff=support, skin=0.0)
    kept = build_verlet_list(state.position, cutoff=support, skin=0.0, passive=~state.is_fluid)
    assert kept.pairs.num_pairs < full.pairs.num_pairs
    a = step(state, full.pairs, 2e-4)
    b = step(state, kept.pairs, 2e-4)
    for name in ("position", "velocity", "pressure", "density"):
        assert torch.equal(getattr(a.state, name), getattr(b.state, name)), name
    fluid = state.is_fluid
    for name in ("velocity_divergence", "position_divergence", "density_star"):
        assert torch.equal(getattr(a.fields, name)[fluid], getattr(b.fields, name)[fluid]), name
    # Steps that may read wall-wall pairs say so.
    normalised = step.replace(config=dataclasses.replace(step.config, viscosity_form=ViscosityForm.NORMALISED))
    assert normalised.reads_wall_pairs
    assert step.replace(learned_acceleration=torch.nn.Identity()).reads_wall_pairs
    assert step.replace(pressure_stage=lambda inputs: inputs.previous_pressure).reads_wall_pairs


def test_faded_sweeps_equal_the_general_sweep_loop() -> None:
    """With only the free-surface fade after each sweep the stage folds the update, the fade and the
    walls' pressure into one selection per sweep: the pressures of the general loop (forced here by a
    clamp that never acts), bitwise, on a dam break with walls, a free surface and a pressure field."""
    from torchsph.eisph.stages import ExplicitPressure

    scene = build_scene(DamBreakConfig(resolution=10))
    step = build_step(scene)
    state = scene.state
    fluid = state.is_fluid
    g = torch.Generator().manual_seed(5)
    state = state.replace(pressure=torch.where(fluid, 500.0 * torch.rand(state.num_particles, generator=g,
                                                                         dtype=F64), 0.0),
                          position=torch.where(fluid.unsqueeze(1), jitter(state.position, 0.02 * scene.kernel.smoothing_length, torch.Generator().manual_seed(2)),
                                               state.position))
    pairs = _pairs(scene, state)
    captured = []
    hook = step.pressure.register_forward_hook(lambda module, args, out: captured.append(args[0]))
    step.acceleration(state, pairs, 1e-3)
    hook.remove()
    inputs = captured[0]
    folded = ExplicitPressure(step.config)(inputs)
    general = ExplicitPressure(dataclasses.replace(step.config, min_pressure=-1e300))(inputs)
    assert step.config.free_surface and step.config.pressure_sweeps > 1
    assert bool((folded != 0).any()) and bool((inputs.position_divergence < 1.5).any())  # a surface, a field
    assert torch.equal(folded, general)
