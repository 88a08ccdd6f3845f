"""Differentiable rollouts: many steps with gradient checkpointing and truncated backprop.

Backpropagating through T steps keeps every step's intermediate tensors: memory grows as O(T) (a
2D step of 2 000 particles saves about 14 MB). ``rollout(..., checkpoint_every=k)`` runs the steps
in segments of k without recording any graph and keeps only each segment's input state; while the
gradient is taken, each segment is run again with the graph recorded and backpropagated at once.
Memory is then O(T / k) states plus one segment's graph (least at ``k ≈ √T``) for about one extra
forward pass. The recomputation repeats exactly the same operations, so gradients are the same
to rounding (in practice bit for bit). This is the scheme of ``torch.utils.checkpoint`` with
``use_reentrant=True`` (Chen et al. 2016, "Training deep nets with sublinear memory cost"), made to
work with ``torch.autograd.grad`` as well as ``.backward()``; the non-reentrant variant records the
graph's nodes during the forward pass, about 0.75 MB per step here, which alone is 5 % of the
plain graph.

Without a recorded graph, the segment must be told which tensors besides the state its gradient
flows to: by default every tensor that requires grad and is held by the step's modules (its
parameters, buffers and tensor attributes, e.g. a ``PhysicalParameters`` viscosity or a learned
closure's weights). A tensor that requires grad and reaches the step some other way (captured by a
``pairs_fn`` or ``observe`` closure) is found when the segment is recomputed and raises an error
asking for it in ``parameters=`` (``torch.autograd.grad`` with such a tensor among its inputs
raises its own "not used in the graph" error first, unless told ``allow_unused=True``).

``detach_every=m`` cuts the graph every m steps (truncated backpropagation through time): the
state entering steps ``m, 2m, ...`` is detached, so a loss sees the parameters of every window but
the initial state only through the first. Together with LagrangeBench's pushforward trick (gradient
through the last step only: ``detach_every=1``) this bounds the cost of very long rollouts.

Neighbour indices are data: ``pairs_fn(state)`` is called before every step and its index lists
carry no gradient (their geometry is re-evaluated differentiably inside the step). Under
checkpointing it is called again while a segment is recomputed, so it must be a deterministic
function of the state it is given (``rebuild_pairs`` and ``fixed_pairs`` are).

A rollout runs where its state is, in its dtype: build the scene there
(``build_scene(config, device="cuda:0")``) and its step with ``build_step``; the one tensor
``rollout`` makes itself takes the state's device and dtype, so it has no ``device=`` of its own.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import torch
from torch import Tensor, nn

from torchsph.checks import require
from torchsph.integrate.policies import PairSearch
from torchsph.neighbours.domain import Domain
from torchsph.neighbours.pairs import NeighbourPairs
from torchsph.particles.state import ParticleState

__all__ = ["rollout", "RolloutResult", "rebuild_pairs", "fixed_pairs", "detach_state", "PairsFn", "StepFn"]

PairsFn = Callable[[ParticleState], NeighbourPairs]
"""``state -> NeighbourPairs``, deterministic in the state."""


class StepFn(Protocol):
    """An ``EISPHStep``, an ``Integrator`` or a learned step: ``(state, pairs, dt) -> result.state``."""

    def __call__(self, state: ParticleState, pairs: NeighbourPairs, dt: float): ...


@dataclass(frozen=True)
class RolloutResult:
    """The end of a rollout.

    Attributes:
        state: the state after ``num_steps`` steps.
        observations: ``[T, ...]`` the stacked ``observe(state)`` after each step, or ``None``.
    """

    state: ParticleState
    observations: Tensor | None


def rebuild_pairs(cutoff: float, *, domain: Domain | None = None) -> PairsFn:
    """A ``pairs_fn`` that searches the pairs within ``cutoff`` [m] at every step: the run loop's
    ``PairSearch`` policy (``find_pairs`` on the detached positions; the scenes of a batch apart)."""
    return PairSearch(float(cutoff), domain)


def fixed_pairs(pairs: NeighbourPairs) -> PairsFn:
    """A ``pairs_fn`` that returns the same index lists at every step (build them with a skin)."""

    def pairs_fn(state: ParticleState) -> NeighbourPairs:
        return pairs

    return pairs_fn


def detach_state(state: ParticleState) -> ParticleState:
    """The state with every float tensor detached from the autograd graph."""
    return state.replace(**{name: getattr(state, name).detach()
                            for name in ("position", "velocity", "mass", "density", "pressure")})


def _support_radius(step: object) -> float:
    for candidate in (step, getattr(step, "step", None)):
        radius = getattr(candidate, "support_radius", None)
        if radius is not None:
            return float(radius)
        kernel = getattr(candidate, "kernel", None)
        if kernel is not None:
            return float(kernel.support_radius)
    raise ValueError("rollout cannot find a support radius on the step; pass pairs_fn=rebuild_pairs(cutoff)")


def _segment(step: StepFn, state: ParticleState, num_steps: int, dt: float, pairs_fn: PairsFn,
             observe: Callable[[ParticleState], Tensor] | None) -> tuple[ParticleState, tuple[Tensor, ...]]:
    observations = []
    for _ in range(num_steps):
        state = step(state, pairs_fn(state), dt).state
        if observe is not None:
            observations.append(observe(state))
    return state, tuple(observations)


_FLOAT_FIELDS = ("position", "velocity", "mass", "density", "pressure")


def _module_tensors_requiring_grad(*objects: object) -> list[Tensor]:
    """Every tensor that requires grad held by the ``nn.Module`` objects given and their submodules.

    Parameters, buffers and plain tensor attributes (``PhysicalParameters`` keeps a tensor passed to
    it with its autograd history), each once, in module order.
    """
    found: dict[int, Tensor] = {}
    for obj in objects:
        if not isinstance(obj, nn.Module):
            continue
        for module in obj.modules():
            attributes = (value for value in vars(module).values() if isinstance(value, Tensor))
            for tensor in itertools.chain(module.parameters(recurse=False), module.buffers(recurse=False), attributes):
                if tensor.requires_grad:
                    found.setdefault(id(tensor), tensor)
    return list(found.values())


def _undeclared_leaves(outputs: Sequence[Tensor], declared: Sequence[Tensor]) -> list[Tensor]:
    """Leaf tensors requiring grad that ``outputs`` depend on without passing through ``declared``."""
    declared_ids = {id(t) for t in declared}
    stops = {id(t.grad_fn) for t in declared if t.grad_fn is not None}
    stack = [o.grad_fn for o in outputs if o.grad_fn is not None]
    seen: set[int] = set()
    keep_alive = []  # node wrappers stay alive while their ids are in ``seen``
    undeclared: dict[int, Tensor] = {}
    while stack:
        node = stack.pop()
        if node is None or id(node) in seen or id(node) in stops:
            continue
        seen.add(id(node))
        keep_alive.append(node)
        variable = getattr(node, "variable", None)  # AccumulateGrad: a leaf
        if variable is not None:
            if id(variable) not in declared_ids:
                undeclared.setdefault(id(variable), variable)
            continue
        stack.extend(next_node for next_node, _ in node.next_functions)
    return list(undeclared.values())


@dataclass
class _Segment:
    """What one checkpointed segment runs; ``end`` is filled by the forward pass."""

    step: StepFn
    template: ParticleState
    num_steps: int
    dt: float
    pairs_fn: PairsFn
    observe: Callable[[ParticleState], Tensor] | None
    end: ParticleState | None = field(default=None, repr=False)

    def run(self, floats: Sequence[Tensor]) -> tuple[ParticleState, list[Tensor]]:
        start = self.template.replace(**dict(zip(_FLOAT_FIELDS, floats)))
        end, seen = _segment(self.step, start, self.num_steps, self.dt, self.pairs_fn, self.observe)
        return end, [getattr(end, name) for name in _FLOAT_FIELDS] + list(seen)


class _CheckpointedSegment(torch.autograd.Function):
    """A segment run without a graph; backward recomputes it with the graph and backpropagates."""

    @staticmethod
    def forward(ctx, segment: _Segment, *inputs: Tensor):  # type: ignore[override]
        floats = inputs[:len(_FLOAT_FIELDS)]
        end, outputs = segment.run(floats)
        segment.end = end
        # An output that is an input (masses pass through) must be a new tensor of this node.
        outputs = [o.clone() if any(o is t for t in inputs) else o for o in outputs]
        ctx.mark_non_differentiable(*(o for o in outputs if not o.is_floating_point()))
        ctx.segment = segment
        ctx.save_for_backward(*inputs)
        ctx.set_materialize_grads(False)
        return tuple(outputs)

    @staticmethod
    def backward(ctx, *grad_outputs: Tensor | None):  # type: ignore[override]
        inputs = ctx.saved_tensors
        count = len(_FLOAT_FIELDS)
        parameters = list(inputs[count:])
        with torch.enable_grad():
            leaves = [t.detach().requires_grad_(t.requires_grad) for t in inputs[:count]]
            _, outputs = ctx.segment.run(leaves)
            used = [(o, g) for o, g in zip(outputs, grad_outputs) if g is not None and o.requires_grad]
            wrt = [t for t in leaves if t.requires_grad] + parameters
            stray = _undeclared_leaves([o for o, _ in used], wrt)
            if stray:
                shapes = ", ".join(str(list(t.shape)) for t in stray)
                raise RuntimeError(
                    f"rollout(checkpoint_every=...): the segment depends on {len(stray)} tensor(s) that require "
                    f"grad but are neither in the state nor held by the step's modules (shapes {shapes}); pass "
                    "them as rollout(..., parameters=[...]) so that their gradient is not lost")
            grads = torch.autograd.grad([o for o, _ in used], wrt, [g for _, g in used], allow_unused=True) \
                if used and wrt else [None] * len(wrt)
        by_input: list[Tensor | None] = []
        remaining = iter(grads)
        for leaf in leaves:
            by_input.append(next(remaining) if leaf.requires_grad else None)
        by_input.extend(remaining)
        return (None, *by_input)


def _checkpointed(segment: _Segment, state: ParticleState,
                  parameters: Sequence[Tensor]) -> tuple[ParticleState, tuple[Tensor, ...]]:
    floats = [getattr(state, name) for name in _FLOAT_FIELDS]
    outputs = _CheckpointedSegment.apply(segment, *floats, *parameters)
    assert segment.end is not None
    count = len(_FLOAT_FIELDS)
    end = segment.end.replace(**dict(zip(_FLOAT_FIELDS, outputs[:count])))
    segment.end = None  # the forward's own tensors are not kept
    return end, tuple(outputs[count:])


def _check_every(name: str, value: int | None) -> None:
    require(value is None or (isinstance(value, int) and not isinstance(value, bool) and value >= 1), name,
            "an integer >= 1 or None", value)


def rollout(
    step: StepFn,
    state: ParticleState,
    num_steps: int,
    *,
    dt: float,
    pairs_fn: PairsFn | None = None,
    checkpoint_every: int | None = None,
    detach_every: int | None = None,
    observe: Callable[[ParticleState], Tensor] | None = None,
    parameters: Sequence[Tensor] = (),
) -> RolloutResult:
    """Run ``num_steps`` steps of ``step`` from ``state``, differentiably.

    Args:
        step: ``(state, pairs, dt) -> result`` with ``result.state`` (``EISPHStep``, ``Integrator``,
            ``FrameStep``).
        state: the initial state (its tensors may require grad).
        num_steps: T >= 0.
        dt: the time step [s].
        pairs_fn: ``state -> NeighbourPairs`` before every step; default ``rebuild_pairs`` at the
            step's support radius in free space (pass ``rebuild_pairs(cutoff, domain=scene.domain)``
            for periodic scenes).
        checkpoint_every: k: run segments of k steps without a graph and recompute each while its
            gradient is taken (``None``: no checkpointing; see the module docstring). ``k ≈ √T``
            minimises memory.
        detach_every: m: detach the state every m steps (truncated backprop; ``None``: never).
        observe: ``state -> Tensor`` evaluated after every step; the results are stacked into
            ``RolloutResult.observations`` ``[T, ...]`` (kept for the loss, so they cost memory).
        parameters: with ``checkpoint_every``, tensors requiring grad that the segments read but the
            step's modules do not hold (e.g. captured by ``observe``); those the modules hold are
            found without this.

    Returns:
        ``RolloutResult``.

    Raises:
        ValueError: ``num_steps < 0`` or a non-positive ``checkpoint_every`` / ``detach_every``.
        RuntimeError: while backpropagating a checkpointed rollout, when a segment depends on a
            tensor requiring grad that is neither in the state, the step's modules nor ``parameters``.
    """
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 0:
        raise ValueError(f"num_steps must be an integer >= 0, got {num_steps!r}")
    _check_every("checkpoint_every", checkpoint_every)
    _check_every("detach_every", detach_every)
    if pairs_fn is None:
        pairs_fn = rebuild_pairs(_support_radius(step))
    use_checkpoint = checkpoint_every is not None and torch.is_grad_enabled()
    if use_checkpoint:
        held = _module_tensors_requiring_grad(step, pairs_fn, observe)
        known = {id(t) for t in held}
        parameters = held + [t for t in parameters if id(t) not in known and t.requires_grad]
        # A leaf that needs no gradient itself makes every segment's output require one, so that
        # backward always reaches the recomputation and its check for captured tensors.
        parameters.append(torch.zeros((), dtype=state.position.dtype, device=state.position.device,
                                      requires_grad=True))
    observations: list[Tensor] = []
    done = 0
    while done < num_steps:
        if detach_every is not None and done > 0 and done % detach_every == 0:
            state = detach_state(state)
        # A segment ends at the next checkpoint boundary, detach boundary or the end.
        length = num_steps - done
        if checkpoint_every is not None:
            length = min(length, checkpoint_every)
        if detach_every is not None:
            length = min(length, detach_every - done % detach_every)
        if use_checkpoint:
            segment = _Segment(step, state, length, dt, pairs_fn, observe)
            state, seen = _checkpointed(segment, state, parameters)
        else:
            state, seen = _segment(step, state, length, dt, pairs_fn, observe)
        observations.extend(seen)
        done += length
    stacked = torch.stack(observations) if observe is not None and observations else None
    return RolloutResult(state=state, observations=stacked)
