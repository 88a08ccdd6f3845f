"""The one reduction over neighbours, and its weighted form.

``index_add`` is the reduction's definition and its path on every device but the CPU. On the CPU
it runs serially, one row at a time (about 2.6 ns per value on the 2-core benchmark machine, four
times the cost of the gather that produced the value). The pairs of ``find_pairs`` are sorted by
receiver, so on the CPU the same sum is a product with a CSR matrix whose rows are the receivers:
the incidence matrix (``N x E``, ones) for ``sum_over_neighbours``, the weights themselves
(``N x N``, columns the senders) for ``sum_weighted_senders``. torch runs those products in
parallel over rows, 3-7x faster than ``index_add`` (see the README's stage table). Every row is
still summed in pair order by one thread, so results are deterministic; they equal
``index_add``'s to rounding.

Under ``torch.compile`` the same products are the operators ``torchsph::receiver_sum`` and
``torchsph::weighted_sender_sum``, on CSR indices that ``CompiledStep`` builds outside the graph
(``prepare_compiled_sums``); without them (padded pairs, not sorted) the graph keeps ``index_add``.
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

from torchsph.neighbours.pairs import NeighbourPairs, receiver_row_pointer
from torchsph.neighbours.rows import gather_rows, tracks_derivatives

__all__ = ["sum_over_neighbours", "sum_weighted_senders", "receiver_row_pointer", "prepare_compiled_sums"]


def sum_over_neighbours(values_ij: Tensor, pairs: NeighbourPairs, num_particles: int) -> Tensor:
    """``out[i] = sum_j values_ij`` over the pairs with receiver ``i``. Shapes ``[E, ...] -> [N, ...]``.

    Differentiable (the gradient of a sum over receivers is a gather). On CUDA, ``index_add`` is
    nondeterministic unless ``torch.use_deterministic_algorithms(True)`` is set.
    """
    flat = values_ij if values_ij.dim() <= 2 else values_ij.reshape(values_ij.shape[0], -1)
    if torch.compiler.is_compiling():
        csr = _compiled_csr(values_ij, pairs, num_particles)
        if csr is not None:
            rows, _, pair_columns = csr
            out = torch.ops.torchsph.receiver_sum(flat, rows, pair_columns, pairs.receiver)
            return out.view(num_particles, *values_ij.shape[1:])
        matrix = None
    else:
        matrix = _row_sum_matrix(values_ij, pairs, num_particles)
    if matrix is None:
        out = values_ij.new_zeros((num_particles, *values_ij.shape[1:]))
        return out.index_add(0, pairs.receiver, values_ij)
    out = _call(_ReceiverSum, (flat,), flat, matrix, pairs.receiver)
    return out.view(num_particles, *values_ij.shape[1:])


def sum_weighted_senders(weight_ij: Tensor, values: Tensor, pairs: NeighbourPairs) -> Tensor:
    """``out[i] = sum_j weight_ij values[j]``: ``[E]`` weights, ``[N]`` or ``[N, C]`` values -> like ``values``.

    A sparse matrix-vector product over the pairs, e.g. ``sum_j A_ij p_j`` of a Jacobi sweep.
    Differentiable in both arguments.
    """
    if torch.compiler.is_compiling():
        csr = _compiled_csr(weight_ij, pairs, values.shape[0])
        if csr is not None and values.dtype == weight_ij.dtype:
            rows, sender_columns, _ = csr
            return torch.ops.torchsph.weighted_sender_sum(weight_ij, values, rows, sender_columns, pairs.receiver,
                                                          pairs.sender)
        rows = None
    else:
        rows = _row_pointer(weight_ij, pairs, values.shape[0])
    if rows is None or values.dtype != weight_ij.dtype or values.device != weight_ij.device:
        gathered = gather_rows(values, pairs.sender)
        weights = weight_ij if values.dim() == 1 else weight_ij.unsqueeze(1)
        return sum_over_neighbours(weights * gathered, pairs, values.shape[0])
    return _call(_WeightedSenderSum, (weight_ij, values), weight_ij, values, rows,
                 _sender_columns(pairs, rows.dtype), pairs)


def _call(function: type[torch.autograd.Function], differentiable: tuple[Tensor, ...], *args):
    """``function.apply(*args)``, or its ``forward`` alone where none of the ``differentiable``
    inputs has a derivative to trace: ``apply`` binds its arguments through ``inspect.signature``
    at every call (about 80 us, a tenth of a sum at 4e4 pairs)."""
    if any(tracks_derivatives(t) for t in differentiable):
        return function.apply(*args)
    return function.forward(*args)


def prepare_compiled_sums(pairs: NeighbourPairs) -> tuple[Tensor, ...]:
    """Build, outside a compiled region, what the compiled sums over ``pairs`` read: the receivers'
    row pointer, the senders as CSR columns and the pair indices ``0..E-1`` (int32 where they fit).
    Returns the ``[E]`` tensors among them (to be marked dynamic along E), or ``()`` where no CSR
    product applies (not the CPU, pairs not sorted by receiver: the compiled step keeps ``index_add``).
    """
    rows = receiver_row_pointer(pairs)
    if rows is None:
        return ()
    cache = pairs.index_cache
    columns = _sender_columns(pairs, rows.dtype)
    if cache.pair_columns is None:
        cache.pair_columns = torch.arange(pairs.num_pairs, dtype=rows.dtype, device=rows.device)
    return columns, cache.pair_columns


def _compiled_csr(values_ij: Tensor, pairs: NeighbourPairs, num_particles: int) -> tuple[Tensor, Tensor, Tensor] | None:
    """Under torch.compile: the CSR indices ``prepare_compiled_sums`` built (row pointer, sender
    columns, pair columns), or ``None`` (none built, or a dtype / size they do not serve)."""
    cache = pairs.index_cache
    rows, columns, pair_columns = cache.row_pointer, cache.sender_columns, cache.pair_columns
    if (not isinstance(rows, Tensor) or columns is None or pair_columns is None
            or values_ij.dtype not in (torch.float32, torch.float64) or num_particles != pairs.num_particles):
        return None
    return rows, columns, pair_columns


def _row_pointer(values_ij: Tensor, pairs: NeighbourPairs, num_particles: int) -> Tensor | None:
    """The receivers' CSR row pointer ``[N + 1]``, or ``None`` where a CSR product does not apply
    (not the CPU, torch.compile, another dtype than float32/64, unsorted or no pairs)."""
    if (values_ij.device.type != "cpu" or values_ij.dtype not in (torch.float32, torch.float64)
            or num_particles != pairs.num_particles or values_ij.shape[0] != pairs.num_pairs):
        return None
    return receiver_row_pointer(pairs)


def _sender_columns(pairs: NeighbourPairs, index_dtype: torch.dtype) -> Tensor:
    cache = pairs.index_cache
    if cache.sender_columns is None:
        cache.sender_columns = pairs.sender.to(index_dtype)
    return cache.sender_columns


def _csr(rows: Tensor, columns: Tensor, values: Tensor, size: tuple[int, int]) -> Tensor:
    with warnings.catch_warnings():
        # torch marks CSR tensors as beta; the product used here is its core operation.
        warnings.filterwarnings("ignore", message=".*[Ss]parse.*")
        return torch.sparse_csr_tensor(rows, columns, values, size=size)


def _row_sum_matrix(values_ij: Tensor, pairs: NeighbourPairs, num_particles: int) -> Tensor | None:
    """The receivers' ``[N, E]`` CSR incidence matrix in ``values_ij``'s dtype, or ``None``."""
    rows = _row_pointer(values_ij, pairs, num_particles)
    if rows is None:
        return None
    cache = pairs.index_cache
    matrix = cache.row_sum_matrix
    if matrix is None or matrix.dtype != values_ij.dtype:
        e = pairs.num_pairs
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
    def forward(weight_ij: Tensor, values: Tensor, rows: Tensor, columns: Tensor, pairs: NeighbourPairs) -> Tensor:
        n = values.shape[0]
        return _csr(rows, columns, weight_ij, (n, n)) @ values

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        weight_ij, values, rows, columns, pairs = inputs
        ctx.save_for_backward(weight_ij, values)
        ctx.save_for_forward(weight_ij, values)
        ctx.pairs = pairs
        ctx.csr = (rows, columns)

    @staticmethod
    def backward(ctx, grad: Tensor):
        weight_ij, values = ctx.saved_tensors
        grad_weight, grad_values = _weighted_sender_sum_grads(
            grad, weight_ij, values, ctx.pairs.receiver, ctx.pairs.sender, *ctx.needs_input_grad[:2])
        return grad_weight, grad_values, None, None, None

    @staticmethod
    def jvp(ctx, weight_tangent, values_tangent, *_):
        weight_ij, values = ctx.saved_tensors
        rows, columns = ctx.csr
        n = values.shape[0]
        out = None
        if weight_tangent is not None:
            out = _csr(rows, columns, weight_tangent, (n, n)) @ values
        if values_tangent is not None:
            term = _csr(rows, columns, weight_ij, (n, n)) @ values_tangent
            out = term if out is None else out + term
        return out


# The same products as operators for torch.compile: inductor fuses the pair arithmetic around them
# and calls them as they are (it has no CSR kernel; index_add, its own reduction, runs serially on
# the CPU). Their indices come from prepare_compiled_sums, built outside the compiled region.


@torch.library.custom_op("torchsph::receiver_sum", mutates_args=())
def _receiver_sum_op(values: Tensor, rows: Tensor, pair_columns: Tensor, receiver: Tensor) -> Tensor:
    e = values.shape[0]
    ones = torch.ones(e, dtype=values.dtype, device=values.device)
    return _csr(rows, pair_columns, ones, (rows.shape[0] - 1, e)) @ values


@_receiver_sum_op.register_fake
def _(values: Tensor, rows: Tensor, pair_columns: Tensor, receiver: Tensor) -> Tensor:
    return values.new_empty((rows.shape[0] - 1, *values.shape[1:]))


def _receiver_sum_setup(ctx, inputs, output) -> None:
    ctx.save_for_backward(inputs[3])


def _receiver_sum_backward(ctx, grad: Tensor):
    (receiver,) = ctx.saved_tensors
    return gather_rows(grad, receiver), None, None, None


_receiver_sum_op.register_autograd(_receiver_sum_backward, setup_context=_receiver_sum_setup)


@torch.library.custom_op("torchsph::weighted_sender_sum", mutates_args=())
def _weighted_sender_sum_op(weight: Tensor, values: Tensor, rows: Tensor, columns: Tensor, receiver: Tensor,
                            sender: Tensor) -> Tensor:
    n = values.shape[0]
    return _csr(rows, columns, weight, (n, n)) @ values


@_weighted_sender_sum_op.register_fake
def _(weight: Tensor, values: Tensor, rows: Tensor, columns: Tensor, receiver: Tensor, sender: Tensor) -> Tensor:
    return torch.empty_like(values)


def _weighted_sender_sum_setup(ctx, inputs, output) -> None:
    weight, values, _, _, receiver, sender = inputs
    ctx.save_for_backward(weight, values, receiver, sender)


def _weighted_sender_sum_backward(ctx, grad: Tensor):
    weight, values, receiver, sender = ctx.saved_tensors
    grad_weight, grad_values = _weighted_sender_sum_grads(grad, weight, values, receiver, sender, True, True)
    return grad_weight, grad_values, None, None, None, None


_weighted_sender_sum_op.register_autograd(_weighted_sender_sum_backward, setup_context=_weighted_sender_sum_setup)
