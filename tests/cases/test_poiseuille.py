"""Plane Poiseuille flow against its reference (``torchsph.cases.poiseuille``).

The default run holds short versions; the full acceptance runs of ``benchmarks/validation.py`` are
marked ``slow`` (``pytest -m slow``). Tolerances are the physical targets; where a short version
uses a shorter horizon or a coarser resolution, the comment says what that changes.
"""

from __future__ import annotations

import pytest

from torchsph.cases.poiseuille import validate as poiseuille


def test_poiseuille_profile_transient_and_steady():
    # 16 particles across the channel (the acceptance: 40): within the acceptance's 3 % of u_max at the
    # reference times of Morris et al. (1997) and 1 % at steady state (t = 1 s, 22 decay times).
    r = poiseuille(16)
    assert r["transient_error"] <= 0.03
    assert r["error"] <= 0.01


@pytest.mark.slow
def test_poiseuille_full():
    r = poiseuille(40)
    assert r["error"] <= 0.01  # steady state
    assert r["transient_error"] <= 0.03
