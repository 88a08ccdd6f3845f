"""Row gathers and row scalings through complex views equal the plain torch operations."""

import pytest
import torch

from torchsph.neighbours.rows import gather_rows, scaled_rows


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
