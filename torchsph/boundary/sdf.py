"""Signed distance functions of boundary shapes (static or moving rigidly).

**Sign convention (used everywhere in :mod:`torchsph.boundary`):** a signed distance
``phi(x)`` [m] is **positive in the fluid**, negative inside the solid and zero on the
boundary surface. Its gradient ``∇phi`` is the unit normal of the surface pointing *into the
fluid* (``|∇phi| = 1`` wherever ``phi`` is differentiable). This is the convention of the
density maps of Koschier & Bender (2017), where the distance field ``Φ`` is positive on the fluid
side (``docs/boundaries.md`` §1).

Every shape is a small frozen dataclass holding plain Python floats (no tensors, no device),
with

* ``shape(position)`` -- ``position`` ``[N, d]`` [m] -> ``phi`` ``[N]`` [m], same dtype/device;
* ``shape.gradient(position)`` -- ``[N, d]`` -> ``∇phi`` ``[N, d]`` [-];
* ``shape.dim`` -- 2 or 3;
* ``shape.key()`` -- a stable text of the parameters (the dataclass ``repr``, floats written
  with ``repr`` so they round-trip), used by :mod:`torchsph.boundary.maps` to key its disk cache;
* ``shape.surface_bounds()`` -- ``(lower, upper)`` of the boundary surface, or ``None`` when the
  surface is unbounded (a half-space).

Shapes: :class:`HalfSpace`, :class:`Box`, :class:`Circle`, :class:`Sphere`, :class:`Capsule`,
:class:`Polygon2D`, :class:`TriangleMesh3D`, :class:`Union`, and rigid motion through
:class:`Posed` (a fixed pose) and :class:`RigidMotion` (a pose as a function of time).
Shapes that can hold fluid on either side take ``fluid_inside``: ``Box(..., fluid_inside=True)``
is a tank, ``Box(..., fluid_inside=False)`` an obstacle.

Distances are exact (Euclidean distance to the surface) for every primitive; a :class:`Union`
is exact in the fluid and a lower bound of the depth inside overlapping solids. All shapes are
1-Lipschitz, which the narrow-band maps rely on. Gradients are analytic for the half-space and
balls and come from autograd of the exact distance elsewhere (correct wherever the closest
surface point is unique).

References:
    Koschier & Bender (2017), Density maps for improved SPH boundary handling, Proc. ACM
    SIGGRAPH/Eurographics SCA, doi:10.1145/3099564.3099565.
    Ericson (2005), Real-Time Collision Detection, Morgan Kaufmann, §5.1 (closest points).
    Van Oosterom & Strackee (1983), The solid angle of a plane triangle, IEEE Trans. Biomed.
    Eng. BME-30:125, doi:10.1109/TBME.1983.325207 (winding-number sign of a mesh).
"""

from __future__ import annotations

import abc

import math
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence, Tuple

import torch
from torch import Tensor

from torchsph.checks import require

__all__ = [
    "SignedDistance",
    "HalfSpace",
    "Box",
    "Circle",
    "Sphere",
    "Capsule",
    "Polygon2D",
    "TriangleMesh3D",
    "Union",
    "Posed",
    "RigidMotion",
    "rotation_matrix_2d",
    "rotation_matrix_3d",
    "point_segment_distance",
    "point_triangle_distance",
]

Vector = Tuple[float, ...]
Matrix = Tuple[Tuple[float, ...], ...]

#: Rows of point x element pairs evaluated at once by the polygon and mesh distances.
_PAIR_CHUNK = 1 << 21


# ----------------------------------------------------------------------------------------------
# Validation helpers
# ----------------------------------------------------------------------------------------------

def _vector(value: Sequence[float], name: str, dims: Tuple[int, ...] = (2, 3)) -> Vector:
    allowed = f"a sequence of {' or '.join(map(str, dims))} finite floats"
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        out = (math.nan,)
    require(len(out) in dims and all(math.isfinite(v) for v in out), name, allowed, value)
    return out


def _positive(value: float, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        out = math.nan
    require(math.isfinite(out) and out > 0.0, name, "a finite number > 0", value)
    return out


def _check_position(position: Tensor, dim: int) -> None:
    if not isinstance(position, Tensor) or position.dim() != 2 or position.shape[1] != dim:
        shape = tuple(position.shape) if isinstance(position, Tensor) else type(position).__name__
        raise ValueError(f"position must be a [N, {dim}] tensor, got {shape}")
    if not position.is_floating_point():
        raise ValueError(f"position must be a floating-point tensor, got dtype {position.dtype}")


def _const(values, like: Tensor) -> Tensor:
    return torch.as_tensor(values, dtype=like.dtype, device=like.device)


def _safe_norm(v: Tensor) -> Tensor:
    """``|v|`` along the last axis, with a finite autograd gradient at ``v = 0``."""
    sq = (v * v).sum(-1)
    tiny = torch.finfo(v.dtype).tiny
    return torch.sqrt(sq.clamp_min(tiny))


# ----------------------------------------------------------------------------------------------
# Base class
# ----------------------------------------------------------------------------------------------

class SignedDistance(abc.ABC):
    """Base of the signed distance functions: ``phi > 0`` in the fluid, ``< 0`` in the solid.

    Subclasses are frozen dataclasses implementing :meth:`_distance` (on a validated
    ``[N, d]`` tensor) and :attr:`dim`; they may override :meth:`_gradient`.
    """

    @property
    @abc.abstractmethod
    def dim(self) -> int:
        """Spatial dimension d."""

    @abc.abstractmethod
    def _distance(self, position: Tensor) -> Tensor:
        """``[N]`` signed distance [m] at a validated ``[N, d]`` ``position``."""

    def _gradient(self, position: Tensor) -> Tensor:
        with torch.enable_grad():
            x = position.detach().requires_grad_(True)
            phi = self._distance(x)
            (grad,) = torch.autograd.grad(phi.sum(), x)
        return grad

    def __call__(self, position: Tensor) -> Tensor:
        """Signed distance ``phi`` [m], ``[N]``; ``position`` is ``[N, d]`` [m]."""
        _check_position(position, self.dim)
        return self._distance(position)

    def gradient(self, position: Tensor) -> Tensor:
        """``∇phi`` [-], ``[N, d]``: the unit normal towards the fluid at the closest surface point."""
        _check_position(position, self.dim)
        return self._gradient(position)

    def key(self) -> str:
        """Stable text of the shape's parameters (keys the map cache)."""
        return repr(self)

    def surface_bounds(self) -> Optional[Tuple[Vector, Vector]]:
        """``(lower, upper)`` corners [m] of a box holding the boundary surface, or ``None``."""
        return None


# ----------------------------------------------------------------------------------------------
# Primitives
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HalfSpace(SignedDistance):
    """The plane through ``point`` with the fluid on the side ``normal`` points to.

    ``phi(x) = (x - p) · n / |n|``.

    Args:
        point: ``[d]`` a point of the plane [m].
        normal: ``[d]`` a normal pointing into the fluid (normalised here; must be non-zero).
    """

    point: Vector
    normal: Vector

    def __post_init__(self) -> None:
        p = _vector(self.point, "point")
        n = _vector(self.normal, "normal", (len(p),))
        length = math.sqrt(sum(v * v for v in n))
        if length == 0.0:
            raise ValueError(f"normal must be non-zero, got {self.normal!r}")
        object.__setattr__(self, "point", p)
        object.__setattr__(self, "normal", tuple(v / length for v in n))

    @property
    def dim(self) -> int:
        return len(self.point)

    def _distance(self, position: Tensor) -> Tensor:
        return (position - _const(self.point, position)) @ _const(self.normal, position)

    def _gradient(self, position: Tensor) -> Tensor:
        return _const(self.normal, position).expand(position.shape[0], -1).clone()


@dataclass(frozen=True)
class Box(SignedDistance):
    """Axis-aligned box ``[lower, upper]``: a tank (``fluid_inside=True``) or an obstacle.

    With ``q = |x - c| - half`` (centre ``c``, half-widths ``half``) the distance positive
    outside the box is ``|max(q, 0)| + min(max_k q_k, 0)``; ``phi`` is that for an obstacle and
    its negative for a tank.

    Args:
        lower: ``[d]`` lower corner [m].
        upper: ``[d]`` upper corner [m], ``> lower`` on every axis.
        fluid_inside: whether the fluid fills the box (tank) or surrounds it (obstacle).
    """

    lower: Vector
    upper: Vector
    fluid_inside: bool = False

    def __post_init__(self) -> None:
        lo = _vector(self.lower, "lower")
        hi = _vector(self.upper, "upper", (len(lo),))
        if not all(b > a for a, b in zip(lo, hi)):
            raise ValueError(f"upper must exceed lower on every axis, got lower={lo}, upper={hi}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        object.__setattr__(self, "fluid_inside", bool(self.fluid_inside))

    @property
    def dim(self) -> int:
        return len(self.lower)

    def _distance(self, position: Tensor) -> Tensor:
        lo, hi = _const(self.lower, position), _const(self.upper, position)
        q = (position - 0.5 * (lo + hi)).abs() - 0.5 * (hi - lo)
        outside = _safe_norm(q.clamp_min(0.0)) * (q.amax(-1) > 0)
        sd = outside + q.amax(-1).clamp_max(0.0)
        return -sd if self.fluid_inside else sd

    def surface_bounds(self) -> Tuple[Vector, Vector]:
        return self.lower, self.upper


@dataclass(frozen=True)
class _Ball(SignedDistance):
    center: Vector
    radius: float
    fluid_inside: bool = False
    _dims = (2, 3)

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vector(self.center, "center", self._dims))
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))
        object.__setattr__(self, "fluid_inside", bool(self.fluid_inside))

    @property
    def dim(self) -> int:
        return len(self.center)

    def _distance(self, position: Tensor) -> Tensor:
        sd = _safe_norm(position - _const(self.center, position)) - self.radius
        return -sd if self.fluid_inside else sd

    def _gradient(self, position: Tensor) -> Tensor:
        r = position - _const(self.center, position)
        n = r / _safe_norm(r).unsqueeze(-1)
        return -n if self.fluid_inside else n

    def surface_bounds(self) -> Tuple[Vector, Vector]:
        return (tuple(c - self.radius for c in self.center), tuple(c + self.radius for c in self.center))


@dataclass(frozen=True)
class Circle(_Ball):
    """Disk of ``radius`` [m] about ``center`` ``[2]``: fluid outside (obstacle) or inside.

    ``phi = ±(|x - c| - R)``, ``+`` for an obstacle.
    """

    _dims = (2,)


@dataclass(frozen=True)
class Sphere(_Ball):
    """Ball of ``radius`` [m] about ``center`` ``[3]``: fluid outside (obstacle) or inside.

    ``phi = ±(|x - c| - R)``, ``+`` for an obstacle.
    """

    _dims = (3,)


def point_segment_distance(position: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Euclidean distance [m] from points ``[..., d]`` to segments ``a``-``b`` (broadcast).

    ``t = clamp((x - a)·(b - a) / |b - a|^2, 0, 1)``, distance ``|x - a - t (b - a)|``.
    """
    ab = b - a
    ap = position - a
    denom = (ab * ab).sum(-1).clamp_min(torch.finfo(position.dtype).tiny)
    t = ((ap * ab).sum(-1) / denom).clamp(0.0, 1.0)
    return _safe_norm(ap - t.unsqueeze(-1) * ab)


@dataclass(frozen=True)
class Capsule(SignedDistance):
    """Segment ``a``-``b`` inflated by ``radius`` (2D stadium or 3D capsule).

    ``phi = ±(dist(x, segment) - R)``, ``+`` for an obstacle (``fluid_inside=False``).
    """

    a: Vector
    b: Vector
    radius: float
    fluid_inside: bool = False

    def __post_init__(self) -> None:
        a = _vector(self.a, "a")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", _vector(self.b, "b", (len(a),)))
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))
        object.__setattr__(self, "fluid_inside", bool(self.fluid_inside))

    @property
    def dim(self) -> int:
        return len(self.a)

    def _distance(self, position: Tensor) -> Tensor:
        sd = point_segment_distance(position, _const(self.a, position), _const(self.b, position)) - self.radius
        return -sd if self.fluid_inside else sd

    def surface_bounds(self) -> Tuple[Vector, Vector]:
        lo = tuple(min(p, q) - self.radius for p, q in zip(self.a, self.b))
        hi = tuple(max(p, q) + self.radius for p, q in zip(self.a, self.b))
        return lo, hi


def _chunks(n_points: int, n_elements: int):
    step = max(1, _PAIR_CHUNK // max(1, n_elements))
    for start in range(0, n_points, step):
        yield slice(start, min(n_points, start + step))


@dataclass(frozen=True)
class Polygon2D(SignedDistance):
    """Closed simple polygon (vertices in order, last joined to first): exact signed distance.

    The distance is the minimum point-segment distance over the edges (vectorised over
    ``[points, edges]``, in chunks of about 2M pairs); inside/outside comes from the even-odd
    crossing number of a ray along +x.

    Args:
        vertices: ``[M, 2]`` vertices [m], ``M >= 3``.
        fluid_inside: whether the fluid is inside the polygon (a container) or outside it.
    """

    vertices: Tuple[Vector, ...]
    fluid_inside: bool = False

    def __post_init__(self) -> None:
        try:
            verts = tuple(_vector(v, "vertices[i]", (2,)) for v in self.vertices)
        except TypeError:
            raise ValueError(f"vertices must be a sequence of 2D points, got {self.vertices!r}") from None
        if len(verts) < 3:
            raise ValueError(f"vertices must hold at least 3 points, got {len(verts)}")
        object.__setattr__(self, "vertices", verts)
        object.__setattr__(self, "fluid_inside", bool(self.fluid_inside))

    @property
    def dim(self) -> int:
        return 2

    def _distance(self, position: Tensor) -> Tensor:
        a = _const(self.vertices, position)
        b = torch.roll(a, -1, dims=0)
        out = []
        for sl in _chunks(position.shape[0], a.shape[0]):
            x = position[sl].unsqueeze(1)  # [n, 1, 2]
            dist = point_segment_distance(x, a, b).amin(1)
            xd = x.detach()
            ay, by = a[:, 1], b[:, 1]
            straddles = (ay > xd[..., 1]) != (by > xd[..., 1])
            dy = torch.where(straddles, by - ay, torch.ones_like(ay))
            x_cross = a[:, 0] + (xd[..., 1] - ay) * (b[:, 0] - a[:, 0]) / dy
            inside = ((straddles & (xd[..., 0] < x_cross)).sum(1) % 2) == 1
            sign = torch.where(inside == self.fluid_inside, 1.0, -1.0).to(position.dtype)
            out.append(sign * dist)
        return torch.cat(out) if out else position.new_zeros(0)

    def surface_bounds(self) -> Tuple[Vector, Vector]:
        xs, ys = zip(*self.vertices)
        return (min(xs), min(ys)), (max(xs), max(ys))


def _cross(u: Tensor, v: Tensor) -> Tensor:
    """Cross product along the last axis, broadcasting the leading axes."""
    u, v = torch.broadcast_tensors(u, v)
    return torch.linalg.cross(u, v, dim=-1)


def point_triangle_distance(position: Tensor, a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """Euclidean distance [m] from points ``[..., 3]`` to triangles ``a, b, c`` (broadcast).

    If the projection of ``x`` on the triangle's plane falls inside the triangle (all three
    edge tests ``((v_{k+1} - v_k) × (x - v_k)) · n >= 0``), the distance is the distance to the
    plane; otherwise it is the smallest distance to the three edges. Exact for non-degenerate
    triangles (Ericson 2005, §5.1.5, written with region tests on the edges).
    """
    n = _cross(b - a, c - a)
    n_len = _safe_norm(n)
    n_hat = n / n_len.unsqueeze(-1)
    plane = ((position - a) * n_hat).sum(-1)
    with torch.no_grad():
        e0 = (_cross(b - a, position - a) * n).sum(-1)
        e1 = (_cross(c - b, position - b) * n).sum(-1)
        e2 = (_cross(a - c, position - c) * n).sum(-1)
        inside = (e0 >= 0) & (e1 >= 0) & (e2 >= 0)
    edges = torch.minimum(torch.minimum(point_segment_distance(position, a, b),
                                        point_segment_distance(position, b, c)),
                          point_segment_distance(position, c, a))
    return torch.where(inside, plane.abs(), edges)


def _solid_angle(position: Tensor, a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """Signed solid angle [sr] of triangles seen from points (Van Oosterom & Strackee 1983)."""
    ra, rb, rc = a - position, b - position, c - position
    la, lb, lc = _safe_norm(ra), _safe_norm(rb), _safe_norm(rc)
    triple = (ra * _cross(rb, rc)).sum(-1)
    denom = (la * lb * lc + (ra * rb).sum(-1) * lc + (ra * rc).sum(-1) * lb + (rb * rc).sum(-1) * la)
    return 2.0 * torch.atan2(triple, denom)


@dataclass(frozen=True)
class TriangleMesh3D(SignedDistance):
    """Closed triangle mesh: exact signed distance by brute force over the triangles.

    ``|phi|`` is the minimum point-triangle distance (:func:`point_triangle_distance`);
    the side comes from the generalised winding number ``w = Σ Ω_f / (4π)`` (solid angles of
    Van Oosterom & Strackee 1983), inside where ``|w| > 1/2``, so either face orientation works
    and small cracks are tolerated. Cost is ``O(N F)``, evaluated in chunks of about 2M
    point-triangle pairs; meant for small meshes (a few thousand faces). For large meshes
    sample the distance once on a map grid (:func:`torchsph.boundary.maps.build_map` stores it).

    Args:
        vertices: ``[V, 3]`` vertex positions [m].
        faces: ``[F, 3]`` vertex indices (``0 <= index < V``), ``F >= 4``.
        fluid_inside: whether the fluid is inside the closed surface.
    """

    vertices: Tuple[Vector, ...]
    faces: Tuple[Tuple[int, int, int], ...]
    fluid_inside: bool = False

    def __post_init__(self) -> None:
        try:
            verts = tuple(_vector(v, "vertices[i]", (3,)) for v in self.vertices)
            faces = tuple(tuple(int(i) for i in f) for f in self.faces)
        except TypeError:
            raise ValueError("vertices must be [V, 3] floats and faces [F, 3] integers") from None
        if len(faces) < 4 or any(len(f) != 3 for f in faces):
            raise ValueError(f"faces must be [F, 3] with F >= 4 (a closed surface), got {len(faces)} faces")
        if any(not 0 <= i < len(verts) for f in faces for i in f):
            raise ValueError(f"faces must index vertices in [0, {len(verts)}), got an index outside it")
        object.__setattr__(self, "vertices", verts)
        object.__setattr__(self, "faces", faces)
        object.__setattr__(self, "fluid_inside", bool(self.fluid_inside))

    @property
    def dim(self) -> int:
        return 3

    def _triangles(self, like: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        v = _const(self.vertices, like)
        f = torch.as_tensor(self.faces, dtype=torch.int64, device=like.device)
        return v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]

    def _distance(self, position: Tensor) -> Tensor:
        a, b, c = self._triangles(position)
        out = []
        for sl in _chunks(position.shape[0], a.shape[0]):
            x = position[sl].unsqueeze(1)  # [n, 1, 3]
            dist = point_triangle_distance(x, a, b, c).amin(1)
            with torch.no_grad():
                winding = _solid_angle(x.detach(), a, b, c).sum(1) / (4.0 * math.pi)
                inside = winding.abs() > 0.5
            sign = torch.where(inside == self.fluid_inside, 1.0, -1.0).to(position.dtype)
            out.append(sign * dist)
        return torch.cat(out) if out else position.new_zeros(0)

    def surface_bounds(self) -> Tuple[Vector, Vector]:
        used = {i for f in self.faces for i in f}
        pts = [self.vertices[i] for i in used]
        return tuple(min(p[k] for p in pts) for k in range(3)), tuple(max(p[k] for p in pts) for k in range(3))


# ----------------------------------------------------------------------------------------------
# Combinations and motion
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Union(SignedDistance):
    """Union of the solids of several shapes: the fluid is where every shape says fluid.

    ``phi = min_k phi_k``: exact in the fluid, a lower bound of the depth where solids overlap
    (still 1-Lipschitz). The gradient is that of the shape attaining the minimum.

    Args:
        shapes: one or more shapes of the same dimension.
    """

    shapes: Tuple[SignedDistance, ...]

    def __post_init__(self) -> None:
        shapes = tuple(self.shapes)
        if not shapes or not all(isinstance(s, SignedDistance) for s in shapes):
            raise ValueError("shapes must be a non-empty sequence of SignedDistance shapes")
        if len({s.dim for s in shapes}) != 1:
            raise ValueError(f"shapes must share one dimension, got dims {[s.dim for s in shapes]}")
        object.__setattr__(self, "shapes", shapes)

    @property
    def dim(self) -> int:
        return self.shapes[0].dim

    def _distance(self, position: Tensor) -> Tensor:
        return torch.stack([s._distance(position) for s in self.shapes]).amin(0)

    def _gradient(self, position: Tensor) -> Tensor:
        phi = torch.stack([s._distance(position) for s in self.shapes])  # [K, N]
        grads = torch.stack([s._gradient(position) for s in self.shapes])  # [K, N, d]
        pick = phi.argmin(0)
        return grads.gather(0, pick.view(1, -1, 1).expand(1, -1, grads.shape[2])).squeeze(0)

    def surface_bounds(self) -> Optional[Tuple[Vector, Vector]]:
        boxes = [s.surface_bounds() for s in self.shapes]
        if any(b is None for b in boxes):
            return None
        lo = tuple(min(b[0][k] for b in boxes) for k in range(self.dim))
        hi = tuple(max(b[1][k] for b in boxes) for k in range(self.dim))
        return lo, hi


def rotation_matrix_2d(angle: float) -> Matrix:
    """Counter-clockwise rotation by ``angle`` [rad], as a ``2 x 2`` tuple."""
    c, s = math.cos(angle), math.sin(angle)
    return ((c, -s), (s, c))


def rotation_matrix_3d(axis: Sequence[float], angle: float) -> Matrix:
    """Rotation by ``angle`` [rad] about ``axis`` (right hand; Rodrigues' formula), ``3 x 3``."""
    x, y, z = _vector(axis, "axis", (3,))
    n = math.sqrt(x * x + y * y + z * z)
    if n == 0.0:
        raise ValueError(f"axis must be non-zero, got {axis!r}")
    x, y, z = x / n, y / n, z / n
    c, s = math.cos(angle), math.sin(angle)
    t = 1.0 - c
    return ((t * x * x + c, t * x * y - s * z, t * x * z + s * y),
            (t * x * y + s * z, t * y * y + c, t * y * z - s * x),
            (t * x * z - s * y, t * y * z + s * x, t * z * z + c))


def _matrix(value, dim: int, name: str) -> Matrix:
    try:
        m = tuple(tuple(float(v) for v in row) for row in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a {dim} x {dim} rotation matrix, got {value!r}") from None
    if len(m) != dim or any(len(row) != dim for row in m):
        raise ValueError(f"{name} must be a {dim} x {dim} rotation matrix, got {value!r}")
    for i in range(dim):
        for j in range(dim):
            dot = sum(m[k][i] * m[k][j] for k in range(dim))
            if abs(dot - (1.0 if i == j else 0.0)) > 1e-9:
                raise ValueError(f"{name} must be orthonormal (R^T R = I within 1e-9), got {value!r}")
    det = (m[0][0] * m[1][1] - m[0][1] * m[1][0]) if dim == 2 else (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))
    if det < 0:
        raise ValueError(f"{name} must be a proper rotation (det R = +1), got det {det:.3g}")
    return m


@dataclass(frozen=True)
class Posed(SignedDistance):
    """A shape given in its body frame, placed by a rotation ``R`` and translation ``t``.

    World to body: ``x' = R^T (x - t)``; ``phi(x) = phi_body(x')``, ``∇phi = R ∇phi_body(x')``.

    Args:
        shape: the shape in body coordinates.
        rotation: ``d x d`` proper rotation matrix (rows), default identity.
        translation: ``[d]`` [m], default zero.
    """

    shape: SignedDistance
    rotation: Optional[Matrix] = None
    translation: Optional[Vector] = None

    def __post_init__(self) -> None:
        if not isinstance(self.shape, SignedDistance):
            raise ValueError(f"shape must be a SignedDistance, got {type(self.shape).__name__}")
        d = self.shape.dim
        rot = (tuple(tuple(1.0 if i == j else 0.0 for j in range(d)) for i in range(d))
               if self.rotation is None else _matrix(self.rotation, d, "rotation"))
        trans = (0.0,) * d if self.translation is None else _vector(self.translation, "translation", (d,))
        object.__setattr__(self, "rotation", rot)
        object.__setattr__(self, "translation", trans)

    @property
    def dim(self) -> int:
        return self.shape.dim

    def to_body(self, position: Tensor) -> Tensor:
        """World positions ``[N, d]`` -> body-frame positions ``R^T (x - t)`` [m]."""
        return (position - _const(self.translation, position)) @ _const(self.rotation, position)

    def to_world_vector(self, vector: Tensor) -> Tensor:
        """Body-frame vectors ``[N, d]`` -> world vectors ``R v``."""
        return vector @ _const(self.rotation, vector).T

    def _distance(self, position: Tensor) -> Tensor:
        return self.shape._distance(self.to_body(position))

    def _gradient(self, position: Tensor) -> Tensor:
        return self.to_world_vector(self.shape._gradient(self.to_body(position)))

    def surface_bounds(self) -> Optional[Tuple[Vector, Vector]]:
        box = self.shape.surface_bounds()
        if box is None:
            return None
        corners = torch.cartesian_prod(*[torch.tensor([lo, hi], dtype=torch.float64) for lo, hi in zip(*box)])
        world = corners @ torch.tensor(self.rotation, dtype=torch.float64).T + torch.tensor(self.translation,
                                                                                           dtype=torch.float64)
        return tuple(world.amin(0).tolist()), tuple(world.amax(0).tolist())


@dataclass(frozen=True)
class RigidMotion:
    """A shape moving rigidly: ``translation(time)`` ``[d]`` [m] and ``rotation(time)`` ``d x d``.

    ``at(time)`` is the :class:`Posed` shape at that time. Maps are built for :attr:`shape` in
    its body frame (its key does not depend on the motion) and sampled at ``pose.to_body(x)``.

    Args:
        shape: the shape in body coordinates.
        translation: ``time [s] -> [d]`` [m], or ``None`` (fixed at the origin).
        rotation: ``time [s] -> d x d`` rotation matrix, or ``None`` (no rotation); see
            :func:`rotation_matrix_2d`, :func:`rotation_matrix_3d`.
    """

    shape: SignedDistance
    translation: Optional[Callable[[float], Sequence[float]]] = field(default=None, compare=False)
    rotation: Optional[Callable[[float], Sequence[Sequence[float]]]] = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.shape, SignedDistance):
            raise ValueError(f"shape must be a SignedDistance, got {type(self.shape).__name__}")
        for name in ("translation", "rotation"):
            value = getattr(self, name)
            if value is not None and not callable(value):
                raise ValueError(f"{name} must be a callable of time or None, got {value!r}")

    @property
    def dim(self) -> int:
        return self.shape.dim

    def at(self, time: float) -> Posed:
        """The pose at ``time`` [s]."""
        t = float(time)
        return Posed(self.shape,
                     rotation=None if self.rotation is None else self.rotation(t),
                     translation=None if self.translation is None else self.translation(t))

    def velocity(self, position: Tensor, time: float, *, step: float = 1e-6) -> Tensor:
        """Rigid-body velocity ``dt/dt + (dR/dt) R^T (x - t)`` [m/s] at world points ``[N, d]``.

        Derivatives by central differences over ``± step`` [s] of the pose functions.
        """
        _check_position(position, self.dim)
        before, after, now = self.at(time - step), self.at(time + step), self.at(time)
        dt_dt = (_const(after.translation, position) - _const(before.translation, position)) / (2 * step)
        dr_dt = (_const(after.rotation, position) - _const(before.rotation, position)) / (2 * step)
        body = now.to_body(position)  # R^T (x - t)
        return dt_dt + body @ dr_dt.T
