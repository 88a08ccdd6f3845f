"""The CPU fast path of the sums over neighbours: products with CSR matrices whose rows are the receivers.

``index_add`` is the reduction's definition (``torchsph.sph.scatter``) and its path on every device
but the CPU. On the CPU it runs serially, one row at a time. The pairs of ``find_pairs`` are sorted
by receiver, so the same sum is a product with a CSR matrix whose rows are the receivers: the
incidence matrix (``N x E``, ones) for a sum over receivers, the weights themselves (``N x N``,
columns the senders) for a weighted sum over senders. torch runs those products in parallel over
rows; every row is still summed in pair order by one thread, so results are deterministic; they
equal ``index_add``'s to rounding.

Where no derivative is traced the products call ``autograd.Function.forward`` directly (``apply``
binds its arguments through ``inspect.signature`` at every call). Under ``torch.compile`` the sums
are ``torch.segment_reduce`` over the same rows, on the row pointer built outside the graph
(``torchsph.sph.scatter.prepare_compiled_sums``): an aten operator with a C++ kernel that inductor
calls as it is (a Python operator around the CSR product cost more per call than the product; it has
no CSR kernel, and ``index_add``, its own reduction, runs serially), which sums each row in order
from 0, as ``index_add`` does: the compiled sums equal the reference path's, bitwise.
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

from torchsph.backend.autograd import tracks_derivatives
from torchsph.backend.primitives import gather_rows
from torchsph.backend.switch import fast_paths

__all__ = ["PairIndexCache", "row_pointer_dtype", "receiver_sum", "weighted_sender_sum", "weighted_sender_matrix"]


class PairIndexCache:
    """Structures derived from a pair list's index tensors alone, built on first use.

    The receivers' CSR rows (``row_pointer``, ``None`` until built, ``False`` when the receivers are
    not sorted), the senders as CSR column indices, the receivers' incidence matrix and the pairs'
    fluid flags of one particle-kind mask (``fluid_flags``). Every
    re-evaluation of the same lists shares the cache, so a Verlet list builds it once per rebuild.
    Never compared or printed.
    """

    __slots__ = ("row_pointer", "sender_columns", "row_sum_matrix", "fluid_flags")

    def __init__(self) -> None:
        self.row_pointer: Tensor | bool | None = None
        self.sender_columns: Tensor | None = None
        self.row_sum_matrix: Tensor | None = None
        # (is_fluid, its _version, receiver's flag [E], sender's flag [E]): torchsph.eisph.particle_walls
        self.fluid_flags: tuple | None = None


def row_pointer_dtype(num_pairs: int, num_particles: int) -> torch.dtype:
    """int32 for a CSR row pointer (and column indices) where every index fits, else int64."""
    return torch.int32 if max(num_pairs, num_particles) < 2**31 - 1 else torch.int64


def receiver_sum(values_ij: Tensor, receiver: Tensor, num_particles: int, cache: PairIndexCache) -> Tensor | None:
    """``out[i] = sum_j values_ij`` over sorted receivers as a CSR product, ``[E, ...] -> [N, ...]``,
    or ``None`` where it does not apply (fast paths off, no row pointer in ``cache``, another dtype).
    Differentiable (the adjoint is a gather)."""
    if not fast_paths(values_ij) or values_ij.dtype not in (torch.float32, torch.float64):
        return None
    flat = values_ij if values_ij.dim() <= 2 else values_ij.reshape(values_ij.shape[0], -1)
    if torch.compiler.is_compiling():
        rows = cache.row_pointer
        if not isinstance(rows, Tensor):
            return None
        out = _segment_sum(flat, rows)
    else:
        matrix = _row_sum_matrix(values_ij, num_particles, cache)
        if matrix is None:
            return None
        out = _call(_ReceiverSum, (flat,), flat, matrix, receiver)
    return out.view(num_particles, *values_ij.shape[1:])


def weighted_sender_sum(weight_ij: Tensor, values: Tensor, receiver: Tensor, sender: Tensor,
                        cache: PairIndexCache) -> Tensor | None:
    """``out[i] = sum_j weight_ij values[j]`` (``[E]`` weights, ``[N]`` or ``[N, C]`` values) as a CSR
    product, or ``None`` where it does not apply. Differentiable in both arguments."""
    if (not fast_paths(weight_ij) or weight_ij.dtype not in (torch.float32, torch.float64)
            or values.dtype != weight_ij.dtype or values.device != weight_ij.device):
        return None
    if torch.compiler.is_compiling():
        rows = cache.row_pointer
        if not isinstance(rows, Tensor):
            return None
        weights = weight_ij if values.dim() == 1 else weight_ij.unsqueeze(1)
        return _segment_sum(weights * values.index_select(0, sender), rows)
    rows = cache.row_pointer
    if not isinstance(rows, Tensor):
        return None
    return _call(_WeightedSenderSum, (weight_ij, values), weight_ij, values, rows,
                 _sender_columns(sender, rows.dtype, cache), receiver, sender)


def weighted_sender_matrix(weight_ij: Tensor, sender: Tensor, num_particles: int,
                           cache: PairIndexCache) -> Tensor | None:
    """The ``[N, N]`` CSR matrix ``W[i, j] = weight_ij`` over sorted receivers, for products with many
    value vectors (``W @ values`` is ``weighted_sender_sum``'s forward, bitwise), or ``None`` where it does
    not apply: fast paths off, no row pointer, another dtype, a derivative to trace, torch.compile."""
    if (not fast_paths(weight_ij) or weight_ij.dtype not in (torch.float32, torch.float64)
            or torch.compiler.is_compiling() or tracks_derivatives(weight_ij)):
        return None
    rows = cache.row_pointer
    if not isinstance(rows, Tensor):
        return None
    return _csr(rows, _sender_columns(sender, rows.dtype, cache), weight_ij, (num_particles, num_particles))


def _segment_sum(values: Tensor, rows: Tensor) -> Tensor:
    """``out[i] = sum(values[rows[i]:rows[i + 1]])``, each row summed in order from 0: ``index_add``'s
    sums over sorted receivers, bitwise. An aten operator with a C++ kernel, so a compiled graph calls
    it without a Python operator around it."""
    return torch.segment_reduce(values, "sum", offsets=rows, axis=0, unsafe=True)


def _call(function: type[torch.autograd.Function], differentiable: tuple[Tensor, ...], *args):
    """``function.apply(*args)``, or its ``forward`` alone where none of the ``differentiable``
    inputs has a derivative to trace."""
    if any(tracks_derivatives(t) for t in differentiable):
        return function.apply(*args)
    return function.forward(*args)


def _sender_columns(sender: Tensor, index_dtype: torch.dtype, cache: PairIndexCache) -> Tensor:
    if cache.sender_columns is None:
        cache.sender_columns = sender.to(index_dtype)
    return cache.sender_columns


class _Once:
    """Whether a CSR tensor was made in this process (``_csr``)."""

    made = False


def _csr(rows: Tensor, columns: Tensor, values: Tensor, size: tuple[int, int]) -> Tensor:
    if _Once.made:
        # torch warns once per process, at the first CSR tensor; a warnings context at every call
        # would cost more than the tensor itself.
        return torch.sparse_csr_tensor(rows, columns, values, size=size)
    with warnings.catch_warnings():
        # torch marks CSR tensors as beta; the product used here is its core operation.
        warnings.filterwarnings("ignore", message=".*[Ss]parse.*")
        out = torch.sparse_csr_tensor(rows, columns, values, size=size)
    _Once.made = True
    return out


def _row_sum_matrix(values_ij: Tensor, num_particles: int, cache: PairIndexCache) -> Tensor | None:
    """The receivers' ``[N, E]`` CSR incidence matrix in ``values_ij``'s dtype, or ``None``."""
    rows = cache.row_pointer
    if not isinstance(rows, Tensor):
        return None
    matrix = cache.row_sum_matrix
    if matrix is None or matrix.dtype != values_ij.dtype:
        e = values_ij.shape[0]
        matrix = _csr(rows, torch.arange(e, dtype=rows.dtype), torch.ones(e, dtype=values_ij.dtype),
                      (num_particles, e))
        cache.row_sum_matrix = matrix
    return matrix


def _weighted_sender_sum_grads(grad: Tensor, weight_ij: Tensor, values: Tensor, receiver: Tensor, sender: Tensor,
                               need_weight: bool, need_values: bool) -> tuple[Tensor | None, Tensor | None]:
    """The adjoints of ``out[i] = sum_j weight_ij values[j]``: ``grad_i · values_j`` per pair, and
    ``sum_i weight_ij grad_i`` per sender (``None`` where not needed)."""
    grad_i = gather_rows(grad, receiver)
    grad_weight = grad_values = None
    if need_weight:
        product = grad_i * gather_rows(values, sender)
        grad_weight = product if product.dim() == 1 else product.sum(dim=1)
    if need_values:
        weights = weight_ij if grad.dim() == 1 else weight_ij.unsqueeze(1)
        grad_values = torch.zeros_like(values).index_add(0, sender, weights * grad_i)
    return grad_weight, grad_values


class _ReceiverSum(torch.autograd.Function):
    """``matrix @ values`` with the receivers' incidence matrix; its adjoint is a gather."""

    @staticmethod
    def forward(values: Tensor, matrix: Tensor, receiver: Tensor) -> Tensor:
        return matrix @ values

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        _, matrix, receiver = inputs
        ctx.save_for_backward(receiver)
        ctx.matrix = matrix

    @staticmethod
    def backward(ctx, grad: Tensor):
        (receiver,) = ctx.saved_tensors
        return gather_rows(grad, receiver), None, None

    @staticmethod
    def jvp(ctx, values_tangent: Tensor, *_):
        return ctx.matrix @ values_tangent


class _WeightedSenderSum(torch.autograd.Function):
    """``W @ values`` with ``W[i, j] = weight_ij`` as a CSR matrix; the adjoints are index operations."""

    @staticmethod
    def forward(weight_ij: Tensor, values: Tensor, rows: Tensor, columns: Tensor, receiver: Tensor,
                sender: Tensor) -> Tensor:
        n = values.shape[0]
        return _csr(rows, columns, weight_ij, (n, n)) @ values

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        weight_ij, values, rows, columns, receiver, sender = inputs
        ctx.save_for_backward(weight_ij, values, receiver, sender)
        ctx.save_for_forward(weight_ij, values)
        ctx.csr = (rows, columns)

    @staticmethod
    def backward(ctx, grad: Tensor):
        weight_ij, values, receiver, sender = ctx.saved_tensors
        grad_weight, grad_values = _weighted_sender_sum_grads(
            grad, weight_ij, values, receiver, sender, *ctx.needs_input_grad[:2])
        return grad_weight, grad_values, None, None, None, None

    @staticmethod
    def jvp(ctx, weight_tangent, values_tangent, *_):
        weight_ij, values = ctx.saved_tensors[:2]
        rows, columns = ctx.csr
        n = values.shape[0]
        out = None
        if weight_tangent is not None:
            out = _csr(rows, columns, weight_tangent, (n, n)) @ values
        if values_tangent is not None:
            term = _csr(rows, columns, weight_ij, (n, n)) @ values_tangent
            out = term if out is None else out + term
        return out
