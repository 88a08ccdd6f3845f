"""Tests for torchsph.boundary.sdf: signed distances against analytic and brute-force references (float64)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchsph.boundary.sdf import (
    Box,
    Capsule,
    Circle,
    HalfSpace,
    Polygon2D,
    Posed,
    RigidMotion,
    Sphere,
    TriangleMesh3D,
    Union,
    rotation_matrix_2d,
    rotation_matrix_3d,
)

F64 = torch.float64


def _points(n: int, dim: int, low: float = -1.5, high: float = 1.5, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return low + (high - low) * torch.rand(n, dim, generator=g, dtype=F64)


# -- independent scalar references -------------------------------------------------------------

def _seg_dist(p, a, b):
    p, a, b = map(np.asarray, (p, a, b))
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab)))


def _closest_on_triangle(p, a, b, c):
    """Ericson (2005), Real-Time Collision Detection, §5.1.5, scalar Voronoi-region version."""
    p, a, b, c = map(np.asarray, (p, a, b, c))
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        return a
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        return a + d1 / (d1 - d3) * ab
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        return a + d2 / (d2 - d6) * ac
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        return b + (d4 - d3) / ((d4 - d3) + (d5 - d6)) * (c - b)
    denom = 1.0 / (va + vb + vc)
    return a + ab * (vb * denom) + ac * (vc * denom)


def _winding_inside(p, poly):
    """Point in polygon by the winding angle (independent of the crossing-number code)."""
    total = 0.0
    for i in range(len(poly)):
        a = np.asarray(poly[i]) - p
        b = np.asarray(poly[(i + 1) % len(poly)]) - p
        total += math.atan2(a[0] * b[1] - a[1] * b[0], a @ b)
    return abs(total) > math.pi


def _cube_mesh(lo, hi):
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
         (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
    f = [(0, 2, 1), (0, 3, 2), (4, 5, 6), (4, 6, 7), (0, 1, 5), (0, 5, 4),
         (1, 2, 6), (1, 6, 5), (2, 3, 7), (2, 7, 6), (3, 0, 4), (3, 4, 7)]
    return v, f


# -- primitives --------------------------------------------------------------------------------

def test_half_space_is_the_signed_plane_distance():
    shape = HalfSpace((0.0, 0.2), (0.0, 2.0))
    x = _points(50, 2)
    torch.testing.assert_close(shape(x), x[:, 1] - 0.2)
    torch.testing.assert_close(shape.gradient(x), torch.tensor([[0.0, 1.0]], dtype=F64).expand(50, 2))


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("fluid_inside", [False, True])
def test_box_matches_analytic_distance(dim, fluid_inside):
    lo, hi = (-0.5, -0.2, -0.3)[:dim], (0.4, 0.6, 0.5)[:dim]
    shape = Box(lo, hi, fluid_inside=fluid_inside)
    x = _points(400, dim)
    ref = []
    for p in x.numpy():
        inside = all(a < v < b for v, a, b in zip(p, lo, hi))
        if inside:
            d = -min(min(v - a, b - v) for v, a, b in zip(p, lo, hi))
        else:
            d = math.sqrt(sum(max(a - v, 0.0, v - b) ** 2 for v, a, b in zip(p, lo, hi)))
        ref.append(-d if fluid_inside else d)
    torch.testing.assert_close(shape(x), torch.tensor(ref, dtype=F64))


@pytest.mark.parametrize("cls,dim", [(Circle, 2), (Sphere, 3)])
def test_balls_inside_and_outside(cls, dim):
    c = (0.1, -0.2, 0.3)[:dim]
    x = _points(100, dim)
    r = torch.linalg.vector_norm(x - torch.tensor(c, dtype=F64), dim=1)
    torch.testing.assert_close(cls(c, 0.7)(x), r - 0.7)
    torch.testing.assert_close(cls(c, 0.7, fluid_inside=True)(x), 0.7 - r)
    with pytest.raises(ValueError, match="center"):
        cls((0.0,) * (5 - dim), 1.0)
    with pytest.raises(ValueError, match="radius"):
        cls(c, -1.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_capsule_is_segment_distance_minus_radius(dim):
    a, b = (-0.4, 0.1, 0.0)[:dim], (0.5, -0.3, 0.2)[:dim]
    x = _points(200, dim)
    ref = torch.tensor([_seg_dist(p, a, b) - 0.25 for p in x.numpy()], dtype=F64)
    torch.testing.assert_close(Capsule(a, b, 0.25)(x), ref)


def test_polygon_matches_brute_force_segments_and_winding():
    # A non-convex (L-shaped, with a notch) polygon, clockwise on purpose.
    poly = [(-1.0, -1.0), (-1.0, 1.0), (0.2, 1.0), (0.2, 0.1), (1.0, 0.3), (1.0, -1.0)]
    x = _points(500, 2, seed=3)
    for fluid_inside in (False, True):
        shape = Polygon2D(poly, fluid_inside=fluid_inside)
        ref = []
        for p in x.numpy():
            d = min(_seg_dist(p, poly[i], poly[(i + 1) % len(poly)]) for i in range(len(poly)))
            ref.append(d if _winding_inside(p, poly) == fluid_inside else -d)
        torch.testing.assert_close(shape(x), torch.tensor(ref, dtype=F64))


def test_polygon_of_a_rectangle_equals_the_box():
    poly = Polygon2D([(-0.5, -0.2), (0.4, -0.2), (0.4, 0.6), (-0.5, 0.6)])
    x = _points(300, 2)
    torch.testing.assert_close(poly(x), Box((-0.5, -0.2), (0.4, 0.6))(x))
    torch.testing.assert_close(poly.gradient(x), Box((-0.5, -0.2), (0.4, 0.6)).gradient(x))


def test_cube_mesh_equals_the_box_both_ways():
    lo, hi = (-0.5, -0.2, -0.3), (0.4, 0.6, 0.5)
    v, f = _cube_mesh(lo, hi)
    x = _points(400, 3)
    for fluid_inside in (False, True):
        torch.testing.assert_close(TriangleMesh3D(v, f, fluid_inside=fluid_inside)(x),
                                   Box(lo, hi, fluid_inside=fluid_inside)(x))
    # Reversed orientation gives the same field (winding number taken by magnitude).
    flipped = [(a, c, b) for a, b, c in f]
    torch.testing.assert_close(TriangleMesh3D(v, flipped)(x), Box(lo, hi)(x))


def test_mesh_distance_matches_ericson_closest_point():
    # An irregular tetrahedron: every Voronoi region of every face is exercised by random points.
    v = [(0.0, 0.0, 0.0), (1.0, 0.1, -0.1), (0.2, 0.9, 0.1), (0.3, 0.2, 0.8)]
    f = [(0, 2, 1), (0, 1, 3), (1, 2, 3), (0, 3, 2)]
    shape = TriangleMesh3D(v, f)
    x = _points(300, 3, low=-0.8, high=1.6, seed=5)
    ref = []
    for p in x.numpy():
        d = min(np.linalg.norm(p - _closest_on_triangle(p, *(np.asarray(v[i]) for i in tri))) for tri in f)
        ref.append(d)
    got = shape(x)
    torch.testing.assert_close(got.abs(), torch.tensor(ref, dtype=F64))
    # Sign: inside iff all four barycentric coordinates are positive.
    m = np.array([np.subtract(v[i], v[0]) for i in (1, 2, 3)]).T
    lam = np.linalg.solve(m, (x.numpy() - np.asarray(v[0])).T).T
    inside = (lam > 0).all(1) & (lam.sum(1) < 1)
    assert np.array_equal(got.numpy() < 0, inside)


def test_mesh_chunking_gives_the_same_values(monkeypatch):
    import torchsph.boundary.sdf as sdf_module

    v, f = _cube_mesh((-0.5, -0.2, -0.3), (0.4, 0.6, 0.5))
    x = _points(100, 3)
    full = TriangleMesh3D(v, f)(x)
    monkeypatch.setattr(sdf_module, "_PAIR_CHUNK", 50)  # 4 points per chunk
    torch.testing.assert_close(TriangleMesh3D(v, f)(x), full, rtol=0, atol=0)


def test_mesh_validation():
    with pytest.raises(ValueError, match="faces"):
        TriangleMesh3D([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 2)])
    with pytest.raises(ValueError, match="index"):
        TriangleMesh3D([(0, 0, 0)] * 3, [(0, 1, 5)] * 4)


# -- gradients ---------------------------------------------------------------------------------

SHAPES = [
    HalfSpace((0.0, 0.1), (0.3, 1.0)),
    Box((-0.5, -0.2), (0.4, 0.6)),
    Box((-0.5, -0.2, -0.3), (0.4, 0.6, 0.5), fluid_inside=True),
    Circle((0.1, 0.0), 0.5, fluid_inside=True),
    Sphere((0.1, 0.0, 0.2), 0.5),
    Capsule((-0.4, 0.1), (0.5, -0.3), 0.2),
    Polygon2D([(-1.0, -1.0), (-1.0, 1.0), (0.2, 1.0), (0.2, 0.1), (1.0, 0.3), (1.0, -1.0)]),
    TriangleMesh3D(*_cube_mesh((-0.5, -0.2, -0.3), (0.4, 0.6, 0.5))),
    Union((Box((-1.0, -1.0), (1.0, 1.0), fluid_inside=True), Circle((0.3, -0.2), 0.3))),
    Posed(Box((-0.2, -0.1), (0.2, 0.1)), rotation=rotation_matrix_2d(0.4), translation=(0.1, 0.3)),
]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: type(s).__name__)
def test_gradient_is_unit_and_matches_finite_differences(shape):
    x = _points(200, shape.dim, seed=7)
    g = shape.gradient(x)
    eps = 1e-6
    fd = torch.stack([(shape(x + eps * e) - shape(x - eps * e)) / (2 * eps)
                      for e in torch.eye(shape.dim, dtype=F64)], dim=1)
    # Skip points within 1e-4 of a medial axis (closest feature not unique: kinks of the distance).
    smooth = (fd - torch.stack([(shape(x + 10 * eps * e) - shape(x - 10 * eps * e)) / (20 * eps)
                                for e in torch.eye(shape.dim, dtype=F64)], dim=1)).abs().amax(1) < 1e-6
    assert smooth.float().mean() > 0.9
    torch.testing.assert_close(g[smooth], fd[smooth], atol=1e-6, rtol=0)
    torch.testing.assert_close(torch.linalg.vector_norm(g[smooth], dim=1),
                               torch.ones(int(smooth.sum()), dtype=F64), atol=1e-9, rtol=0)


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: type(s).__name__)
def test_dtype_follows_the_positions(shape):
    x = _points(20, shape.dim).to(torch.float32)
    assert shape(x).dtype == torch.float32
    assert shape.gradient(x).dtype == torch.float32
    torch.testing.assert_close(shape(x).double(), shape(x.double()), atol=1e-5, rtol=1e-5)


def test_position_shape_is_checked():
    with pytest.raises(ValueError, match=r"position must be a \[N, 3\]"):
        Sphere((0.0, 0.0, 0.0), 1.0)(torch.zeros(4, 2, dtype=F64))


# -- combinations and motion -------------------------------------------------------------------

def test_union_is_the_min_and_exact_in_the_fluid():
    tank = Box((-1.0, -1.0), (1.0, 1.0), fluid_inside=True)
    block = Box((-0.2, -1.0), (0.2, -0.5))
    u = Union((tank, block))
    x = _points(300, 2, low=-1.2, high=1.2)
    torch.testing.assert_close(u(x), torch.minimum(tank(x), block(x)))
    assert u.surface_bounds() == ((-1.0, -1.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="dimension"):
        Union((tank, Sphere((0.0, 0.0, 0.0), 1.0)))


def test_posed_box_is_the_box_in_rotated_coordinates():
    body = Box((-0.3, -0.1, -0.2), (0.3, 0.1, 0.2))
    rot = rotation_matrix_3d((1.0, 2.0, 0.5), 0.7)
    pose = Posed(body, rotation=rot, translation=(0.1, -0.2, 0.3))
    x = _points(200, 3)
    r = torch.tensor(rot, dtype=F64)
    body_x = (x - torch.tensor((0.1, -0.2, 0.3), dtype=F64)) @ r  # R^T (x - t), row form
    torch.testing.assert_close(pose(x), body(body_x))
    torch.testing.assert_close(pose.gradient(x), body.gradient(body_x) @ r.T)
    with pytest.raises(ValueError, match="orthonormal"):
        Posed(body, rotation=((1.0, 0.0, 0.0), (0.0, 2.0, 0.0), (0.0, 0.0, 1.0)))


def test_rigid_motion_pose_and_velocity():
    omega, speed = 1.5, (0.2, -0.1)
    motion = RigidMotion(Box((-0.2, -0.1), (0.2, 0.1)),
                         translation=lambda t: (speed[0] * t, speed[1] * t),
                         rotation=lambda t: rotation_matrix_2d(omega * t))
    pose = motion.at(0.5)
    assert pose.translation == pytest.approx((0.1, -0.05))
    x = _points(10, 2)
    v = motion.velocity(x, 0.5)
    rel = x - torch.tensor(pose.translation, dtype=F64)
    expected = torch.tensor(speed, dtype=F64) + omega * torch.stack([-rel[:, 1], rel[:, 0]], dim=1)
    torch.testing.assert_close(v, expected, atol=1e-7, rtol=0)
    with pytest.raises(ValueError, match="translation"):
        RigidMotion(Box((0.0, 0.0), (1.0, 1.0)), translation=(1.0, 2.0))


def test_keys_are_stable_and_distinguish_parameters():
    assert Box((0, 0), (1, 1)).key() == Box((0.0, 0.0), (1.0, 1.0)).key()
    assert Box((0, 0), (1, 1)).key() != Box((0, 0), (1, 1), fluid_inside=True).key()
    assert Circle((0, 0), 0.1).key() != Circle((0, 0), 0.1 + 1e-12).key()


def test_bad_input_names_the_field():
    with pytest.raises(ValueError, match="upper"):
        Box((0.0, 0.0), (1.0, -1.0))
    with pytest.raises(ValueError, match="normal"):
        HalfSpace((0.0, 0.0), (0.0, 0.0))
    with pytest.raises(ValueError, match="vertices"):
        Polygon2D([(0.0, 0.0), (1.0, 0.0)])
