"""The hydrostatic tank against its reference (``torchsph.cases.hydrostatic``).

The default run holds short versions; the full acceptance runs of ``benchmarks/validation.py`` are
marked ``slow`` (``pytest -m slow``). Tolerances are the physical targets; where a short version
uses a shorter horizon or a coarser resolution, the comment says what that changes.
"""

from __future__ import annotations

import math

import pytest

from torchsph.cases.hydrostatic import validate as hydrostatic


def test_hydrostatic_tank_settles_to_rho_g_h():
    # 40 particles over the depth (the acceptance resolution), to t = 5 sqrt(H/g) instead of 20.
    r = hydrostatic(40, t_end=5.0 * math.sqrt(1.0 / 9.81))
    assert r["error"] <= 0.02  # L2(p - rho g (H - y)) / (rho g H) after settling
    assert r["max_speed_over_sqrt_gH"] <= 0.005
    assert abs(r["bottom_force_over_weight"] - 1.0) <= 0.01


@pytest.mark.slow
def test_hydrostatic_full():
    r = hydrostatic(40)
    assert r["error"] <= 0.02
    assert r["max_speed_over_sqrt_gH"] <= 0.005
    assert abs(r["bottom_force_over_weight"] - 1.0) <= 0.01
