"""sum_over_neighbours against a per-particle loop, on both of its paths."""

import dataclasses

import pytest
import torch

from torchsph.backend import fast_paths_enabled
from torchsph.neighbours import NeighbourPairs, find_pairs
from torchsph.sph.scatter import sum_over_neighbours, sum_weighted_senders, weighted_senders

# The CSR products are the CPU fast path: tests of their internals do not apply to the reference path.
fast_path_only = pytest.mark.skipif(not fast_paths_enabled(), reason="tests the CPU fast path (reference forced)")


def _cloud(n=300, d=2, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, d, generator=g, dtype=dtype) * 6.0
    return find_pairs(x, cutoff=1.0)


def _loop_sum(values, pairs, n):
    out = torch.zeros((n, *values.shape[1:]), dtype=torch.float64)
    for e in range(pairs.num_pairs):
        out[int(pairs.receiver[e])] += values[e].double()
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("trailing", [(), (2,), (3,), (2, 3)])
def test_sum_equals_a_loop_over_pairs(dtype, trailing):
    pairs = _cloud(dtype=dtype)
    values = torch.randn(pairs.num_pairs, *trailing, dtype=dtype, generator=torch.Generator().manual_seed(1))
    got = sum_over_neighbours(values, pairs, pairs.num_particles)
    assert got.shape == (pairs.num_particles, *trailing) and got.dtype == dtype
    # float32: each sum of ~30 terms of size 1 rounds to a few ulps
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(got.double(), _loop_sum(values, pairs, pairs.num_particles), rtol=0, atol=tol)
    # On the CPU's fast path the sum was the CSR product; on the reference path index_add.
    assert (pairs.index_cache.row_sum_matrix is not None) == fast_paths_enabled()


def test_unsorted_pairs_fall_back_to_index_add():
    pairs = _cloud()
    perm = torch.randperm(pairs.num_pairs, generator=torch.Generator().manual_seed(2))
    shuffled = NeighbourPairs(pairs.receiver[perm], pairs.sender[perm], pairs.r_ij[perm], pairs.dist[perm],
                              pairs.num_particles, pairs.cutoff)
    values = torch.randn(pairs.num_pairs, 2, dtype=torch.float64)
    torch.testing.assert_close(sum_over_neighbours(values[perm], shuffled, pairs.num_particles),
                               sum_over_neighbours(values, pairs, pairs.num_particles), rtol=0, atol=1e-12)
    assert shuffled.index_cache.row_sum_matrix is None


@fast_path_only
def test_the_cache_is_shared_by_reevaluations_and_follows_the_dtype():
    pairs = _cloud()
    sum_over_neighbours(pairs.dist, pairs, pairs.num_particles)
    matrix = pairs.index_cache.row_sum_matrix
    moved = pairs.at(torch.rand(pairs.num_particles, 2, dtype=torch.float64))
    assert moved.index_cache is pairs.index_cache
    sum_over_neighbours(moved.dist, moved, moved.num_particles)
    assert moved.index_cache.row_sum_matrix is matrix
    sum_over_neighbours(moved.dist.float(), moved, moved.num_particles)
    assert moved.index_cache.row_sum_matrix.dtype == torch.float32


def test_empty_and_single_particle():
    x = torch.zeros(1, 2, dtype=torch.float64)
    pairs = find_pairs(x, cutoff=1.0)
    out = sum_over_neighbours(pairs.dist, pairs, 1)
    assert out.shape == (1,) and float(out) == 0.0


def test_gradients_first_second_and_forward_mode():
    pairs = _cloud(n=40)
    values = torch.randn(pairs.num_pairs, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: sum_over_neighbours(v, pairs, pairs.num_particles), (values,))
    assert torch.autograd.gradgradcheck(lambda v: sum_over_neighbours(v, pairs, pairs.num_particles) ** 2,
                                        (values,))
    tangent = torch.randn_like(values)
    with torch.autograd.forward_ad.dual_level():
        dual = torch.autograd.forward_ad.make_dual(values.detach(), tangent)
        jvp = torch.autograd.forward_ad.unpack_dual(sum_over_neighbours(dual, pairs, pairs.num_particles)).tangent
    torch.testing.assert_close(jvp, sum_over_neighbours(tangent, dataclasses.replace(pairs), pairs.num_particles))


@fast_path_only
def test_the_compiled_sums_equal_index_add_bitwise_and_have_its_gradients():
    """Under torch.compile the sums are segment sums over the receivers' rows, each row summed in
    order from 0: index_add's arithmetic exactly (the reference path), with the adjoints of a sum."""
    from torchsph.sph.scatter import prepare_compiled_sums, sum_weighted_senders

    pairs = _cloud()
    n = pairs.num_particles
    assert prepare_compiled_sums(pairs) == () and isinstance(pairs.index_cache.row_pointer, torch.Tensor)
    g = torch.Generator().manual_seed(3)
    values = torch.randn(pairs.num_pairs, 3, dtype=torch.float64, generator=g)
    weight = torch.randn(pairs.num_pairs, dtype=torch.float64, generator=g)
    node = torch.randn(n, 2, dtype=torch.float64, generator=g)

    def sums(v, w, x):
        return sum_over_neighbours(v, pairs, n), sum_weighted_senders(w, x, pairs)

    compiled = torch.compile(sums, backend="aot_eager", fullgraph=True)
    summed, weighted = compiled(values, weight, node)
    assert torch.equal(summed, values.new_zeros(n, 3).index_add(0, pairs.receiver, values))
    assert torch.equal(weighted, node.new_zeros(n, 2).index_add(0, pairs.receiver,
                                                                 weight.unsqueeze(1) * node[pairs.sender]))
    leaves = [t.clone().requires_grad_() for t in (values[:, :2], weight, node)]
    got = torch.autograd.grad(sum((o * o).sum() for o in compiled(*leaves)), leaves)
    want = torch.autograd.grad(sum((o * o).sum() for o in sums(*leaves)), leaves)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_unsorted_pairs_prepare_no_compiled_sums():
    from torchsph.sph.scatter import prepare_compiled_sums

    pairs = _cloud()
    perm = torch.randperm(pairs.num_pairs, generator=torch.Generator().manual_seed(5))
    shuffled = NeighbourPairs(pairs.receiver[perm], pairs.sender[perm], pairs.r_ij[perm], pairs.dist[perm],
                              pairs.num_particles, pairs.cutoff)
    assert prepare_compiled_sums(shuffled) == ()
    assert shuffled.index_cache.row_pointer is False  # no row pointer: the compiled sums keep index_add


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("columns", [(), (3,)])
def test_weighted_senders_is_sum_weighted_senders_for_each_value(dtype, columns):
    """The product made once for many values (a Jacobi solve's sweeps) gives each value's
    ``sum_weighted_senders``, bitwise, on either path; values with a derivative get their gradient."""
    pairs = _cloud(dtype=dtype)
    g = torch.Generator().manual_seed(4)
    weight = torch.randn(pairs.num_pairs, generator=g, dtype=dtype)
    product = weighted_senders(weight, pairs)
    for _ in range(3):
        values = torch.randn(pairs.num_particles, *columns, generator=g, dtype=dtype)
        assert torch.equal(product(values), sum_weighted_senders(weight, values, pairs))
    traced = torch.randn(pairs.num_particles, *columns, generator=g, dtype=dtype, requires_grad=True)
    product(traced).sum().backward()
    expected = torch.zeros_like(traced).index_add(0, pairs.sender, (weight if not columns else weight[:, None])
                                                  .expand(pairs.num_pairs, *columns))
    torch.testing.assert_close(traced.grad, expected)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("columns", [(), (3,)])
def test_weighted_senders_plus_is_the_sum_plus_the_product(dtype, columns):
    """``product(values, plus=b)`` is ``b + product(values)``, bitwise, on either path (the CSR path
    adds ``b`` in its matrix-vector product); with a derivative to trace, both inputs get theirs."""
    pairs = _cloud(dtype=dtype)
    g = torch.Generator().manual_seed(5)
    weight = torch.randn(pairs.num_pairs, generator=g, dtype=dtype)
    product = weighted_senders(weight, pairs)
    for scale in (1.0, 1e-6, 1e6):
        values = torch.randn(pairs.num_particles, *columns, generator=g, dtype=dtype)
        plus = scale * torch.randn(pairs.num_particles, *columns, generator=g, dtype=dtype)
        assert torch.equal(product(values, plus=plus), plus + sum_weighted_senders(weight, values, pairs))
    assert torch.equal(product(values, plus=None), product(values))
    traced = torch.randn(pairs.num_particles, *columns, generator=g, dtype=dtype, requires_grad=True)
    traced_plus = torch.randn(pairs.num_particles, *columns, generator=g, dtype=dtype, requires_grad=True)
    product(traced, plus=traced_plus).sum().backward()
    assert torch.equal(traced_plus.grad, torch.ones_like(traced_plus))
    assert traced.grad is not None
