"""Learning hooks of the step: forward hooks on every stage, a learned acceleration, a pluggable
pressure stage, and the frame-unit wrappers (LagrangeBench's "dt = 1 per frame")."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from torchsph.cases import build_scene
from torchsph.cases.taylor_green import TaylorGreenConfig
from torchsph.eisph import EISPHStep, ExplicitPressure, PressureInputs
from torchsph.eisph.particle_walls import WallState
from torchsph.integrate.integrators import integrator_from_name
from torchsph.integrate.setup import build_step
from torchsph.learning import FrameStep, FrameUnits, PerFrameAcceleration, rebuild_pairs, rollout
from torchsph.loader.kinematics import rollout_accelerations
from torchsph.neighbours import NeighbourPairs, find_pairs
from torchsph.particles import ParticleState

F64 = torch.float64
STAGES = ("walls", "non_pressure", "learned_acceleration", "pressure", "pressure_gradient")


class ConstantAcceleration(nn.Module):
    """A learned uniform acceleration ``scale * theta`` [m/s^2] (the parameter is O(1))."""

    def __init__(self, dim: int, scale: float = 1.0) -> None:
        super().__init__()
        self.theta = nn.Parameter(torch.zeros(dim, dtype=F64))
        self.scale = scale
        self.calls = 0

    def forward(self, state: ParticleState, pairs: NeighbourPairs) -> torch.Tensor:
        self.calls += 1
        return (self.scale * self.theta).to(state.position).expand_as(state.position)


class Zeros(nn.Module):
    """Zeros, after checking what the hook receives: the state and pairs at its positions."""

    def forward(self, state: ParticleState, pairs: NeighbourPairs) -> torch.Tensor:
        r_ij = state.position[pairs.receiver] - state.position[pairs.sender]
        assert torch.equal(pairs.r_ij, r_ij)
        return torch.zeros_like(state.position)


def _bits(t: torch.Tensor) -> torch.Tensor:
    return t.view(torch.int64) if t.dtype == F64 else t


# ------------------------------------------------------------------------------------------ forward hooks


def test_forward_hook_fires_on_every_stage(tiny) -> None:
    step = tiny.step.replace(learned_acceleration=ConstantAcceleration(2))
    pairs = find_pairs(tiny.state.position, cutoff=step.support_radius)
    seen: dict[str, list] = {name: [] for name in STAGES}
    handles = [getattr(step, name).register_forward_hook(
        lambda module, inputs, output, name=name: seen[name].append(output)) for name in STAGES]
    try:
        acc = step.acceleration(tiny.state, pairs, tiny.dt)
    finally:
        for handle in handles:
            handle.remove()
    assert all(len(outputs) == 1 for outputs in seen.values()), {k: len(v) for k, v in seen.items()}
    fluid, wall = tiny.state.is_fluid, ~tiny.state.is_fluid
    assert isinstance(seen["walls"][0], WallState)
    assert torch.equal(seen["walls"][0].pressure[wall], acc.pressure[wall])
    assert torch.equal(seen["non_pressure"][0][fluid] + seen["learned_acceleration"][0][fluid],
                       acc.fields.non_pressure_acceleration[fluid])
    assert torch.equal(seen["pressure"][0][fluid], acc.pressure[fluid])
    assert torch.equal(seen["pressure_gradient"][0][fluid], acc.fields.pressure_acceleration[fluid])


def test_a_forward_hook_can_replace_a_stage_output(tiny) -> None:
    pairs = find_pairs(tiny.state.position, cutoff=tiny.step.support_radius)
    handle = tiny.step.pressure_gradient.register_forward_hook(lambda m, i, out: torch.zeros_like(out))
    try:
        acc = tiny.step.acceleration(tiny.state, pairs, tiny.dt)
    finally:
        handle.remove()
    assert float(acc.fields.pressure_acceleration.abs().max()) == 0.0
    assert torch.equal(acc.du_dt, acc.fields.non_pressure_acceleration)


# ------------------------------------------------------------------------------------------ learned acceleration


@pytest.mark.parametrize("integrator", ["symplectic-euler", "rk4"])
def test_zero_learned_acceleration_is_bit_identical(tiny, integrator: str) -> None:
    with_zeros = tiny.step.replace(learned_acceleration=Zeros())
    plain = rollout(integrator_from_name(integrator, tiny.step), tiny.state, 3, dt=tiny.dt).state
    hooked = rollout(integrator_from_name(integrator, with_zeros), tiny.state, 3, dt=tiny.dt).state
    for name in ("position", "velocity", "pressure", "density"):
        assert torch.equal(_bits(getattr(hooked, name)), _bits(getattr(plain, name))), name


def test_learned_acceleration_acts_on_the_fluid_only(tiny) -> None:
    learned = ConstantAcceleration(2)
    with torch.no_grad():
        learned.theta.copy_(torch.tensor([3.0, 0.0], dtype=F64))
    pairs = find_pairs(tiny.state.position, cutoff=tiny.step.support_radius)
    base = tiny.step.acceleration(tiny.state, pairs, tiny.dt)
    acc = tiny.step.replace(learned_acceleration=learned).acceleration(tiny.state, pairs, tiny.dt)
    fluid = tiny.state.is_fluid
    difference = acc.fields.non_pressure_acceleration - base.fields.non_pressure_acceleration
    torch.testing.assert_close(difference[fluid], torch.tensor([3.0, 0.0], dtype=F64).expand(int(fluid.sum()), 2))
    assert float(difference[~fluid].detach().abs().max()) == 0.0


def test_training_recovers_a_missing_body_force() -> None:
    # Solver-in-the-loop on a periodic box: the fine solver has a body force the coarse one lacks;
    # a learned uniform acceleration trained on 4-step rollouts recovers it. The box has no walls,
    # so the correction can represent the missing force exactly.
    scene = build_scene(TaylorGreenConfig(resolution=8, shifting=0.0))
    force = torch.tensor([2.0, -1.0], dtype=F64)  # [m/s^2]
    fine = build_step(scene).replace(body_force=force.tolist())
    learned = ConstantAcceleration(2, scale=2.0)
    coarse = build_step(scene).replace(learned_acceleration=learned)
    pairs_fn = rebuild_pairs(scene.kernel.support_radius, domain=scene.domain)
    dt, steps = 2e-3, 4
    observe = lambda s: s.position  # noqa: E731
    with torch.no_grad():
        target = rollout(fine, scene.state, steps, dt=dt, pairs_fn=pairs_fn, observe=observe).observations
    scale = (0.5 * steps * dt * dt * float(force.norm())) ** 2  # squared displacement due to the force

    def loss_fn() -> torch.Tensor:
        out = rollout(coarse, scene.state, steps, dt=dt, pairs_fn=pairs_fn, observe=observe, checkpoint_every=2)
        error = scene.domain.minimum_image((out.observations - target).reshape(-1, 2))
        return error.square().sum(dim=1).mean() / scale

    # Plain gradient descent: the loss is nearly quadratic in the force.
    optimiser = torch.optim.SGD(learned.parameters(), lr=0.02)
    losses = []
    for _ in range(25):
        optimiser.zero_grad()
        loss = loss_fn()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    assert all(b < a for a, b in zip(losses, losses[1:]))
    assert losses[-1] < 1e-6 * losses[0]
    torch.testing.assert_close((learned.scale * learned.theta).detach(), force, rtol=0.0, atol=1e-3)


# ------------------------------------------------------------------------------------------ pressure stage


class ScaledPressure(nn.Module):
    """The explicit pressure times a learnable factor (initially 1)."""

    def __init__(self, config) -> None:
        super().__init__()
        self.inner = ExplicitPressure(config)
        self.factor = nn.Parameter(torch.ones((), dtype=F64))
        self.seen: list[PressureInputs] = []

    def forward(self, inputs: PressureInputs) -> torch.Tensor:
        self.seen.append(inputs)
        return self.factor * self.inner(inputs)


def test_pluggable_pressure_stage(tiny) -> None:
    stage = ScaledPressure(tiny.step.config)
    step = tiny.step.replace(pressure_stage=stage)
    assert any(name == "pressure.factor" for name, _ in step.named_parameters())
    pairs = find_pairs(tiny.state.position, cutoff=step.support_radius)
    reference = tiny.step(tiny.state, pairs, tiny.dt).state
    result = step(tiny.state, pairs, tiny.dt).state
    assert torch.equal(result.position, reference.position) and torch.equal(result.pressure, reference.pressure)
    inputs = stage.seen[-1]
    assert inputs.dt == tiny.dt and inputs.rest_density == tiny.step.config.rest_density
    assert inputs.previous_pressure.shape == inputs.position_divergence.shape == (tiny.state.num_particles,)
    result.velocity[result.is_fluid].square().sum().backward()
    assert stage.factor.grad is not None and float(stage.factor.grad.abs()) > 0


def test_a_plain_callable_pressure_stage(tiny) -> None:
    # Zero pressure in the fluid: the only pressure force left comes from the walls' p_w.
    step = tiny.step.replace(pressure_stage=lambda inputs: torch.zeros_like(inputs.previous_pressure))
    pairs = find_pairs(tiny.state.position, cutoff=step.support_radius)
    acc = step.acceleration(tiny.state, pairs, tiny.dt)
    assert float(acc.pressure[tiny.state.is_fluid].abs().max()) == 0.0
    assert float(acc.pressure[~tiny.state.is_fluid].abs().max()) > 0.0


def test_replace_rejects_unknown_fields(tiny) -> None:
    with pytest.raises(ValueError, match="unknown EISPHStep field"):
        tiny.step.replace(viscosity=1.0)
    assert isinstance(tiny.step.replace(), EISPHStep)


# ------------------------------------------------------------------------------------------ frame units


def test_frame_units_conversions() -> None:
    units = FrameUnits.from_metadata(dt=1e-3, write_every=20)
    assert units.frame_interval == pytest.approx(0.02)
    v = torch.tensor([[1.0, -2.0]], dtype=F64)
    torch.testing.assert_close(units.velocity_to_si(units.velocity_to_frame(v)), v)
    torch.testing.assert_close(units.acceleration_to_frame(v), v * 4e-4)
    torch.testing.assert_close(units.acceleration_to_si(units.acceleration_to_frame(v)), v)
    with pytest.raises(ValueError, match="frame_interval"):
        FrameUnits(0.0)


def test_per_frame_acceleration_is_the_si_acceleration(tiny) -> None:
    units = FrameUnits(5 * tiny.dt)
    si = ConstantAcceleration(2)
    with torch.no_grad():
        si.theta.copy_(torch.tensor([1.5, -0.5], dtype=F64))

    class PerFrame(nn.Module):
        def forward(self, state, pairs):
            return units.acceleration_to_frame(si(state, pairs))

    pairs = find_pairs(tiny.state.position, cutoff=tiny.step.support_radius)
    a = tiny.step.replace(learned_acceleration=si)(tiny.state, pairs, tiny.dt).state
    b = tiny.step.replace(learned_acceleration=PerFrameAcceleration(PerFrame(), units))(tiny.state, pairs,
                                                                                         tiny.dt).state
    torch.testing.assert_close(b.position, a.position, rtol=1e-14, atol=1e-15)
    torch.testing.assert_close(b.velocity, a.velocity, rtol=1e-12, atol=1e-13)


class FreeFall(nn.Module):
    """A "learned" model that knows gravity: a_t = g Δt_f^2 [m/frame^2]."""

    def __init__(self, units: FrameUnits) -> None:
        super().__init__()
        self.a = units.acceleration_to_frame(torch.tensor([0.0, -9.81], dtype=F64))

    def forward(self, state, pairs):
        return self.a.expand_as(state.position)


@pytest.mark.parametrize("predicts", ["acceleration", "velocity"])
def test_frame_step_matches_lagrangebench_integration(tiny, predicts: str) -> None:
    units = FrameUnits.from_metadata(dt=tiny.dt, write_every=10)
    model = FreeFall(units)
    if predicts == "velocity":
        class NextVelocity(nn.Module):
            def forward(self, state, pairs):
                return state.velocity + model(state, pairs)
        step = FrameStep(NextVelocity(), units, predicts="velocity")
    else:
        step = FrameStep(model, units)
    frames = 4
    out = rollout(step, tiny.state, frames, dt=units.frame_interval, observe=lambda s: s.position,
                  pairs_fn=rebuild_pairs(tiny.step.support_radius))
    # The loader's semi-implicit Euler in frame units, from the history (x_0 - v_0 Δt_f, x_0).
    fluid = tiny.state.is_fluid
    x0 = tiny.state.position[fluid]
    history = torch.stack([x0 - units.velocity_to_frame(tiny.state.velocity[fluid]), x0], dim=1)
    expected = rollout_accelerations(history, model.a.expand(int(fluid.sum()), frames, 2))
    torch.testing.assert_close(out.observations[:, fluid].transpose(0, 1), expected, rtol=0.0, atol=1e-14)
    assert torch.equal(out.observations[-1, ~fluid], tiny.state.position[~fluid])
    assert out.state.time == pytest.approx(tiny.state.time + frames * units.frame_interval)
    with pytest.raises(ValueError, match="one frame"):
        step(tiny.state, find_pairs(tiny.state.position, cutoff=0.01), tiny.dt)
