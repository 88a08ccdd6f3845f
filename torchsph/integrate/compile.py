"""``torch.compile`` around the step: one graph per scene, no recompiles between or across rebuilds.

``compile_step(integrator)`` wraps an ``Integrator`` (or an ``EISPHStep``) in a ``CompiledStep`` with
the same call, ``(state, pairs, dt) -> StepResult``, and results equal to the eager module within
rounding (inductor fuses and reorders the float operations). Three things keep the compiled region
free of graph breaks and recompiles:

* ``dt`` enters the graph as a float64 0-d tensor and ``state.time`` as a constant 0 (both are put
  back on the result outside): as Python floats they would be burnt into the graph, and the
  adaptive time step changes every step.
* The pair count ``E`` changes at every neighbour-list rebuild. Two ways to handle it (``pairs=``):

  - ``"dynamic"`` (default): the pair tensors are marked dynamic along ``E``
    (``torch._dynamo.mark_dynamic``), so the one graph serves every rebuild; no recompile.
  - ``"padded"``: a fixed-capacity ``PairBuffer`` with static shapes. The pairs are padded to the
    capacity with self pairs ``(i, i)``, whose ``r_ij = 0`` gives them exactly zero weight in every
    sum of the step (``W(0)`` enters only Adami's wall sums, whose wall-receiver / fluid-sender mask
    a self pair never passes). A rebuild with more pairs than the capacity raises the buffer's
    explicit overflow flag; the wrapper then regrows it (``capacity_factor`` x E, 1.1 by default,
    rounded up to a bucket) outside the compiled region, which costs one recompile. Pairs are never dropped.

* The step's own data-dependent branches take a static form under ``torch.compiler.is_compiling()``
  (the wall pass always runs; Adami's wall sums mask pairs instead of selecting them).

With ``"dynamic"`` pairs on the CPU the sums over neighbours are segment sums over the receivers'
rows in the graph (``torch.segment_reduce`` on the row pointer built here before each new list;
``torchsph.sph.scatter``): each row summed in order, as ``index_add`` sums it, so the compiled sums
equal the reference path's bitwise, whatever the thread count; inductor fuses the pair arithmetic
between them. Padded pairs are not sorted by receiver and keep ``index_add``, which inductor runs
serially on the CPU.

The number of particles ``N`` is static: a new N (another scene) compiles once more. Steps with
map boundaries (``EISPHStep(boundaries=...)``) still break the graph in their projection, which
branches on tensor data; the compiled step then runs in pieces (correct, less fast).

    compiled = torchsph.compile_step(integrator)        # or simulate(scene, compile=True)
    result = compiled(state, verlet.pairs, dt)           # StepResult, like integrator(state, pairs, dt)
    compiled.stats                                       # calls, pair packs, overflows, capacity

Speed-ups against eager are measured by ``benchmarks/compile.py`` (``docs/performance.md`` §7).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Literal

import torch
from torch import Tensor, nn

from torchsph.backend import mark_dynamic
from torchsph.checks import one_of, require
from torchsph.eisph.step import StepResult
from torchsph.neighbours.pairs import NeighbourPairs
from torchsph.particles.state import ParticleState
from torchsph.sph.scatter import prepare_compiled_sums

__all__ = ["compile_step", "CompiledStep", "CompileStats", "PairBuffer", "capacity_bucket"]

PairMode = Literal["dynamic", "padded"]


def capacity_bucket(pairs: int, factor: float = 1.1) -> int:
    """The capacity for ``pairs`` pairs: ``factor * pairs`` rounded up to ``m * 2^k``, ``m`` in 16..32.

    The rounding adds at most 1/16 (6.25 %): every padding entry costs as much as a real pair, so the
    head room is kept small, while the buckets keep the distinct capacities (each one a compile) few.
    """
    if pairs < 0 or not factor >= 1.0:
        raise ValueError(f"capacity_bucket needs pairs >= 0 and factor >= 1, got {pairs!r}, {factor!r}")
    target = max(int(math.ceil(factor * pairs)), 16)
    step = 1 << max(target.bit_length() - 5, 0)
    return -(-target // step) * step


class PairBuffer:
    """Neighbour pairs padded to a fixed capacity, so that a compiled step sees static shapes.

    ``pack(pairs)`` returns a ``NeighbourPairs`` of exactly ``capacity`` entries: the real pairs
    first, then self pairs ``(i, i)`` for ``i = 0, 1, ...`` (cycling over the particles; spread, so
    no one row takes every padding entry), with ``r_ij = 0`` and ``dist = 0``. The step re-evaluates
    ``r_ij`` at the current positions, where a self pair again has ``r_ij = 0``: its kernel gradient,
    Laplacian weight and clipped weight are exactly 0, so it adds exact zeros to every sum.

    When ``pairs`` holds more than ``capacity`` entries, ``pack`` raises the ``overflowed`` flag and,
    with ``grow=True`` (default), regrows: the new capacity is ``capacity_bucket(E, factor)``. With
    ``grow=False`` it raises ``OverflowError`` instead. It never truncates. Without a capacity the
    first ``pack`` sizes the buffer the same way (not an overflow). The capacity never shrinks on its
    own (a smaller one would be a new compile); call ``reset`` for that.

    Args:
        capacity: initial capacity; ``None``: sized by the first ``pack``.
        factor: head room of a (re)grown capacity over the pairs that needed it.
    """

    def __init__(self, capacity: int | None = None, *, factor: float = 1.1) -> None:
        require(capacity is None or capacity >= 0, "capacity", ">= 0", capacity)
        require(factor >= 1.0, "factor", ">= 1", factor)
        self.capacity = capacity
        self.factor = float(factor)
        #: True when the last ``pack`` needed more than the capacity it found
        self.overflowed = False
        #: number of overflows, each of which regrew the buffer
        self.regrowths = 0
        #: every capacity the buffer had, in order (under torch.compile each one is one graph)
        self.capacities: list[int] = [] if capacity is None else [int(capacity)]
        #: real pairs in the last packed list
        self.num_valid = 0

    def reset(self, capacity: int | None = None) -> None:
        """Forget the capacity (the next ``pack`` sizes it) or set it."""
        self.capacity = capacity
        self.overflowed = False
        if capacity is not None:
            self.capacities.append(int(capacity))

    def pack(self, pairs: NeighbourPairs, *, grow: bool = True) -> NeighbourPairs:
        """``pairs`` padded to the capacity (see the class docstring); regrows on overflow."""
        e = pairs.num_pairs
        self.overflowed = self.capacity is not None and e > self.capacity
        if self.overflowed and not grow:
            raise OverflowError(f"{e} pairs do not fit the pair buffer's capacity {self.capacity}")
        if self.capacity is None or self.overflowed:
            self.capacity = capacity_bucket(e, self.factor)
            self.capacities.append(self.capacity)
            self.regrowths += int(self.overflowed)
        self.num_valid = e
        pad = self.capacity - e
        n = pairs.num_particles
        if pad and n == 0:
            raise ValueError("cannot pad the pairs of an empty state (no particle to hold the self pairs)")
        receiver = pairs.receiver
        fill = torch.arange(pad, dtype=receiver.dtype, device=receiver.device) % max(n, 1)
        d = pairs.r_ij.shape[1]
        return NeighbourPairs(
            torch.cat([receiver, fill]),
            torch.cat([pairs.sender, fill]),
            torch.cat([pairs.r_ij, pairs.r_ij.new_zeros(pad, d)]),
            torch.cat([pairs.dist, pairs.dist.new_zeros(pad)]),
            n, pairs.cutoff, pairs.domain,
        )


@dataclass
class CompileStats:
    """Counters of a ``CompiledStep``.

    Attributes:
        calls: steps taken.
        pair_lists: distinct pair lists seen (one per neighbour-list rebuild).
        overflows: pair lists that did not fit the padded buffer (each one regrew it: one recompile).
        capacity: the padded buffer's capacity (``None`` in ``"dynamic"`` mode or before the first call).
        capacities: every capacity the buffer had, in order (each one is one compile).
    """

    calls: int = 0
    pair_lists: int = 0
    overflows: int = 0
    capacity: int | None = None
    capacities: list[int] = field(default_factory=list)


# One traced function per pair mode (dynamo caches compiled graphs per code object): a padded
# step never picks up a graph traced with a dynamic pair count, nor the other way round. Wrappers of
# the same step module in the same mode share their graphs.
def _dynamic_pairs_step(module: nn.Module, state: ParticleState, pairs: NeighbourPairs, dt: Tensor) -> StepResult:
    return module(state, pairs, dt)


def _padded_pairs_step(module: nn.Module, state: ParticleState, pairs: NeighbourPairs, dt: Tensor) -> StepResult:
    return module(state, pairs, dt)


class CompiledStep(nn.Module):
    """``torch.compile`` of an integrator (or step) with the eager call and result.

    ``forward(state, pairs, dt)`` returns the ``StepResult`` the wrapped module would, with
    ``result.state.time = state.time + dt`` and ``result.dt = dt`` as Python floats; the tensors equal
    the eager ones within rounding. ``pairs`` may be reused across calls (a Verlet list); a new
    pairs object is prepared once (marked dynamic, or packed into the buffer).

    Args:
        module: an ``Integrator``, an ``EISPHStep`` or any module ``(state, pairs, dt) -> StepResult``
            that accepts ``dt`` as a 0-d tensor.
        pairs: ``"dynamic"`` (the pair count is a dynamic dimension) or ``"padded"`` (a
            ``PairBuffer``, static shapes). With ``"padded"``, plugged-in modules that read the pairs
            themselves (a ``learned_acceleration``, a custom pressure stage) see the padding self pairs
            (``receiver == sender``, ``r_ij = 0``) and must give them zero weight; use ``"dynamic"`` otherwise.
        capacity: initial capacity of the padded buffer (``None``: sized by the first list).
        capacity_factor: head room of a (re)grown capacity.
        backend, mode, fullgraph, options: passed to ``torch.compile`` (``fullgraph=True`` makes any
            graph break an error).
    """

    def __init__(
        self,
        module: nn.Module,
        *,
        pairs: PairMode = "dynamic",
        capacity: int | None = None,
        capacity_factor: float = 1.1,
        backend: str | Callable[..., Any] = "inductor",
        mode: str | None = None,
        fullgraph: bool = False,
        options: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        one_of("pairs", pairs, ("dynamic", "padded"))
        self.module = module
        self.pair_mode: PairMode = pairs
        self.buffer = PairBuffer(capacity, factor=capacity_factor) if pairs == "padded" else None
        # "padded": every shape static (dynamic=False, so a regrowth compiles a new static graph
        # instead of turning E dynamic); "dynamic": E marked dynamic, the rest automatic.
        dynamic = False if pairs == "padded" else None
        extra: dict[str, Any] = {"mode": mode} if mode is not None else {}
        if options is not None:  # torch.compile takes mode or options, not both
            extra["options"] = options
        traced = _padded_pairs_step if pairs == "padded" else _dynamic_pairs_step
        self._compiled = torch.compile(traced, backend=backend, fullgraph=fullgraph, dynamic=dynamic, **extra)
        self.stats = CompileStats(capacity=capacity)
        self._source: NeighbourPairs | None = None
        self._prepared: NeighbourPairs | None = None

    @property
    def stages(self) -> int:
        """EISPH evaluations per step of the wrapped integrator."""
        return int(getattr(self.module, "stages", 1))

    @property
    def step(self) -> nn.Module:
        """The wrapped integrator's ``EISPHStep`` (the module itself if it is one)."""
        return getattr(self.module, "step", self.module)

    def prepare_pairs(self, pairs: NeighbourPairs) -> NeighbourPairs:
        """The pairs the compiled region receives (cached for the last pairs object)."""
        if pairs is self._source and self._prepared is not None:
            return self._prepared
        if self.buffer is not None:
            prepared = self.buffer.pack(pairs)
            self.stats.overflows += int(self.buffer.overflowed)
            self.stats.capacity = self.buffer.capacity
            self.stats.capacities = list(self.buffer.capacities)
        else:
            # Without the eager reuse cache (NeighbourPairs.at): its version counter would be a guard.
            prepared = dataclasses.replace(pairs, evaluated_at=None, evaluated_version=-1)
            # The row pointer of the sums over neighbours (the receivers sorted): built here, eagerly.
            csr = prepare_compiled_sums(prepared)
            if prepared.num_pairs >= 2:  # dynamo specialises sizes 0 and 1 whatever the marks
                for t in (prepared.receiver, prepared.sender, prepared.r_ij, prepared.dist, *csr):
                    mark_dynamic(t, 0)
        self._source, self._prepared = pairs, prepared
        self.stats.pair_lists += 1
        return prepared

    def forward(self, state: ParticleState, pairs: NeighbourPairs, dt: float) -> StepResult:
        dt = float(dt)
        prepared = self.prepare_pairs(pairs)
        dt_tensor = torch.tensor(dt, dtype=torch.float64, device=state.position.device)
        result = self._compiled(self.module, state.replace(time=0.0), prepared, dt_tensor)
        self.stats.calls += 1
        return StepResult(state=result.state.replace(time=state.time + dt), fields=result.fields, dt=dt)


def compile_step(module: nn.Module, **options: Any) -> CompiledStep:
    """``CompiledStep(module, **options)``: see ``CompiledStep`` for the options."""
    return CompiledStep(module, **options)
