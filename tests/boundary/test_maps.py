"""Tests for torchsph.boundary.maps (float64).

References are independent of the map code: 1D adaptive integrals (scipy ``quad``) of the
analytic solid fraction on circles / spheres of radius rho about the point, for a plane and for a
disk; brute-force kernel sums over particle lattices; closed forms of cap volumes.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
from scipy import integrate

import torchsph.boundary.maps as maps_module
from torchsph.boundary.maps import (
    boundary_density,
    boundary_values_by_quadrature,
    boundary_values_by_trilinear_cells,
    build_map,
    closest_surface_point,
    map_key,
    support_quadrature,
    trilinear_cell_integral,
)
from torchsph.boundary.sdf import Box, Circle, HalfSpace, Posed, Sphere, TriangleMesh3D, rotation_matrix_2d
from torchsph.sph.kernels import CubicSpline, QuinticSpline, WendlandC2, WendlandC4

F64 = torch.float64
ALL_KERNELS = [CubicSpline, QuinticSpline, WendlandC2, WendlandC4]


def _w(kernel, rho: float) -> float:
    return float(kernel.w(torch.tensor([rho], dtype=F64))[0])


def _radial_reference(kernel, kind: str, solid_fraction) -> float:
    """``∫_0^r g(rho) A(rho) d rho``: ``A`` the measure of the solid part of the sphere of radius rho."""
    g = (lambda rho: _w(kernel, rho)) if kind == "density" else (lambda rho: 1.0)
    h = kernel.smoothing_length
    knots = [k * h for k in range(1, int(round(kernel.support_radius / h)))]
    return integrate.quad(lambda rho: g(rho) * solid_fraction(rho), 0.0, kernel.support_radius,
                          points=knots or None, epsabs=1e-14, epsrel=1e-12, limit=400)[0]


def _plane_reference(kernel, kind: str, s: float) -> float:
    """Solid ``phi < 0`` of a plane at signed distance ``s >= 0`` below the point."""
    if kernel.dim == 2:
        frac = lambda rho: 2.0 * rho * math.acos(s / rho) if rho > s else 0.0  # noqa: E731
    else:
        frac = lambda rho: 2.0 * math.pi * rho * (rho - s) if rho > s else 0.0  # noqa: E731
    return _radial_reference(kernel, kind, frac)


def _disk_reference(kernel, kind: str, distance: float, radius: float) -> float:
    """Solid disk of ``radius`` whose centre is ``distance`` from the point (2D)."""

    def frac(rho):
        if rho <= 0.0:
            return 0.0
        if distance + rho <= radius:
            return 2.0 * math.pi * rho
        if rho + radius <= distance or rho >= distance + radius:
            return 0.0
        cos_a = (distance ** 2 + rho ** 2 - radius ** 2) / (2.0 * distance * rho)
        return 2.0 * rho * math.acos(max(-1.0, min(1.0, cos_a)))

    return _radial_reference(kernel, kind, frac)


def _support_volume(kernel) -> float:
    r = kernel.support_radius
    return math.pi * r * r if kernel.dim == 2 else 4.0 / 3.0 * math.pi * r ** 3


def _wall_points(kernel, values, tilt=0.3):
    """A tilted plane through the origin and points at signed distances ``values`` from it."""
    d = kernel.dim
    wall = HalfSpace((0.0,) * d, (tilt,) * (d - 1) + (1.0,))
    n = torch.tensor(wall.normal, dtype=F64)
    tangent = torch.zeros(d, dtype=F64)
    tangent[0] = 1.0
    tangent = tangent - (tangent @ n) * n
    x = torch.as_tensor(values, dtype=F64)[:, None] * n + 0.0123 * tangent
    return wall, x


# -- quadrature --------------------------------------------------------------------------------

@pytest.mark.parametrize("cls", ALL_KERNELS, ids=lambda c: c.name)
@pytest.mark.parametrize("dim", [2, 3])
def test_gauss_rule_is_exact_for_a_fully_solid_support(cls, dim):
    # W ρ^(d-1) is a polynomial on each [kh, (k+1)h]; 8 Gauss points integrate degree <= 15.
    kernel = cls(0.1, dim)
    offsets, weights, dist = support_quadrature(kernel, radial_points=8)
    torch.testing.assert_close((weights * kernel.w(dist)).sum(), torch.tensor(1.0, dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(weights.sum(), torch.tensor(_support_volume(kernel), dtype=F64), atol=1e-14, rtol=1e-12)
    torch.testing.assert_close(torch.linalg.vector_norm(offsets, dim=1), dist)


@pytest.mark.parametrize("cls", [CubicSpline, QuinticSpline, WendlandC4], ids=lambda c: c.name)
def test_ray_quadrature_against_a_plane_converges_at_second_order(cls):
    # Along each ray the crossing is exact (a plane) and the radial integral is exact (polynomial
    # pieces), so only the angular trapezoid rule errs: second order for the continuous,
    # piecewise-smooth function of angle. Measured (cubic, density): 9.5e-4, 5.2e-5, 5.3e-6 at
    # 32, 64, 128 angles.
    kernel = cls(0.1, 2)
    s = np.linspace(0.0, 0.999 * kernel.support_radius, 9)
    wall, x = _wall_points(kernel, s)
    ref = torch.tensor([_plane_reference(kernel, "density", v) for v in s], dtype=F64)
    err = [float((boundary_values_by_quadrature(wall, kernel, x, kind="density", angular_points=n) - ref).abs().max())
           for n in (32, 64, 128)]
    assert err[1] < 2e-4  # of ∫W = 1
    assert err[0] / err[2] > 16.0  # better than second order over a factor 4 in angle
    ref_v = torch.tensor([_plane_reference(kernel, "volume", v) for v in s], dtype=F64)
    vol = boundary_values_by_quadrature(wall, kernel, x, kind="volume")
    # The volume integrand does not vanish at r: the tiny caps near s = r are resolved only to the
    # angular spacing 2π/64 (measured 1.3e-3 of the support volume).
    assert float((vol - ref_v).abs().max()) < 2.5e-3 * _support_volume(kernel)


def test_ray_quadrature_in_3d_against_a_plane():
    kernel = CubicSpline(0.1, 3)
    s = np.linspace(0.0, 0.999 * kernel.support_radius, 7)
    wall, x = _wall_points(kernel, s)
    ref = torch.tensor([_plane_reference(kernel, "density", v) for v in s], dtype=F64)
    err16 = float((boundary_values_by_quadrature(wall, kernel, x, kind="density", angular_points=16) - ref).abs().max())
    err32 = float((boundary_values_by_quadrature(wall, kernel, x, kind="density") - ref).abs().max())
    assert err32 < 1e-3 and err16 / err32 > 4.0  # measured 4.8e-3 -> 5.4e-4
    # The exact cap volume pi (r - s)^2 (2r + s) / 3.
    r = kernel.support_radius
    cap = torch.tensor([math.pi * (r - v) ** 2 * (2 * r + v) / 3 for v in s], dtype=F64)
    vol = boundary_values_by_quadrature(wall, kernel, x, kind="volume")
    assert float((vol - cap).abs().max()) < 5e-3 * _support_volume(kernel)  # measured 3.1e-3


def test_ray_quadrature_against_a_curved_wall():
    # A disk obstacle of radius 2h: the crossings need the false-position refinement. Rays that
    # graze the disk make the angular function behave like a square root at tangency, so the
    # angular rule is O(Δθ^1.5) here (measured 7.6e-4 of ∫W = 1 at 64 angles, 1e-5 at 256).
    kernel = WendlandC2(0.1, 2)
    radius = 0.2
    shape = Circle((0.0, 0.0), radius)
    dist = np.array([0.05, 0.15, 0.2, 0.25, 0.3, 0.38])
    x = torch.tensor(np.stack([dist * math.cos(0.3), dist * math.sin(0.3)], axis=1), dtype=F64)
    for kind, scale in (("density", 1.0), ("volume", _support_volume(kernel))):
        ref = torch.tensor([_disk_reference(kernel, kind, v, radius) for v in dist], dtype=F64)
        got = boundary_values_by_quadrature(shape, kernel, x, kind=kind)
        assert float((got - ref).abs().max()) < 1.5e-3 * scale


def test_point_gauss_rule_is_only_first_order_near_the_surface():
    # The SPlisHSPlasH-style point rule samples the jump of the indicator: same cost, larger error.
    kernel = CubicSpline(0.1, 2)
    s = np.linspace(0.0, 0.999 * kernel.support_radius, 9)
    wall, x = _wall_points(kernel, s)
    ref = torch.tensor([_plane_reference(kernel, "density", v) for v in s], dtype=F64)
    err_gauss = float((boundary_values_by_quadrature(wall, kernel, x, kind="density", method="gauss",
                                                     radial_points=4) - ref).abs().max())
    err_ray = float((boundary_values_by_quadrature(wall, kernel, x, kind="density") - ref).abs().max())
    assert 1e-3 < err_gauss < 3e-2
    assert err_ray < err_gauss / 20.0


def test_mesh_quadrature_equals_the_box():
    kernel = CubicSpline(0.1, 3)
    lo, hi = (-0.3, -0.2, -0.25), (0.3, 0.2, 0.25)
    v = [(lo[0], lo[1], lo[2]), (hi[0], lo[1], lo[2]), (hi[0], hi[1], lo[2]), (lo[0], hi[1], lo[2]),
         (lo[0], lo[1], hi[2]), (hi[0], lo[1], hi[2]), (hi[0], hi[1], hi[2]), (lo[0], hi[1], hi[2])]
    f = [(0, 2, 1), (0, 3, 2), (4, 5, 6), (4, 6, 7), (0, 1, 5), (0, 5, 4),
         (1, 2, 6), (1, 6, 5), (2, 3, 7), (2, 7, 6), (3, 0, 4), (3, 4, 7)]
    x = torch.tensor([[0.35, 0.0, 0.0], [0.31, 0.21, 0.1], [0.0, 0.0, 0.4]], dtype=F64)
    mesh = boundary_values_by_quadrature(TriangleMesh3D(v, f), kernel, x, kind="density", angular_points=12)
    box = boundary_values_by_quadrature(Box(lo, hi), kernel, x, kind="density", angular_points=12)
    torch.testing.assert_close(mesh, box, atol=1e-12, rtol=0)


# -- the notes' trilinear-cell integral --------------------------------------------------------

def test_trilinear_cell_integral_is_exact_for_the_interpolant_but_not_with_a_kernel_weight():
    g = torch.Generator().manual_seed(1)
    corners = torch.rand(2, 2, 2, generator=g, dtype=F64)  # f at (x0|x1, y0|y1, z0|z1)
    x0, x1, y0, y1, z0, z1 = 0.1, 0.3, -0.1, 0.05, 0.2, 0.26
    volume = (x1 - x0) * (y1 - y0) * (z1 - z0)
    xg, wg = (torch.as_tensor(a, dtype=F64) for a in np.polynomial.legendre.leggauss(12))

    def interpolant(p):  # trilinear interpolant of the corner values
        t = (p - torch.tensor([x0, y0, z0], dtype=F64)) / torch.tensor([x1 - x0, y1 - y0, z1 - z0], dtype=F64)
        out = torch.zeros(p.shape[0], dtype=F64)
        for i in (0, 1):
            for j in (0, 1):
                for k in (0, 1):
                    out += corners[i, j, k] * (t[:, 0] if i else 1 - t[:, 0]) * (t[:, 1] if j else 1 - t[:, 1]) * (
                        t[:, 2] if k else 1 - t[:, 2])
        return out

    def gauss_cell(fun, lo, hi):
        pts = [0.5 * (b - a) * xg + 0.5 * (b + a) for a, b in zip(lo, hi)]
        grid = torch.cartesian_prod(*pts)
        w = torch.cartesian_prod(*[0.5 * (b - a) * wg for a, b in zip(lo, hi)]).prod(1)
        return (w * fun(grid)).sum()

    exact = gauss_cell(interpolant, (x0, y0, z0), (x1, y1, z1))
    torch.testing.assert_close(trilinear_cell_integral(corners.reshape(-1), volume), exact, atol=1e-15, rtol=1e-13)

    # With the kernel weight the notes' corner formula is the trapezoid rule: an O(δ^2) error.
    kernel = WendlandC2(1.0, 3)  # one polynomial piece, smooth on the cell: the trapezoid error is clean
    centre = torch.tensor([0.0, 0.0, 0.15], dtype=F64)
    w = lambda p: kernel.w(torch.linalg.vector_norm(p - centre, dim=1))  # noqa: E731
    errors = []
    for scale in (1.0, 0.5):
        lo = (x0, y0, z0)
        hi = tuple(a + scale * (b - a) for a, b in zip(lo, (x1, y1, z1)))
        cpts = torch.cartesian_prod(*[torch.tensor([a, b], dtype=F64) for a, b in zip(lo, hi)])
        vol = math.prod(b - a for a, b in zip(lo, hi))
        notes = trilinear_cell_integral(interpolant(cpts) * w(cpts), vol)
        truth = gauss_cell(lambda p: interpolant(p) * w(p), lo, hi)
        errors.append(float(abs(notes - truth) / truth))
    assert errors[0] > 1e-3  # not exact
    assert 3.0 < errors[0] / errors[1] < 5.0  # second order: halving the cell divides it by ~4


def test_trilinear_cells_method_accuracy_against_quadrature():
    # The notes' method on sub-cells of the support cube, against the ray quadrature: first order
    # in the sub-cell size because the sharp indicator jumps inside cut cells (measured max errors
    # 0.135, 0.064, 0.031 of ∫W = 1 for 4, 8, 16 cells per radius), at (2m+1)^2 evaluations
    # per point against 64 x 9 for the ray rule at error 5e-5.
    kernel = CubicSpline(0.1, 2)
    s = np.linspace(0.0, 0.999 * kernel.support_radius, 9)
    wall, x = _wall_points(kernel, s, tilt=0.0)
    ref = boundary_values_by_quadrature(wall, kernel, x, kind="density", angular_points=256)
    errs = [float((boundary_values_by_trilinear_cells(wall, kernel, x, cells_per_radius=m) - ref).abs().max())
            for m in (4, 8, 16)]
    assert errs[2] < 0.04
    assert errs[0] / errs[1] > 1.6 and errs[1] / errs[2] > 1.6
    # Away from the surface (support wholly inside or outside) it is the trapezoid rule of a
    # C^1/C^2 kernel over its support: accurate to O(δ^2).
    deep = torch.tensor([[0.0, -0.5]], dtype=F64)
    assert abs(float(boundary_values_by_trilinear_cells(wall, kernel, deep, cells_per_radius=16)) - 1.0) < 5e-3
    with pytest.raises(ValueError, match="density"):
        build_map(Circle((0.0, 0.0), 0.2), kernel, kind="volume", spacing=0.05, method="trilinear")


# -- maps: interpolation -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def disk_map():
    kernel = CubicSpline(0.05, 2)
    shape = Circle((0.0, 0.0), 0.2)
    return kernel, shape, build_map(shape, kernel, kind="density", spacing=0.0125)


def test_map_interpolants_reproduce_the_quadrature(disk_map):
    kernel, shape, dmap = disk_map
    g = torch.Generator().manual_seed(2)
    ang = 2 * math.pi * torch.rand(200, generator=g, dtype=F64)
    rad = 0.2 + kernel.support_radius * torch.rand(200, generator=g, dtype=F64)
    x = torch.stack([rad * torch.cos(ang), rad * torch.sin(ang)], dim=1)
    direct = boundary_values_by_quadrature(shape, kernel, x, kind="density", angular_points=1024)
    cubic = dmap.sample(x)
    linear = dmap.sample(x, interpolation="trilinear")
    assert bool(cubic.in_band.all())
    err_c, err_l = (cubic.value - direct).abs(), (linear.value - direct).abs()
    # δ = h/4. The largest error is the nodes' own quadrature error (64 angles, see the curved-wall
    # test); on average Catmull-Rom (O(δ^3)) beats trilinear (O(δ^2)).
    assert float(err_c.max()) < 2e-3
    assert float(err_c.mean()) < 0.5 * float(err_l.mean())
    torch.testing.assert_close(cubic.sdf, shape(x), atol=5e-6, rtol=0)  # O(δ^3 / R^2)
    torch.testing.assert_close(cubic.sdf_gradient, shape.gradient(x), atol=1e-3, rtol=0)
    # The value gradient points into the solid (more solid in the support towards the wall); near
    # phi = r the value is ~0 and the interpolant's small overshoot may flip its sign.
    near = shape(x) < 0.75 * kernel.support_radius
    assert bool(((cubic.value_gradient * shape.gradient(x)).sum(1)[near] < 0).all())
    far = torch.tensor([[0.5, 0.5], [0.0, 0.45]], dtype=F64)
    assert torch.equal(dmap.sample(far).value, torch.zeros(2, dtype=F64))


def test_cubic_gradient_is_continuous_across_cell_faces_and_trilinear_jumps(disk_map):
    kernel, shape, dmap = disk_map
    spacing = dmap.grid.spacing
    # Points just left and right of the face x = origin + k spacing, in the band near the disk.
    k = round((0.2 + 0.4 * kernel.support_radius - dmap.grid.origin[0]) / spacing)
    face = dmap.grid.origin[0] + k * spacing
    ys = torch.linspace(-0.03, 0.03, 7, dtype=F64) + 0.3 * spacing
    eps = 1e-9
    left = torch.stack([torch.full_like(ys, face - eps), ys], dim=1)
    right = torch.stack([torch.full_like(ys, face + eps), ys], dim=1)
    scale = float(dmap.sample(left).value_gradient.abs().max())
    for field in ("value_gradient", "sdf_gradient"):
        jump_c = (getattr(dmap.sample(right), field) - getattr(dmap.sample(left), field)).abs().max()
        jump_l = (getattr(dmap.sample(right, interpolation="trilinear"), field)
                  - getattr(dmap.sample(left, interpolation="trilinear"), field)).abs().max()
        ref = scale if field == "value_gradient" else 1.0
        assert float(jump_c) < 1e-6 * ref
        assert float(jump_l) > 1e-3 * ref


def test_value_is_continuous_for_both_interpolants(disk_map):
    _, _, dmap = disk_map
    x = torch.tensor([[0.2375 - 1e-10, 0.01], [0.2375 + 1e-10, 0.01]], dtype=F64)
    for method in ("cubic", "trilinear"):
        v = dmap.sample(x, interpolation=method).value
        assert abs(float(v[1] - v[0])) < 1e-8


def test_sample_follows_the_dtype_and_a_pose(disk_map):
    kernel, shape, dmap = disk_map
    x = torch.tensor([[0.22, 0.03], [-0.1, 0.21]], dtype=F64)
    s32 = dmap.sample(x.float())
    assert s32.value.dtype == torch.float32 and s32.value_gradient.dtype == torch.float32
    torch.testing.assert_close(s32.value.double(), dmap.sample(x).value, atol=1e-5, rtol=1e-5)
    # A posed body: sampling in world coordinates equals sampling the body map at R^T (x - t).
    pose = Posed(shape, rotation=rotation_matrix_2d(0.7), translation=(0.4, -0.1))
    world = x @ torch.tensor(pose.rotation, dtype=F64).T + torch.tensor(pose.translation, dtype=F64)
    posed, body = dmap.sample(world, pose=pose), dmap.sample(x)
    torch.testing.assert_close(posed.value, body.value)
    torch.testing.assert_close(posed.value_gradient, pose.to_world_vector(body.value_gradient))
    torch.testing.assert_close(posed.sdf, pose(world), atol=1e-6, rtol=0)


def test_narrow_band_storage_is_smaller_than_the_dense_grid(disk_map):
    kernel, shape, dmap = disk_map
    dense = math.prod(dmap.grid.shape)
    ring = math.pi * ((0.2 + dmap.band) ** 2 - max(0.0, 0.2 - dmap.band) ** 2) / dmap.grid.spacing ** 2
    assert dmap.num_nodes < dense
    assert abs(dmap.num_nodes - ring) < 0.05 * ring
    assert bool((dmap.values[:, 0].abs() < dmap.band).all())



@pytest.mark.parametrize("dim", [2, 3])
def test_dense_node_slot_table_finds_the_same_nodes_as_the_binary_search(dim):
    kernel = CubicSpline(0.05, dim)
    shape = Circle((0.0, 0.0), 0.2) if dim == 2 else Sphere((0.0, 0.0, 0.0), 0.2)
    dmap = build_map(shape, kernel, kind="density", spacing=0.025, angular_points=16 if dim == 3 else None)
    table = dmap.node_slot_table()
    assert table.dtype == torch.int32 and table.shape == (math.prod(dmap.grid.shape),)
    assert torch.equal(table[dmap.node_index].long(), torch.arange(dmap.num_nodes))
    assert int((table >= 0).sum()) == dmap.num_nodes
    assert dmap.node_slot_table(max_nodes=dmap.num_nodes) is None  # too large: binary search instead
    # Points inside the band, far in the fluid, deep in the solid and beyond the grid on every side.
    g = torch.Generator().manual_seed(5)
    x = (torch.rand(4000, dim, generator=g, dtype=F64) - 0.5) * 1.6
    for method in ("cubic", "trilinear"):
        searched, looked_up = dmap.sample(x, interpolation=method), dmap.sample(x, interpolation=method, node_slot=table)
        for field in ("sdf", "sdf_gradient", "value", "value_gradient", "in_band"):
            assert torch.equal(getattr(looked_up, field), getattr(searched, field)), (method, field)
    inside = dmap.sample(x).in_band
    assert 0 < int(inside.sum()) < x.shape[0]


# -- the particle deficiency maps remove -------------------------------------------------------

@pytest.mark.parametrize("cls", [CubicSpline, WendlandC2, QuinticSpline], ids=lambda c: c.name)
@pytest.mark.parametrize("ratio,tolerance", [(1.3, 0.025), (2.0, 0.01)])
def test_flat_wall_density_map_restores_the_bulk_density(cls, ratio, tolerance):
    # Fluid particles on a square lattice filling y > 0 (first row at dx/2). Without boundary
    # particles the summation density at the first rows falls short by 21-40 %; adding
    # rho_0 ∫_solid W from the map brings every row to the bulk value within `tolerance`. The
    # residual is not a map error (the map is exact to ~1e-4 here) but the lattice's own: its
    # sum over the fluid half is a midpoint rule cut at a cell face, which over-counts the fluid
    # part by O((dx / h)^2) (measured 1.8 %, 2.1 %, 1.0 % at h = 1.3 dx; 0.8 %, 0.8 %, 0.5 % at 2 dx).
    dx, rho0 = 0.01, 1000.0
    kernel = cls(ratio * dx, 2)
    i = torch.arange(-40, 40, dtype=F64)
    j = torch.arange(0, 30, dtype=F64)
    lattice = (torch.cartesian_prod(i, j) + 0.5) * dx
    rows = torch.tensor([0.5, 1.5, 2.5, 3.5, 4.5, 5.5, 6.5, 20.5], dtype=F64) * dx
    x = torch.stack([torch.full_like(rows, 0.5 * dx), rows], dim=1)
    rho = rho0 * dx * dx * kernel.w(torch.cdist(x, lattice)).sum(1)
    bulk = rho[-1]
    wall_map = build_map(HalfSpace((0.0, 0.0), (0.0, 1.0)), kernel, kind="density", spacing=0.5 * dx,
                         bounds=((-0.1, -0.1), (0.1, 0.1)))
    rho_b, grad_rho_b = boundary_density(wall_map.sample(x), rho0)
    deficit = (rho / bulk - 1.0).abs().max()
    residual = ((rho + rho_b) / bulk - 1.0).abs().max()
    assert deficit > 0.2
    assert residual < tolerance
    # The boundary density gradient points into the wall.
    assert bool((grad_rho_b[:3, 1] < 0).all())


def test_flat_wall_density_map_in_3d():
    dx, rho0 = 0.01, 1000.0
    kernel = CubicSpline(1.3 * dx, 3)
    i = torch.arange(-6, 6, dtype=F64)
    j = torch.arange(0, 10, dtype=F64)
    lattice = (torch.cartesian_prod(i, i, j) + 0.5) * dx
    rows = torch.tensor([0.5, 1.5, 2.5, 6.5], dtype=F64) * dx
    x = torch.stack([torch.full_like(rows, 0.5 * dx), torch.full_like(rows, 0.5 * dx), rows], dim=1)
    rho = rho0 * dx ** 3 * kernel.w(torch.cdist(x, lattice)).sum(1)
    wall_map = build_map(HalfSpace((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), kernel, kind="density", spacing=0.5 * dx,
                         bounds=((-0.01, -0.01, -0.04), (0.02, 0.02, 0.04)))
    rho_b, _ = boundary_density(wall_map.sample(x), rho0)
    assert float((rho / rho[-1] - 1).abs().max()) > 0.2
    assert float(((rho + rho_b) / rho[-1] - 1).abs().max()) < 0.025  # measured 1.9 %


def test_volume_map_virtual_particle_sits_on_the_surface():
    kernel = CubicSpline(0.02, 2)
    wall = HalfSpace((0.0, 0.0), (0.0, 1.0))
    vmap = build_map(wall, kernel, kind="volume", spacing=0.01, bounds=((-0.1, -0.1), (0.1, 0.1)))
    x = torch.tensor([[0.013, 0.005], [-0.02, 0.021]], dtype=F64)
    sample = vmap.sample(x)
    torch.testing.assert_close(closest_surface_point(x, sample), torch.tensor([[0.013, 0.0], [-0.02, 0.0]],
                                                                                dtype=F64), atol=1e-9, rtol=0)
    r = kernel.support_radius
    s = x[:, 1]
    segment = r * r * torch.acos(s / r) - s * torch.sqrt(r * r - s * s)  # exact circular segment
    torch.testing.assert_close(sample.value, segment, rtol=3e-3, atol=0)


# -- cache -------------------------------------------------------------------------------------

def test_cache_hit_and_invalidation(tmp_path, monkeypatch):
    calls = []
    original = maps_module.boundary_values_by_quadrature

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(maps_module, "boundary_values_by_quadrature", counting)
    shape, kernel = Circle((0.0, 0.0), 0.1), CubicSpline(0.02, 2)
    args = dict(kind="density", spacing=0.01, cache_dir=tmp_path)
    first = build_map(shape, kernel, **args)
    assert len(calls) == 1 and len(list(tmp_path.glob("*.pt"))) == 1
    again = build_map(shape, kernel, **args)
    assert len(calls) == 1  # loaded
    assert again.key == first.key and torch.equal(again.values, first.values)
    assert torch.equal(again.node_index, first.node_index)

    build_map(shape, CubicSpline(0.021, 2), **args)  # h changed
    assert len(calls) == 2
    build_map(Circle((0.0, 0.0), 0.1 + 1e-9), kernel, **args)  # geometry changed
    assert len(calls) == 3
    build_map(shape, WendlandC2(0.02, 2), **args)  # kernel changed
    build_map(shape, kernel, kind="volume", spacing=0.01, cache_dir=tmp_path)  # kind changed
    build_map(shape, kernel, kind="density", spacing=0.008, cache_dir=tmp_path)  # grid changed
    assert len(calls) == 6 and len(list(tmp_path.glob("*.pt"))) == 6
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]  # atomic writes left nothing

    # A damaged file is rebuilt (and rewritten).
    path = next(tmp_path.glob(f"density-map-{first.key[:24]}.pt"))
    path.write_bytes(b"not a map")
    rebuilt = build_map(shape, kernel, **args)
    assert len(calls) == 7 and torch.equal(rebuilt.values, first.values)
    build_map(shape, kernel, **args)
    assert len(calls) == 7


def test_map_key_distinguishes_settings():
    shape, kernel = Circle((0.0, 0.0), 0.1), CubicSpline(0.02, 2)
    base = map_key(shape, kernel, kind="density", spacing=0.01)
    assert base == map_key(shape, kernel, kind="density", spacing=0.01)
    assert base != map_key(shape, kernel, kind="density", spacing=0.01, angular_points=32)
    assert base != map_key(shape, kernel, kind="density", spacing=0.01, method="gauss")
    assert base != map_key(shape, kernel, kind="density", spacing=0.01, dtype=torch.float32)


def test_build_map_validation():
    kernel = CubicSpline(0.02, 2)
    with pytest.raises(ValueError, match="bounds"):
        build_map(HalfSpace((0.0, 0.0), (0.0, 1.0)), kernel, kind="density", spacing=0.01)
    with pytest.raises(ValueError, match="spacing"):
        build_map(Circle((0.0, 0.0), 0.1), kernel, kind="density", spacing=-1.0)
    with pytest.raises(ValueError, match="kind"):
        build_map(Circle((0.0, 0.0), 0.1), kernel, kind="mass", spacing=0.01)
    with pytest.raises(ValueError, match="dim"):
        build_map(Sphere((0.0, 0.0, 0.0), 0.1), kernel, kind="density", spacing=0.01)
    with pytest.raises(ValueError, match="interpolation"):
        build_map(Circle((0.0, 0.0), 0.1), kernel, kind="density", spacing=0.01).sample(
            torch.zeros(1, 2, dtype=F64), interpolation="quadratic")
