"""Tests for torchsph.sph.kernels (float64 unless a test says otherwise)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchsph.sph.kernels import (
    KERNELS,
    CubicSpline,
    Kernel,
    QuinticSpline,
    WendlandC2,
    WendlandC4,
    kernel_from_name,
)

F64 = torch.float64
KERNEL_CLASSES = [CubicSpline, QuinticSpline, WendlandC2, WendlandC4]
DIMS = [1, 2, 3]
H = 0.37  # deliberately != 1 so that wrong powers of h show up

REF_CSV = Path(__file__).resolve().parent.parent / "data" / "ref_kernels.csv"
CSV_NAME_TO_CLASS = {
    "cubic_spline_M4": CubicSpline,
    "quintic_spline_M6": QuinticSpline,
    "wendland_C2": WendlandC2,
    "wendland_C4": WendlandC4,
}

all_kernels = pytest.mark.parametrize("cls", KERNEL_CLASSES, ids=lambda c: c.name)
all_dims = pytest.mark.parametrize("dim", DIMS)


def _radii(k: Kernel, n: int = 4001) -> torch.Tensor:
    """Points strictly inside (0, support), including the spline knots."""
    r = torch.linspace(0.0, k.support_radius, n, dtype=F64)[1:-1]
    knots = torch.arange(1, int(round(k.support_radius / k.smoothing_length)), dtype=F64)
    return torch.cat([r, knots * k.smoothing_length])


# ----------------------------------------------------------------------------
# Independent reference shapes, written straight from docs/algorithms.md §5
# ----------------------------------------------------------------------------
def _ref_f(name: str, dim: int, q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if name == "cubic_spline":
        return np.where(
            q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, np.where(q < 2, 0.25 * (2 - q) ** 3, 0.0)
        )
    if name == "quintic_spline":
        return np.where(
            q < 1,
            (3 - q) ** 5 - 6 * (2 - q) ** 5 + 15 * (1 - q) ** 5,
            np.where(
                q < 2,
                (3 - q) ** 5 - 6 * (2 - q) ** 5,
                np.where(q < 3, (3 - q) ** 5, 0.0),
            ),
        )
    t = np.where(q < 2, 1 - q / 2, 0.0)
    if name == "wendland_c2":
        return t**3 * (1 + 1.5 * q) if dim == 1 else t**4 * (1 + 2 * q)
    if name == "wendland_c4":
        if dim == 1:
            return t**5 * (1 + 2.5 * q + 2 * q**2)
        return t**6 * (1 + 3 * q + 35 / 12 * q**2)
    raise AssertionError(name)


# ----------------------------------------------------------------------------
# Normalisation and reference constants
# ----------------------------------------------------------------------------
@all_kernels
@all_dims
def test_normalisation_integral(cls, dim):
    """Radial Gauss-Legendre quadrature of W over R^d equals 1."""
    k = cls(H, dim)
    nodes, weights = np.polynomial.legendre.leggauss(24)  # exact to degree 47
    n_pieces = int(round(k.support_radius / H))
    total = 0.0
    for p in range(n_pieces):  # piecewise polynomial between knots at multiples of h
        a, b = p * H, (p + 1) * H
        r = 0.5 * (b - a) * nodes + 0.5 * (a + b)
        wr = k.w(torch.from_numpy(r)).numpy()
        surface = {1: 2.0 * np.ones_like(r), 2: 2 * np.pi * r, 3: 4 * np.pi * r**2}[dim]
        total += 0.5 * (b - a) * np.sum(weights * wr * surface)
    assert total == pytest.approx(1.0, abs=1e-6)
    assert abs(total - 1.0) < 1e-12  # it is in fact exact to rounding


@all_kernels
@all_dims
def test_shape_matches_reference_formula(cls, dim):
    k = cls(H, dim)
    r = torch.cat([_radii(k, 501), torch.tensor([0.0, k.support_radius, 5.0], dtype=F64)])
    expected = k.sigma * _ref_f(cls.name, dim, r.numpy() / H)
    np.testing.assert_allclose(k.w(r).numpy(), expected, rtol=1e-12, atol=1e-14 * k.w_zero)


def _read_ref_csv() -> list[dict[str, str]]:
    with REF_CSV.open(newline="") as fh:
        lines = [ln for ln in fh if not ln.lstrip().startswith("#")]
    return list(csv.DictReader(lines))


def test_reference_csv_has_source_lines():
    head = REF_CSV.read_text().splitlines()[0]
    assert head.startswith("# source:")


@pytest.mark.parametrize(
    "row",
    [row for row in _read_ref_csv() if row["kernel"] in CSV_NAME_TO_CLASS],
    ids=lambda row: f"{row['kernel']}-{row['dim']}d",
)
def test_sigma_matches_reference_csv(row):
    cls = CSV_NAME_TO_CLASS[row["kernel"]]
    dim = int(row["dim"])
    k = cls(H, dim)
    expected = float(row["sigma_times_h_pow_d"])
    # The csv stores 10 decimals, so compare to that precision as well as 1e-9 rel.
    assert k.sigma * H**dim == pytest.approx(expected, rel=1e-9, abs=5e-11)
    assert k.support_radius / H == pytest.approx(float(row["support_radius_over_h"]))


def test_reference_csv_covers_all_kernels_and_dims():
    seen = {
        (CSV_NAME_TO_CLASS[row["kernel"]], int(row["dim"]))
        for row in _read_ref_csv()
        if row["kernel"] in CSV_NAME_TO_CLASS
    }
    assert seen == {(c, d) for c in KERNEL_CLASSES for d in DIMS}


# ----------------------------------------------------------------------------
# Derivatives, sign and support
# ----------------------------------------------------------------------------
@all_kernels
@all_dims
def test_dw_dr_matches_autograd(cls, dim):
    k = cls(H, dim)
    r = _radii(k).requires_grad_(True)
    (auto,) = torch.autograd.grad(k.w(r).sum(), r)
    analytic = k.dw_dr(r.detach())
    scale = analytic.abs().max().item()
    torch.testing.assert_close(analytic, auto, rtol=1e-10, atol=1e-12 * scale)


@all_kernels
@all_dims
def test_dw_dr_over_r_is_the_quotient_and_its_limit_at_zero(cls, dim):
    k = cls(H, dim)
    r = _radii(k)
    r = r[r > 0]
    quotient = k.dw_dr(r) / r
    torch.testing.assert_close(k.dw_dr_over_r(r), quotient, rtol=1e-12, atol=1e-12 * quotient.abs().max().item())
    at_zero = k.dw_dr_over_r(torch.zeros(1, dtype=F64))
    assert torch.isfinite(at_zero).all()
    # The Wendland closed forms give the limit r -> 0 (here from r = 1e-6 h); the default form gives 0.
    near = k.dw_dr(torch.tensor([1e-6 * H], dtype=F64)) / (1e-6 * H)
    expected = near if isinstance(k, (WendlandC2, WendlandC4)) else torch.zeros(1, dtype=F64)
    torch.testing.assert_close(at_zero, expected, rtol=1e-5, atol=0.0)


@all_kernels
@all_dims
def test_w_and_dw_dr_over_r_together_equal_each_alone(cls, dim):
    k = cls(H, dim)
    r = torch.cat([torch.zeros(1, dtype=F64), _radii(k), k.support_radius * torch.tensor([1.0, 1.5], dtype=F64)])
    w, dwr = k.w_and_dw_dr_over_r(r)
    torch.testing.assert_close(w, k.w(r), rtol=1e-14, atol=1e-14 * k.w_zero)
    torch.testing.assert_close(dwr, k.dw_dr_over_r(r), rtol=1e-14, atol=1e-14 * k.dw_dr_over_r(r).abs().max().item())
    assert torch.all(w[-2:] == 0) and torch.all(dwr[-2:] == 0)  # exactly zero from the support on


@all_kernels
@all_dims
def test_sign_and_compact_support(cls, dim):
    k = cls(H, dim)
    inside = torch.cat([torch.zeros(1, dtype=F64), _radii(k)])
    outside = k.support_radius * torch.tensor([1.0, 1.0 + 1e-12, 1.001, 1.5, 10.0, 1e6], dtype=F64)
    assert torch.all(k.w(inside) >= 0)
    assert torch.all(k.w(inside[:-1][inside[:-1] < k.support_radius * 0.999]) > 0)
    assert torch.all(k.dw_dr(inside) <= 0)
    assert torch.all(k.w(outside) == 0)
    assert torch.all(k.dw_dr(outside) == 0)
    r_vec = torch.zeros(outside.numel(), dim, dtype=F64)
    r_vec[:, 0] = outside
    assert torch.all(k.grad_w(r_vec, outside) == 0)


@all_kernels
@all_dims
def test_scalar_properties(cls, dim):
    k = cls(H, dim)
    assert k.smoothing_length == H and isinstance(k.smoothing_length, float)
    assert k.dim == dim and isinstance(k.dim, int)
    assert k.support_radius == pytest.approx((3.0 if cls is QuinticSpline else 2.0) * H)
    assert isinstance(k.sigma, float) and k.sigma > 0
    assert k.w_zero == pytest.approx(k.w(torch.zeros(1, dtype=F64)).item(), rel=1e-14)
    assert KERNELS[k.name] is cls
    assert k.dw_dr(torch.zeros(1, dtype=F64)).item() == 0.0


@all_kernels
@all_dims
def test_grad_w_direction_and_magnitude(cls, dim):
    k = cls(H, dim)
    gen = torch.Generator().manual_seed(1234)
    span = 2.2 * k.support_radius / math.sqrt(dim)  # some pairs fall outside the support
    r_ij = (torch.rand(200, dim, generator=gen, dtype=F64) - 0.5) * span
    dist = torch.linalg.vector_norm(r_ij, dim=1)
    g = k.grad_w(r_ij, dist)
    assert g.shape == (200, dim)
    expected = k.dw_dr(dist)[:, None] * r_ij / dist[:, None]
    torch.testing.assert_close(g, expected, rtol=1e-12, atol=1e-14 * k.sigma / H)
    # grad_w is the gradient of W(|x_i - x_j|) with respect to x_i
    x = r_ij.clone().requires_grad_(True)
    (auto,) = torch.autograd.grad(k.w(torch.linalg.vector_norm(x, dim=1)).sum(), x)
    torch.testing.assert_close(g, auto, rtol=1e-10, atol=1e-12 * k.sigma / H)


@all_kernels
@all_dims
def test_grad_w_safe_at_zero_distance(cls, dim):
    k = cls(H, dim)
    r0 = torch.zeros(3, dim, dtype=F64)
    r0[2, 0] = 0.5 * H  # one regular row alongside the singular ones
    # (a) dist derived from r_ij with autograd through the norm
    r = r0.clone().requires_grad_(True)
    dist = torch.linalg.vector_norm(r, dim=1)
    g = k.grad_w(r, dist)
    assert torch.all(torch.isfinite(g))
    assert torch.all(g[:2] == 0)
    (gr,) = torch.autograd.grad(g.sum(), r)
    assert torch.all(torch.isfinite(gr))
    # (b) r_ij and dist as independent leaves
    r = r0.clone().requires_grad_(True)
    dist = torch.linalg.vector_norm(r0, dim=1).requires_grad_(True)
    g = k.grad_w(r, dist)
    gr, gd = torch.autograd.grad((g * g).sum() + g.sum(), (r, dist))
    assert torch.all(torch.isfinite(gr)) and torch.all(torch.isfinite(gd))


# ----------------------------------------------------------------------------
# Lattice sums
# ----------------------------------------------------------------------------
# Measured |sum_j V W_ij - 1| on a cubic lattice at a lattice point (float64; the
# value depends only on h/dx).  Tolerances are ~2x these.  The Wendland kernels
# over-estimate (positive bias from the large self-contribution W(0) at few
# neighbours, cf. Dehnen & Aly 2012) and approach 1 as h/dx grows.
#   kernel          h/dx   2D          3D
#   cubic_spline    1.3   -5.32e-05   -2.74e-03
#   quintic_spline  1.0   +6.32e-05   -2.00e-05
#   wendland_c2     1.3   +1.047e-02  +9.50e-03
#   wendland_c2     2.0   +1.21e-03   +5.49e-04
#   wendland_c4     1.3   +8.46e-03   +8.55e-03
#   wendland_c4     2.0   +4.16e-04   +3.06e-04
LATTICE_CASES = [
    (CubicSpline, 1.3, {2: 1.2e-4, 3: 6e-3}),
    (QuinticSpline, 1.0, {2: 1.3e-4, 3: 5e-5}),
    (WendlandC2, 1.3, {2: 2.1e-2, 3: 1.9e-2}),
    (WendlandC2, 2.0, {2: 2.5e-3, 3: 1.1e-3}),
    (WendlandC4, 1.3, {2: 1.7e-2, 3: 1.7e-2}),
    (WendlandC4, 2.0, {2: 8.5e-4, 3: 6.2e-4}),
]


def _lattice_offsets(support: float, dx: float, dim: int) -> torch.Tensor:
    """All lattice points x_j = dx * n (n integer) within a cube covering the support."""
    n = math.ceil(support / dx) + 1
    ax = torch.arange(-n, n + 1, dtype=F64) * dx
    return torch.stack(torch.meshgrid(*([ax] * dim), indexing="ij"), dim=-1).reshape(-1, dim)


@pytest.mark.parametrize(
    "cls,h_over_dx,tol", LATTICE_CASES, ids=lambda v: getattr(v, "name", str(v))
)
@pytest.mark.parametrize("dim", [2, 3])
def test_lattice_sums(cls, h_over_dx, tol, dim):
    dx = 0.037
    k = cls(h_over_dx * dx, dim)
    x_i = torch.zeros(dim, dtype=F64)  # interior lattice point; the cube covers the support
    x_j = _lattice_offsets(k.support_radius, dx, dim)
    r_ij = x_i - x_j
    dist = torch.linalg.vector_norm(r_ij, dim=1)
    vol = dx**dim
    s = (vol * k.w(dist)).sum().item()
    assert abs(s - 1.0) < tol[dim], f"sum V W - 1 = {s - 1.0:+.3e}"
    grad_sum = (vol * k.grad_w(r_ij, dist)).sum(dim=0)
    # dimensionless: h * sum V grad W is O(1) per term; symmetry cancels it exactly
    assert torch.all((k.smoothing_length * grad_sum).abs() < 1e-12), grad_sum


# ----------------------------------------------------------------------------
# dtype / device
# ----------------------------------------------------------------------------
_devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", _devices)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@all_kernels
@all_dims
def test_dtype_and_device_preserved(cls, dim, dtype, device):
    k = cls(H, dim)
    r_ij = torch.rand(17, dim, dtype=dtype, device=device) * k.support_radius
    r_ij[0] = 0
    dist = torch.linalg.vector_norm(r_ij, dim=1)
    for out in (k.w(dist), k.dw_dr(dist), k.grad_w(r_ij, dist)):
        assert out.dtype == dtype
        assert out.device == dist.device
        assert torch.all(torch.isfinite(out))
    if dtype == torch.float32:
        ref = k.w(dist.double())
        torch.testing.assert_close(k.w(dist).double(), ref, rtol=1e-5, atol=1e-6 * k.w_zero)


# ----------------------------------------------------------------------------
# Construction and lookup
# ----------------------------------------------------------------------------
@all_kernels
@pytest.mark.parametrize(
    "bad_h", [0.0, -1.0, float("nan"), float("inf"), -float("inf"), True, "x", None]
)
def test_bad_smoothing_length(cls, bad_h):
    with pytest.raises(ValueError, match="smoothing_length") as excinfo:
        cls(bad_h, 2)
    assert "> 0" in str(excinfo.value)


@all_kernels
@pytest.mark.parametrize("bad_dim", [0, 4, -1, 2.0, True, "2", None])
def test_bad_dim(cls, bad_dim):
    with pytest.raises(ValueError, match="dim"):
        cls(0.1, bad_dim)


def test_int_and_numpy_args_accepted():
    k = WendlandC2(1, np.int64(3))
    assert k.smoothing_length == 1.0 and isinstance(k.smoothing_length, float)
    assert k.dim == 3 and type(k.dim) is int


def test_base_class_is_abstract():
    with pytest.raises(TypeError):
        Kernel(0.1, 2)


def test_registry_names():
    assert set(KERNELS) == {"cubic_spline", "quintic_spline", "wendland_c2", "wendland_c4"}
    for name, cls in KERNELS.items():
        assert cls.name == name
        assert name == name.lower()


@pytest.mark.parametrize("name", sorted(KERNELS))
def test_kernel_from_name(name):
    k = kernel_from_name(name, 0.02, 2)
    assert isinstance(k, KERNELS[name])
    assert k.smoothing_length == 0.02 and k.dim == 2


def test_kernel_from_name_unknown():
    with pytest.raises(ValueError) as excinfo:
        kernel_from_name("nope", 0.1, 2)
    msg = str(excinfo.value)
    assert "nope" in msg
    for name in KERNELS:
        assert name in msg


def test_kernel_from_name_validates_args():
    with pytest.raises(ValueError, match="smoothing_length"):
        kernel_from_name("cubic_spline", -0.1, 2)
    with pytest.raises(ValueError, match="dim"):
        kernel_from_name("cubic_spline", 0.1, 5)


@all_kernels
@all_dims
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_exact_zero_at_support_and_origin_for_many_h(cls, dim, dtype):
    """W, dW/dr vanish exactly at r = support_radius for any h (no 1-ulp leak
    from rounding q = r/h), and dW/dr(0) == 0 exactly."""
    rng = np.random.default_rng(7)
    for h in 10.0 ** rng.uniform(-5, 1, 40):
        k = cls(float(h), dim)
        r = torch.tensor(
            [k.support_radius, np.nextafter(k.support_radius, np.inf), 0.0], dtype=dtype
        )
        w, dw = k.w(r), k.dw_dr(r)
        assert torch.all(w[:2] == 0) and torch.all(dw == 0), (h, w, dw)
        assert torch.all(torch.isfinite(w)) and w[2] > 0
