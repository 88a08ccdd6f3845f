"""The lid-driven cavity against its reference (``torchsph.cases.lid_driven_cavity``).

The default run holds short versions; the full acceptance runs of ``benchmarks/validation.py`` are
marked ``slow`` (``pytest -m slow``). Tolerances are the physical targets; where a short version
uses a shorter horizon or a coarser resolution, the comment says what that changes.
"""

from __future__ import annotations

import pytest

from torchsph.cases.lid_driven_cavity import validate as lid_driven_cavity


def test_lid_driven_cavity_centrelines_match_ghia():
    # 30 particles per side (the acceptance: 50) to t = 15 s, averaged over the last 5 s. SPH's
    # no-slip walls sit half a spacing outside the fluid and smooth the boundary layers over a
    # kernel width, so the centrelines deviate by O(dx / L) from Ghia's 129^2 solution: the tolerance.
    r = lid_driven_cavity(30, t_end=15.0)
    assert r["error"] <= 1.0 / 30
    assert r["fluid_inside_walls_max"] == 0


@pytest.mark.slow
def test_lid_driven_cavity_full():
    r = lid_driven_cavity(50)  # to t = 20 s
    assert r["error"] <= 1.0 / 50  # O(dx / L), as in the short version
    assert r["fluid_inside_walls_max"] == 0
