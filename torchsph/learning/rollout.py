"""Differentiable rollouts: many steps with gradient checkpointing and truncated backprop.

Backpropagating through T steps keeps every step's intermediate tensors: memory grows as O(T) (a
2D step of 2 000 particles saves about 10 MB). ``rollout(..., checkpoint_every=k)`` runs the steps
in segments of k under ``torch.utils.checkpoint.checkpoint(..., use_reentrant=False)``: only each
segment's input state is kept, and a segment's intermediates are recomputed while its gradient is
taken, so memory is O(T / k + k) states-and-graphs (least at ``k ≈ √T``) for about one extra
forward pass. The recomputation repeats exactly the same operations, so gradients are the same
to rounding (in practice bit for bit).

``detach_every=m`` cuts the graph every m steps (truncated backpropagation through time): the
state entering steps ``m, 2m, ...`` is detached, so a loss sees the parameters of every window but
the initial state only through the first. Together with LagrangeBench's pushforward trick (gradient
through the last step only: ``detach_every=1``) this bounds the cost of very long rollouts.

Neighbour indices are data: ``pairs_fn(state)`` is called before every step and its index lists
carry no gradient (their geometry is re-evaluated differentiably inside the step). Under
checkpointing it is called again while a segment is recomputed, so it must be a deterministic
function of the state it is given (``rebuild_pairs`` and ``fixed_pairs`` are).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from torchsph.neighbours.domain import Domain
from torchsph.neighbours.pairs import NeighbourPairs, find_pairs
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
    """A ``pairs_fn`` that searches the pairs within ``cutoff`` [m] at every step (``find_pairs``)."""
    cutoff = float(cutoff)

    def pairs_fn(state: ParticleState) -> NeighbourPairs:
        return find_pairs(state.position.detach(), cutoff=cutoff, domain=domain)

    return pairs_fn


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


def _check_every(name: str, value: int | None) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ValueError(f"{name} must be an integer >= 1 or None, got {value!r}")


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
        checkpoint_every: k: run segments of k steps under non-reentrant ``torch.utils.checkpoint``
            (``None``: no checkpointing). ``k ≈ √T`` minimises memory.
        detach_every: m: detach the state every m steps (truncated backprop; ``None``: never).
        observe: ``state -> Tensor`` evaluated after every step; the results are stacked into
            ``RolloutResult.observations`` ``[T, ...]`` (kept for the loss, so they cost memory).

    Returns:
        ``RolloutResult``.

    Raises:
        ValueError: ``num_steps < 0`` or a non-positive ``checkpoint_every`` / ``detach_every``.
    """
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 0:
        raise ValueError(f"num_steps must be an integer >= 0, got {num_steps!r}")
    _check_every("checkpoint_every", checkpoint_every)
    _check_every("detach_every", detach_every)
    if pairs_fn is None:
        pairs_fn = rebuild_pairs(_support_radius(step))
    use_checkpoint = checkpoint_every is not None and torch.is_grad_enabled()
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
            state, seen = checkpoint(_segment, step, state, length, dt, pairs_fn, observe, use_reentrant=False)
        else:
            state, seen = _segment(step, state, length, dt, pairs_fn, observe)
        observations.extend(seen)
        done += length
    stacked = torch.stack(observations) if observe is not None and observations else None
    return RolloutResult(state=state, observations=stacked)
