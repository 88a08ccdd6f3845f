"""``rollout``: checkpointing gives the same gradients, truncated backprop cuts the graph."""

from __future__ import annotations

import pytest
import torch

from torchsph.eisph import PhysicalParameters
from torchsph.integrate.integrators import Heun
from torchsph.learning import detach_state, fixed_pairs, rebuild_pairs, rollout
from torchsph.neighbours import find_pairs

F64 = torch.float64


def _leaves(tiny):
    position = tiny.state.position.clone().requires_grad_()
    velocity = tiny.state.velocity.clone().requires_grad_()
    viscosity = torch.tensor(1e-4, dtype=F64, requires_grad=True)
    return position, velocity, viscosity


def _loss_and_grads(tiny, num_steps: int, *, integrator=None, **options):
    position, velocity, viscosity = _leaves(tiny)
    step = tiny.step.replace(physical_parameters=PhysicalParameters(viscosity=viscosity))
    stepper = step if integrator is None else integrator(step)
    start = tiny.state.replace(position=position, velocity=velocity)
    out = rollout(stepper, start, num_steps, dt=tiny.dt, observe=lambda s: s.position[s.is_fluid], **options)
    # A loss on the whole trajectory and on the end state's velocity and pressure.
    loss = ((out.observations / tiny.spacing) ** 2).sum() + ((out.state.velocity / tiny.speed) ** 2).sum() \
        + ((out.state.pressure / tiny.pressure) ** 2).sum()
    grads = torch.autograd.grad(loss, (position, velocity, viscosity), allow_unused=True)
    return out, loss, grads


@pytest.mark.parametrize("checkpoint_every", [1, 4, 5])
def test_checkpointed_gradients_equal_plain_ones(tiny, checkpoint_every: int) -> None:
    plain, loss, grads = _loss_and_grads(tiny, 12)
    ckpt, loss_c, grads_c = _loss_and_grads(tiny, 12, checkpoint_every=checkpoint_every)
    assert torch.equal(plain.state.position, ckpt.state.position)
    assert torch.equal(plain.observations, ckpt.observations) and plain.observations.shape[0] == 12
    assert torch.equal(loss, loss_c)
    for g, g_c in zip(grads, grads_c):
        torch.testing.assert_close(g_c, g, rtol=0.0, atol=1e-10)
        assert float(g.abs().max()) > 0


def test_checkpointing_a_runge_kutta_integrator(tiny) -> None:
    _, _, grads = _loss_and_grads(tiny, 4, integrator=Heun)
    _, _, grads_c = _loss_and_grads(tiny, 4, integrator=Heun, checkpoint_every=2)
    for g, g_c in zip(grads, grads_c):
        torch.testing.assert_close(g_c, g, rtol=0.0, atol=1e-10)


def _graph_nodes(tensor: torch.Tensor) -> int:
    seen, stack = set(), [tensor.grad_fn]
    while stack:
        node = stack.pop()
        if node is None or id(node) in seen:
            continue
        seen.add(id(node))
        stack.extend(n for n, _ in node.next_functions)
    return len(seen)


def test_checkpointed_forward_records_one_node_per_segment(tiny) -> None:
    # The memory bound rests on this: a checkpointed forward keeps the segments' inputs, not their
    # graphs, so the graph reachable from the result grows with T / k, not with T.
    position, velocity, viscosity = _leaves(tiny)
    step = tiny.step.replace(physical_parameters=PhysicalParameters(viscosity=viscosity))
    start = tiny.state.replace(position=position, velocity=velocity)
    plain = rollout(step, start, 6, dt=tiny.dt).state.position
    ckpt = rollout(step, start, 6, dt=tiny.dt, checkpoint_every=3).state.position
    assert _graph_nodes(plain) > 100
    # two segment nodes, the leaves' accumulators and the viscosity's
    assert _graph_nodes(ckpt) <= 6


def test_checkpointing_reaches_parameters_with_history_and_module_weights(tiny) -> None:
    # A viscosity computed from another leaf (a model's output) and a learned closure's weights:
    # both held by the step's modules, both reached through the recomputed segments.
    class Drag(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.rate = torch.nn.Parameter(torch.tensor(0.3, dtype=F64))

        def forward(self, state, pairs):
            return -self.rate * state.velocity

    def grads(**options):
        log_nu = torch.tensor(-9.0, dtype=F64, requires_grad=True)
        drag = Drag()
        step = tiny.step.replace(physical_parameters=PhysicalParameters(viscosity=log_nu.exp()),
                                 learned_acceleration=drag)
        out = rollout(step, tiny.state, 6, dt=tiny.dt, **options)
        loss = (out.state.velocity / tiny.speed).square().sum() + (out.state.position / tiny.spacing).square().sum()
        loss.backward()
        return log_nu.grad, drag.rate.grad

    plain, ckpt = grads(), grads(checkpoint_every=4)
    for a, b in zip(plain, ckpt):
        assert float(a.abs()) > 0
        torch.testing.assert_close(b, a, rtol=0.0, atol=1e-10)


def test_checkpointing_refuses_to_drop_a_captured_gradient(tiny) -> None:
    # ``observe`` reads a tensor requiring grad that no module holds: named in ``parameters`` it
    # gets the plain gradient; left out, backward raises instead of returning a wrong (zero) one.
    def loss_and_grad(**options):
        weight = torch.tensor(2.0, dtype=F64, requires_grad=True)
        out = rollout(tiny.step, tiny.state, 4, dt=tiny.dt, observe=lambda s: weight * s.position, **options)
        return torch.autograd.grad(out.observations.square().sum(), weight)[0]

    plain = loss_and_grad()
    weight = torch.tensor(2.0, dtype=F64, requires_grad=True)
    out = rollout(tiny.step, tiny.state, 4, dt=tiny.dt, observe=lambda s: weight * s.position, checkpoint_every=2,
                  parameters=[weight])
    (given,) = torch.autograd.grad(out.observations.square().sum(), weight)
    torch.testing.assert_close(given, plain, rtol=1e-12, atol=0.0)
    out = rollout(tiny.step, tiny.state, 4, dt=tiny.dt, observe=lambda s: weight * s.position, checkpoint_every=2)
    with pytest.raises(RuntimeError, match="parameters="):
        (out.observations.square().sum() + weight).backward()


def test_truncated_backprop_matches_manual_windows(tiny) -> None:
    # detach_every = 3 over 7 steps: windows [0, 3), [3, 6), [6, 7). The initial state sees the
    # first window's loss terms only; the viscosity sees every window.
    _, _, (g_x, g_u, g_nu) = _loss_and_grads(tiny, 7, detach_every=3)
    _, _, (g_x_c, g_u_c, g_nu_c) = _loss_and_grads(tiny, 7, detach_every=3, checkpoint_every=2)
    for a, b in ((g_x, g_x_c), (g_u, g_u_c), (g_nu, g_nu_c)):
        torch.testing.assert_close(b, a, rtol=0.0, atol=1e-10)

    position, velocity, viscosity = _leaves(tiny)
    step = tiny.step.replace(physical_parameters=PhysicalParameters(viscosity=viscosity))
    state = tiny.state.replace(position=position, velocity=velocity)
    loss = 0.0
    for window in (3, 3, 1):
        out = rollout(step, state, window, dt=tiny.dt, observe=lambda s: s.position[s.is_fluid])
        loss = loss + ((out.observations / tiny.spacing) ** 2).sum()
        state = detach_state(out.state) if window == 3 else out.state
    loss = loss + ((state.velocity / tiny.speed) ** 2).sum() + ((state.pressure / tiny.pressure) ** 2).sum()
    m_x, m_u, m_nu = torch.autograd.grad(loss, (position, velocity, viscosity))
    torch.testing.assert_close(g_x, m_x, rtol=0.0, atol=1e-10)
    torch.testing.assert_close(g_u, m_u, rtol=0.0, atol=1e-10)
    torch.testing.assert_close(g_nu, m_nu, rtol=0.0, atol=1e-10)


def test_detach_every_one_is_pushforward(tiny) -> None:
    # Only the last step's graph reaches the parameters; the start state gets no gradient.
    position, velocity, viscosity = _leaves(tiny)
    step = tiny.step.replace(physical_parameters=PhysicalParameters(viscosity=viscosity))
    out = rollout(step, tiny.state.replace(position=position, velocity=velocity), 4, dt=tiny.dt, detach_every=1)
    g_x, g_nu = torch.autograd.grad(out.state.velocity.square().sum(), (position, viscosity), allow_unused=True)
    assert g_x is None and g_nu is not None


def test_pairs_functions_agree_and_no_grad_runs(tiny) -> None:
    support = tiny.step.support_radius
    with torch.no_grad():
        rebuilt = rollout(tiny.step, tiny.state, 3, dt=tiny.dt).state
        explicit = rollout(tiny.step, tiny.state, 3, dt=tiny.dt, pairs_fn=rebuild_pairs(support)).state
        skin = fixed_pairs(find_pairs(tiny.state.position, cutoff=1.3 * support))
        fixed = rollout(tiny.step, tiny.state, 3, dt=tiny.dt, pairs_fn=skin, checkpoint_every=2).state
    assert torch.equal(rebuilt.position, explicit.position)
    # Extra pairs beyond the support carry zero weight: the same flow to rounding.
    torch.testing.assert_close(fixed.position, rebuilt.position, rtol=0.0, atol=1e-12)
    assert rebuilt.position.grad_fn is None
    assert rollout(tiny.step, tiny.state, 0, dt=tiny.dt).state is tiny.state


@pytest.mark.parametrize("bad", [{"num_steps": -1}, {"checkpoint_every": 0}, {"detach_every": 0},
                                 {"checkpoint_every": 2.5}])
def test_rollout_rejects_bad_arguments(tiny, bad) -> None:
    args = {"num_steps": 2}
    args.update(bad)
    with pytest.raises(ValueError, match=next(iter(bad))):
        rollout(tiny.step, tiny.state, args.pop("num_steps"), dt=tiny.dt, **args)
