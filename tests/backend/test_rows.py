"""Row gathers and row scalings through complex views equal the plain torch operations."""

import math

import pytest
import torch

from torchsph.backend import cpu as rows_module
from torchsph.neighbours import distance_sq_threshold
from torchsph.backend import gather_rows, gather_values, indices_at_most, scaled_rows, true_indices, where_rows


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _rows(n, d, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, d, generator=g, dtype=torch.float64).to(dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_gather_rows_equals_index_select_bitwise(dtype, d):
    values = _rows(500, d, dtype)
    index = torch.randint(0, 500, (4000,), generator=torch.Generator().manual_seed(1))
    assert torch.equal(gather_rows(values, index), values.index_select(0, index))
    assert gather_rows(values, index).is_contiguous()


@pytest.fixture(params=[1, 2, 3], ids=lambda t: f"threads{t}")
def threads(request):
    """Each test once per torch thread count (the gather splits its work into one row per thread)."""
    before = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(before)


@pytest.mark.parametrize("dtype", [torch.complex128, torch.float32, torch.int32, torch.int64])
@pytest.mark.parametrize("index_dtype", [torch.int32, torch.int64])
@pytest.mark.parametrize("size", [0, 5, rows_module._PARALLEL_GATHER + 3, 3 * rows_module._PARALLEL_GATHER])
def test_gather_values_equals_index_select_bitwise(dtype, index_dtype, size, threads):
    """Sizes below and above the parallel split, and not divisible by the thread count."""
    gen = torch.Generator().manual_seed(size + 7)
    values = (torch.randn(1000, generator=gen, dtype=torch.float64) * 100).to(dtype)
    index = torch.randint(0, 1000, (size,), generator=gen).to(index_dtype)
    expected = torch.index_select(values, 0, index)
    got = gather_values(values, index)
    assert got.dtype == dtype and got.is_contiguous() and torch.equal(got, expected)
    out = torch.full((size + 4,), 7, dtype=dtype)
    view = out[2: size + 2]
    assert gather_values(values, index, out=view) is view
    assert torch.equal(out[2: size + 2], expected)
    assert bool((out[:2] == 7).all() and (out[size + 2:] == 7).all())


def test_long_gathers_differentiate_as_index_select(threads):
    """Above the parallel split the gradient is accumulated per thread's row, then summed: the same
    sums in another order (float64: to 1e-14 relative)."""
    values = _rows(3000, 2, torch.float64).requires_grad_()
    n = 2 * rows_module._PARALLEL_GATHER + 1
    index = torch.randint(0, 3000, (n,), generator=torch.Generator().manual_seed(8))
    weight = _rows(n, 2, torch.float64, seed=9)
    fast, = torch.autograd.grad((gather_rows(values, index) * weight).sum(), values)
    plain, = torch.autograd.grad((values.index_select(0, index) * weight).sum(), values)
    torch.testing.assert_close(fast, plain, rtol=1e-14, atol=1e-12)
    column = values[:, 0].detach().clone().requires_grad_()
    fast, = torch.autograd.grad((gather_values(column, index) * weight[:, 0]).sum(), column)
    plain, = torch.autograd.grad((column.index_select(0, index) * weight[:, 0]).sum(), column)
    torch.testing.assert_close(fast, plain, rtol=1e-14, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.bool, torch.float32, torch.float64])
def test_long_gathers_of_per_particle_values_equal_index_select(dtype, threads):
    """The solver's per-particle gathers (``gather_rows`` of ``[N]`` values, long pair lists): the
    same values for any dtype and for an index that is a strided view."""
    gen = torch.Generator().manual_seed(11)
    values = torch.randn(2000, generator=gen, dtype=torch.float64).to(dtype)
    index = torch.randint(0, 2000, (2 * (rows_module._PARALLEL_GATHER + 5),), generator=gen)[::2]
    assert not index.is_contiguous()
    got = gather_rows(values, index)
    assert got.dtype == dtype and torch.equal(got, values.index_select(0, index))


def test_gather_rows_of_views_that_cannot_be_complex():
    base = _rows(500, 4, torch.float32)
    index = torch.arange(499, -1, -3)
    for view in (base[:, 1:3], base[:, ::2], base.t()[:2].t(), base[1:, :2].contiguous()[::2]):
        assert torch.equal(gather_rows(view, index.clamp_max(view.shape[0] - 1)),
                           view.index_select(0, index.clamp_max(view.shape[0] - 1)))


def test_gather_rows_of_scalars_and_empty_index():
    values = torch.arange(10.0)
    assert torch.equal(gather_rows(values, torch.tensor([3, 1])), torch.tensor([3.0, 1.0]))
    assert gather_rows(_rows(10, 2, torch.float32), torch.empty(0, dtype=torch.long)).shape == (0, 2)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("d", [2, 3])
def test_scaled_rows_equals_the_broadcast_product_bitwise(dtype, d):
    vectors = _rows(3000, d, dtype)
    scale = _rows(3000, 1, dtype, seed=2).squeeze(1)
    assert torch.equal(scaled_rows(scale, vectors), scale.unsqueeze(1) * vectors)


def test_scaled_rows_of_a_view_and_of_zero_rows():
    base = _rows(200, 3, torch.float32)
    scale = torch.linspace(-1.0, 1.0, 200)
    assert torch.equal(scaled_rows(scale, base[:, :2]), scale.unsqueeze(1) * base[:, :2])
    assert scaled_rows(torch.empty(0), torch.empty(0, 2)).shape == (0, 2)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_where_rows_equals_the_broadcast_where_bitwise(dtype, d):
    rows = _rows(3000, d, dtype)
    other = _rows(3000, d, dtype, seed=8)
    rows[5, 0], rows[6, -1] = -0.0, math.nan  # signed zeros and NaNs are kept as they are
    mask = _rows(3000, 1, torch.float64, seed=9).squeeze(1) > 0
    col = mask.unsqueeze(1)
    for a, b in [(where_rows(mask, rows, other), torch.where(col, rows, other)),
                 (where_rows(mask, rows, 0.0), torch.where(col, rows, torch.zeros_like(rows))),
                 (where_rows(mask, rows, other[0]), torch.where(col, rows, other[0])),  # one row for all
                 (where_rows(mask[:2000], rows[1000:], other[:2000]), torch.where(col[:2000], rows[1000:], other[:2000]))]:
        assert a.dtype == b.dtype and a.shape == b.shape
        assert torch.equal(a.view(torch.int64 if dtype == torch.float64 else torch.int32),
                           b.view(torch.int64 if dtype == torch.float64 else torch.int32))


def test_where_rows_of_views_that_cannot_be_complex_and_of_no_rows():
    base = _rows(200, 3, torch.float64)
    mask = torch.arange(200) % 3 == 0
    assert torch.equal(where_rows(mask, base[:, 1:], base[:, :2]), torch.where(mask[:, None], base[:, 1:], base[:, :2]))
    assert torch.equal(where_rows(mask, base[:, ::2], 1.5), torch.where(mask[:, None], base[:, ::2], 1.5))
    assert where_rows(torch.zeros(0, dtype=torch.bool), torch.empty(0, 2), 0.0).shape == (0, 2)


def test_where_rows_gradients_equal_those_of_the_broadcast_where():
    for dtype in (torch.float32, torch.float64):
        rows = _rows(300, 2, dtype).requires_grad_()
        other = _rows(300, 2, dtype, seed=10).requires_grad_()
        mask = _rows(300, 1, torch.float64, seed=11).squeeze(1) > 0
        weight = _rows(300, 2, dtype, seed=12)
        fast = torch.autograd.grad((where_rows(mask, rows, other) * weight).sum(), (rows, other))
        plain = torch.autograd.grad((torch.where(mask[:, None], rows, other) * weight).sum(), (rows, other))
        for a, b in zip(fast, plain):
            assert torch.equal(a, b)
    rows = _rows(20, 2, torch.float64).requires_grad_()
    other = _rows(20, 2, torch.float64, seed=13).requires_grad_()
    mask = torch.arange(20) % 2 == 0
    assert torch.autograd.gradcheck(lambda a, b: where_rows(mask, a, b), (rows, other))


def test_gradients_equal_those_of_the_plain_operations():
    for dtype in (torch.float32, torch.float64):
        values = _rows(50, 2, dtype).requires_grad_()
        scale = _rows(300, 1, dtype, seed=3).squeeze(1).requires_grad_()
        index = torch.randint(0, 50, (300,), generator=torch.Generator().manual_seed(4))
        weight = _rows(300, 2, dtype, seed=5)
        fast = torch.autograd.grad((scaled_rows(scale, gather_rows(values, index)) * weight).sum(), (values, scale))
        plain = torch.autograd.grad(((scale.unsqueeze(1) * values.index_select(0, index)) * weight).sum(),
                                    (values, scale))
        for a, b in zip(fast, plain):
            torch.testing.assert_close(a, b, rtol=1e-6 if dtype == torch.float32 else 1e-14, atol=0.0)


def test_gradcheck_float64():
    values = _rows(20, 2, torch.float64).requires_grad_()
    scale = _rows(60, 1, torch.float64, seed=6).squeeze(1).requires_grad_()
    index = torch.randint(0, 20, (60,), generator=torch.Generator().manual_seed(7))
    assert torch.autograd.gradcheck(lambda v, s: scaled_rows(s, gather_rows(v, index)), (values, scale))


@pytest.mark.parametrize("n", [0, 1, 7, 100_003])
def test_true_indices_match_nonzero(n):
    """numpy's ``flatnonzero`` on the CPU against ``torch.nonzero``."""
    mask = torch.rand(n, generator=_gen(n)) < 0.4
    got = true_indices(mask)
    assert got.dtype == torch.int64 and torch.equal(got, torch.nonzero(mask).view(-1))


def test_selections_inside_a_torch_func_transform():
    """Under ``torch.func.grad`` the mask and the values are wrapped tensors (numpy cannot read them):
    both selections keep torch, and the selected values differentiate as with ``torch.nonzero``."""
    x = torch.linspace(-1.0, 1.0, 11, dtype=torch.float64)
    bound = torch.tensor(0.5, dtype=torch.float64)

    def above_zero(v):
        return (v[true_indices(v > 0)] ** 2).sum()

    def at_most_bound(v):
        return (v[indices_at_most(v, bound)] ** 2).sum()

    assert torch.allclose(torch.func.grad(above_zero)(x), torch.where(x > 0, 2 * x, 0.0))
    assert torch.allclose(torch.func.grad(at_most_bound)(x), torch.where(x <= bound, 2 * x, 0.0))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.int64])
def test_indices_at_most_match_torch(dtype):
    """The filter's numpy comparison against ``torch.le`` and ``torch.nonzero``, at the bound itself
    and next to it (a comparison in another dtype would move values across the bound)."""
    if dtype.is_floating_point:
        bound = distance_sq_threshold(1.3, dtype)
        near = torch.tensor([bound.item()], dtype=dtype)
        ladder = [near]
        for direction in (-math.inf, math.inf):
            step = near
            for _ in range(3):
                step = torch.nextafter(step, torch.tensor(direction, dtype=dtype))
                ladder.append(step)
        values = torch.cat(ladder + [torch.rand(5000, generator=_gen(5), dtype=dtype) * 3.4])
    else:
        bound = torch.tensor(999)
        values = torch.randint(0, 2000, (5000,), generator=_gen(6))
    mask = torch.empty(values.shape, dtype=torch.bool)
    got = indices_at_most(values, bound, mask)
    assert torch.equal(mask, values <= bound)
    assert got.dtype == torch.int64 and torch.equal(got, torch.nonzero(values <= bound).view(-1))
