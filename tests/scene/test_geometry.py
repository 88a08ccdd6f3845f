"""scene.geometry: the simple-polygon check against an exact brute-force reference."""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from torchsph.scene.geometry import polygon_area, polygon_defect, segments_intersect


def _shared_points(a, b, c, d) -> str:
    """How closed segments ab and cd meet, in exact rational arithmetic: 'none', 'point' or 'overlap'
    (a common piece of positive length). Solves a + s (b - a) = c + t (d - c) directly."""
    a, b, c, d = ([Fraction(x) for x in p] for p in (a, b, c, d))
    r = [b[0] - a[0], b[1] - a[1]]
    q = [d[0] - c[0], d[1] - c[1]]
    w = [c[0] - a[0], c[1] - a[1]]
    den = r[0] * q[1] - r[1] * q[0]
    if den != 0:
        s = (w[0] * q[1] - w[1] * q[0]) / den
        t = (w[0] * r[1] - w[1] * r[0]) / den
        return "point" if 0 <= s <= 1 and 0 <= t <= 1 else "none"
    if w[0] * r[1] - w[1] * r[0] != 0:
        return "none"  # parallel, on different lines
    rr = r[0] * r[0] + r[1] * r[1]
    t0 = (w[0] * r[0] + w[1] * r[1]) / rr
    t1 = t0 + (q[0] * r[0] + q[1] * r[1]) / rr
    lo, hi = max(min(t0, t1), 0), min(max(t0, t1), 1)
    return "none" if lo > hi else "point" if lo == hi else "overlap"


def _simple_reference(vertices) -> bool:
    """A polygon is simple iff its vertices are distinct, its area is non-zero, non-neighbouring edges
    share no point and neighbouring edges share only their common vertex."""
    n = len(vertices)
    if n < 3 or len({tuple(v) for v in vertices}) < n:
        return False
    edges = [(vertices[i], vertices[(i + 1) % n]) for i in range(n)]
    for i, j in itertools.combinations(range(n), 2):
        meet = _shared_points(*edges[i], *edges[j])
        neighbours = j == i + 1 or (i == 0 and j == n - 1)
        if meet == "overlap" or (meet == "point" and not neighbours):
            return False
    return polygon_area(vertices) != 0


@settings(max_examples=400, derandomize=True, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 4), st.integers(0, 4)), min_size=3, max_size=7))
def test_simple_polygon_check_matches_the_exact_reference(vertices):
    vertices = [list(map(float, v)) for v in vertices]
    assert (polygon_defect(vertices) is None) == _simple_reference(vertices), (vertices, polygon_defect(vertices))


@pytest.mark.parametrize("vertices, defect", [
    ([[0, 0], [1, 0], [0, 1]], None),
    ([[0, 0], [2, 0], [2, 2], [0, 2]], None),
    ([[0, 0], [4, 0], [4, 4], [2, 1], [0, 4]], None),                       # concave
    ([[0, 0], [1, 0]], "2 vertices, at least 3 needed"),
    ([[0, 0], [1, 0], [2, 0]], "zero area: every vertex on one line"),
    ([[0, 0], [1, 1], [1, 0], [0, 1]], "edges 0 and 2 cross"),              # bow tie
    ([[0, 0], [1, 0], [1, 0], [0, 1]], "vertices 1 and 2 are the same point"),
    ([[0, 0], [2, 0], [1, 0], [1, 1]], "edges 0 and 1 overlap"),            # doubling back
    ([[0, 0], [2, 0], [2, 2], [1, 0], [0, 2]], "edges 0 and 2 cross"),      # a vertex touching an edge
    ([[0, 0], [math.nan, 0], [0, 1]], "vertex 1 is not a finite point [x, y]"),
    ([[0, 0], [1e308, 0], [0, 1e308]], "its area overflows"),
])
def test_defects_are_named(vertices, defect):
    assert polygon_defect(vertices) == defect


def test_segments_intersect():
    assert segments_intersect((0, 0), (2, 2), (0, 2), (2, 0))
    assert segments_intersect((0, 0), (2, 0), (2, 0), (3, 1))         # touching ends
    assert segments_intersect((0, 0), (2, 0), (1, 0), (3, 0))         # collinear overlap
    assert not segments_intersect((0, 0), (1, 0), (2, 0), (3, 0))     # collinear, apart
    assert not segments_intersect((0, 0), (1, 1), (0, 1), (0.4, 0.6))
