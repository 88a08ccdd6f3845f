"""``torchsph.integrate.compile``: the compiled step equals eager, and does not recompile across steps or rebuilds.

The pair lists are rebuilt every 5 steps with a growing skin, so every rebuild brings a new pair
count E (N stays fixed): the case the dynamic dimension and the padded buffer exist for.

Tolerance: 1e-10 of each field's largest value after every one of 20 float64 steps. Eager and
compiled evaluate the same formulas, but inductor fuses the whole step into one C++ kernel,
reorders and vectorises the arithmetic, so the two differ by rounding (~1e-16 relative per
operation). The step can amplify that: the pressure source ``(rho_0 - rho*) / (rho_0 dt^2)`` is a
difference of nearly equal densities (``dt ∇·u* ~ 1e-4`` here, so up to ~1e-12 in the pressure), and
each step's pressure feeds the next. Measured over the 20 steps: <= 4e-16 (velocity and pressure;
positions and densities agree bit for bit). 1e-10 leaves room for other compilers and vector
widths and still catches any real difference (a missing pair or a wrong sign moves the fields by
>= 1e-3 of their scale).

Compile time dominates these tests (tens of seconds per graph at one thread, cached on disk by
inductor afterwards). The default run compiles two inductor graphs (symplectic Euler and RK2);
the padded buffer's recompile logic runs with the ``aot_eager`` backend (same dynamo guards and
recompiles, no C++ build); its inductor run and the gradients are ``slow``.
"""

from __future__ import annotations

import os
import shutil

import pytest
import torch
from torch._dynamo.utils import counters

from torchsph.backend import fast_paths_enabled
from torchsph.integrate.compile import CompiledStep, PairBuffer, capacity_bucket, compile_step
from torchsph.eisph import PhysicalParameters
from torchsph.integrate.integrators import Heun, SymplecticEuler
from torchsph.neighbours import build_verlet_list
from torchsph.sph import scatter

F64 = torch.float64
# inductor builds C++ kernels on CPU: without a compiler only the aot_eager tests can run.
needs_cxx = pytest.mark.skipif(shutil.which(os.environ.get("CXX", "g++")) is None,
                               reason="torch.compile's inductor backend needs a C++ compiler (g++ or $CXX)")
STEPS = 20
REBUILD_EVERY = 5
FIELDS = ("position", "velocity", "pressure", "density")


def _compiles() -> int:
    """Graphs dynamo has compiled so far in this process (first compiles and recompiles)."""
    return int(counters["stats"]["unique_graphs"])


def _graph_breaks() -> int:
    return int(sum(counters["graph_break"].values()))


def _pairs(tiny, rebuild: int):
    """The pair list of the ``rebuild``-th rebuild: skin grows, so E changes every time."""
    support = tiny.step.kernel.support_radius
    return lambda position: build_verlet_list(position, cutoff=support, skin=(0.1 + 0.15 * rebuild) * support).pairs


def _trajectory(stepper, tiny, *, steps: int = STEPS, on_step=None):
    """States after every step; pairs rebuilt every ``REBUILD_EVERY`` steps with a new skin."""
    state, out, pairs = tiny.state, [], None
    with torch.no_grad():
        for k in range(steps):
            if k % REBUILD_EVERY == 0:
                pairs = _pairs(tiny, k // REBUILD_EVERY)(state.position)
            state = stepper(state, pairs, tiny.dt).state
            out.append(state)
            if on_step is not None:
                on_step(k, pairs)
    return out


def _assert_close(compiled_states, eager_states, rtol: float = 1e-10) -> None:
    for step, (c, e) in enumerate(zip(compiled_states, eager_states)):
        assert c.time == pytest.approx(e.time, rel=1e-15, abs=0.0)
        assert torch.equal(c.kind, e.kind)
        for name in FIELDS:
            a, b = getattr(c, name), getattr(e, name)
            scale = float(b.abs().max())
            error = float((a - b).abs().max())
            assert error <= rtol * scale, f"step {step}: {name} differs by {error:.3g} (scale {scale:.3g})"


@needs_cxx
@pytest.mark.parametrize("integrator", [SymplecticEuler, Heun], ids=["symplectic-euler", "rk2"])
def test_compiled_equals_eager_without_recompiles(tiny, integrator) -> None:
    eager = _trajectory(integrator(tiny.step), tiny)
    compiled_step = compile_step(integrator(tiny.step), fullgraph=True)
    pair_counts, compiles = [], []
    start, breaks = _compiles(), _graph_breaks()

    def on_step(k, pairs):
        pair_counts.append(pairs.num_pairs)
        compiles.append(_compiles() - start)

    compiled = _trajectory(compiled_step, tiny, on_step=on_step)
    assert len(set(pair_counts)) == STEPS // REBUILD_EVERY  # every rebuild changed E
    # One compile at most (none if an earlier test traced the same step), then none at all: not
    # across steps with a fixed list, not across a rebuild with a new E.
    assert compiles[0] <= 1 and compiles[-1] == compiles[0], compiles
    assert _graph_breaks() == breaks
    assert compiled_step.stats.calls == STEPS and compiled_step.stats.pair_lists == STEPS // REBUILD_EVERY
    # The sums ran as segment sums over the receivers' rows, not index_add: their row pointer was
    # built (the CPU fast path; the reference path keeps index_add).
    cache = compiled_step.prepare_pairs(compiled_step._source).index_cache
    assert isinstance(cache.row_pointer, torch.Tensor) == fast_paths_enabled()
    _assert_close(compiled, eager)


@pytest.mark.parametrize("backend", ["aot_eager", pytest.param("inductor", marks=[pytest.mark.slow, needs_cxx])])
def test_padded_buffer_overflow_regrows_and_matches_eager(tiny, backend) -> None:
    first = _pairs(tiny, 0)(tiny.state.position).num_pairs
    # Room for the first list only: the second rebuild (larger skin, more pairs) overflows.
    compiled_step = CompiledStep(SymplecticEuler(tiny.step), pairs="padded", capacity=first + 3, fullgraph=True,
                                 backend=backend)
    compiles, capacities, start = [], [], _compiles()

    def on_step(k, pairs):
        compiles.append(_compiles() - start)
        capacities.append(compiled_step.stats.capacity)
        assert compiled_step.buffer.num_valid == pairs.num_pairs <= compiled_step.stats.capacity

    compiled = _trajectory(compiled_step, tiny, steps=10, on_step=on_step)
    eager = _trajectory(SymplecticEuler(tiny.step), tiny, steps=10)
    stats = compiled_step.stats
    assert stats.overflows == 1 and len(stats.capacities) == 2 and stats.capacities[1] > first + 3
    assert capacities == [first + 3] * 5 + [stats.capacities[1]] * 5
    # One compile per capacity, no other: the regrowth costs exactly one recompile.
    assert compiles[4] == compiles[0] <= 1 and compiles[5] == compiles[0] + 1 and compiles[-1] == compiles[5]
    _assert_close(compiled, eager)


def test_padding_adds_exact_zeros_in_eager(tiny, monkeypatch) -> None:
    # Both lists through index_add (the padded one is not receiver-sorted, so it never takes the
    # CSR product): the padding's terms then add exact zeros after the real ones.
    monkeypatch.setattr(scatter, "receiver_sum", lambda *args: None)
    monkeypatch.setattr(scatter, "weighted_sender_sum", lambda *args: None)
    monkeypatch.setattr(scatter, "weighted_sender_matrix", lambda *args: None)
    pairs = _pairs(tiny, 1)(tiny.state.position)
    buffer = PairBuffer(factor=1.5)
    padded = buffer.pack(pairs)
    # The first pack sizes the buffer: not an overflow.
    assert not buffer.overflowed and buffer.regrowths == 0
    assert buffer.capacities == [buffer.capacity] == [capacity_bucket(pairs.num_pairs, 1.5)] == [padded.num_pairs]
    pad = padded.receiver[pairs.num_pairs:]
    assert torch.equal(pad, padded.sender[pairs.num_pairs:]) and pad.numel() > 0
    for integrator in (SymplecticEuler, Heun):
        with torch.no_grad():
            a = integrator(tiny.step)(tiny.state, pairs, tiny.dt)
            b = integrator(tiny.step)(tiny.state, padded, tiny.dt)
        for name in FIELDS:
            assert torch.equal(getattr(a.state, name), getattr(b.state, name)), name
        assert torch.equal(a.fields.velocity_divergence, b.fields.velocity_divergence)


def test_pair_buffer_flags_overflow_and_never_truncates(tiny) -> None:
    small = _pairs(tiny, 0)(tiny.state.position)
    large = _pairs(tiny, 3)(tiny.state.position)
    assert large.num_pairs > small.num_pairs
    buffer = PairBuffer(capacity=small.num_pairs)
    assert buffer.pack(small).num_pairs == small.num_pairs and not buffer.overflowed
    with pytest.raises(OverflowError, match="do not fit"):
        buffer.pack(large, grow=False)
    packed = buffer.pack(large)
    assert buffer.overflowed and buffer.regrowths == 1 and packed.num_pairs == buffer.capacity >= large.num_pairs
    assert buffer.capacities == [small.num_pairs, buffer.capacity]
    assert torch.equal(packed.receiver[:large.num_pairs], large.receiver)
    assert torch.equal(packed.sender[:large.num_pairs], large.sender)
    again = buffer.pack(small)  # never shrinks
    assert not buffer.overflowed and again.num_pairs == packed.num_pairs


def test_capacity_buckets() -> None:
    assert capacity_bucket(0) == 16
    for e in (17, 100, 1000, 12345, 10**6):
        c = capacity_bucket(e)
        assert 1.1 * e <= c <= 1.1 * e * (1 + 1 / 16) + 16
        assert capacity_bucket(c, factor=1.0) == c  # a bucket is its own bucket
    with pytest.raises(ValueError):
        capacity_bucket(10, factor=0.5)
    with pytest.raises(ValueError):
        CompiledStep(SymplecticEuler, pairs="fixed")  # type: ignore[arg-type]


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["aot_eager", pytest.param("inductor", marks=needs_cxx)])
def test_gradients_through_the_compiled_step(tiny, backend) -> None:
    pairs = _pairs(tiny, 1)(tiny.state.position)

    def grads(wrap):
        position = tiny.state.position.clone().requires_grad_()
        viscosity = torch.tensor(1e-4, dtype=F64, requires_grad=True)
        stepper = wrap(Heun(tiny.step.replace(physical_parameters=PhysicalParameters(viscosity=viscosity))))
        state = tiny.state.replace(position=position)
        for _ in range(3):
            state = stepper(state, pairs, tiny.dt).state
        loss = ((state.position / tiny.spacing) ** 2).sum() + ((state.pressure / tiny.pressure) ** 2).sum()
        return torch.autograd.grad(loss, (position, viscosity))

    eager = grads(lambda m: m)
    compiled = grads(lambda m: CompiledStep(m, backend=backend))
    for g_c, g_e in zip(compiled, eager):
        assert float(g_e.abs().max()) > 0
        torch.testing.assert_close(g_c, g_e, rtol=0.0, atol=1e-10 * float(g_e.abs().max()))


@needs_cxx
def test_simulate_with_compile_equals_eager(tiny) -> None:
    from torchsph.integrate.loop import RunStats, simulate

    def frames(compile: bool):
        stats = RunStats()
        out = list(simulate(tiny.scene, state=tiny.state, t_end=0.05, frame_interval=4 * tiny.dt, max_steps=12,
                            progress=False, compile=compile, stats=stats))
        return out, stats

    eager, eager_stats = frames(False)
    start = _compiles()
    compiled, compiled_stats = frames(True)
    # simulate hands every step a compacted list (VerletList.within), so E changes every step: still
    # one compile at most (none if an earlier test traced this step).
    assert _compiles() - start <= 1
    assert compiled_stats.steps == eager_stats.steps == 12 and compiled_stats.rebuilds == eager_stats.rebuilds
    assert [f.time for f in compiled] == [f.time for f in eager] and len(eager) >= 3
    for c, e in zip(compiled, eager):
        for name in FIELDS:
            a, b = getattr(c, name), getattr(e, name)
            assert float((a - b).abs().max()) <= 1e-10 * float(b.abs().max()), name
