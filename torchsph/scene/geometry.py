"""Plane-geometry checks of scene input: is a vertex list a simple polygon?

Pure functions on Python floats (no tensors): a scene file's polygon is checked before anything is
sampled. Orientation tests are exact sign tests of float cross products; ``O(M^2)`` in the vertex
count, which is small in a scene file.
"""

from __future__ import annotations

import math
from typing import Sequence

__all__ = ["polygon_defect", "polygon_area", "segments_intersect"]

Point = Sequence[float]


def polygon_area(vertices: Sequence[Point]) -> float:
    """Signed shoelace area [m^2] of the closed polygon ``vertices`` (counter-clockwise positive)."""
    n = len(vertices)
    return 0.5 * sum(vertices[i][0] * vertices[(i + 1) % n][1] - vertices[(i + 1) % n][0] * vertices[i][1]
                     for i in range(n))


def _cross(o: Point, a: Point, b: Point) -> float:
    """z of (a - o) x (b - o): > 0 if o, a, b turn left, 0 if collinear."""
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _sign(value: float) -> int:
    return (value > 0) - (value < 0)


def _within(p: Point, a: Point, b: Point) -> bool:
    """Whether ``p``, collinear with segment ``ab``, lies on it (ends included)."""
    return min(a[0], b[0]) <= p[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= p[1] <= max(a[1], b[1])


def segments_intersect(a: Point, b: Point, c: Point, d: Point) -> bool:
    """Whether the closed segments ``ab`` and ``cd`` share a point (touching and overlapping count)."""
    d1, d2 = _sign(_cross(c, d, a)), _sign(_cross(c, d, b))
    d3, d4 = _sign(_cross(a, b, c)), _sign(_cross(a, b, d))
    if d1 * d2 < 0 and d3 * d4 < 0:
        return True
    return ((d1 == 0 and _within(a, c, d)) or (d2 == 0 and _within(b, c, d))
            or (d3 == 0 and _within(c, a, b)) or (d4 == 0 and _within(d, a, b)))


def polygon_defect(vertices: Sequence[Point]) -> str | None:
    """Why ``vertices`` (``[M][2]``, in order, the last joined to the first) do not bound a simple polygon,
    in a few words (``"edges 0 and 2 cross"``), or ``None`` if they do.

    Edge ``i`` runs from vertex ``i`` to vertex ``i + 1`` (mod M). A simple polygon has at least 3
    vertices, all finite and distinct, non-zero area, and edges that meet only where neighbours share
    a vertex (no crossing, touching or doubling back).
    """
    n = len(vertices)
    if n < 3:
        return f"{n} vertices, at least 3 needed"
    for i, v in enumerate(vertices):
        if len(v) != 2 or not all(math.isfinite(c) for c in v):
            return f"vertex {i} is not a finite point [x, y]"
    seen: dict[tuple[float, float], int] = {}
    for i, v in enumerate(vertices):
        key = (float(v[0]), float(v[1]))
        if key in seen:
            return f"vertices {seen[key]} and {i} are the same point"
        seen[key] = i
    area = polygon_area(vertices)
    if not math.isfinite(area):
        return "its area overflows"
    if all(_cross(vertices[0], vertices[1], v) == 0 for v in vertices[2:]):
        return "zero area: every vertex on one line"
    edges = [(vertices[i], vertices[(i + 1) % n]) for i in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            (a, b), (c, d) = edges[i], edges[j]
            if j == i + 1 or (i == 0 and j == n - 1):
                # Neighbours share one vertex; they must not run back along each other.
                shared, p, q = (b, a, d) if j == i + 1 else (a, b, c)
                if _cross(shared, p, q) == 0 and (p[0] - shared[0]) * (q[0] - shared[0]) \
                        + (p[1] - shared[1]) * (q[1] - shared[1]) > 0:
                    return f"edges {i} and {j} overlap"
                continue
            if segments_intersect(a, b, c, d):
                return f"edges {i} and {j} cross"
    if area == 0.0:
        return "zero area"
    return None
