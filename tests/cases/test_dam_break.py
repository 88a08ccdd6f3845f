"""The dam break against its reference (``torchsph.cases.dam_break``).

The default run holds short versions; the full acceptance runs of ``benchmarks/validation.py`` are
marked ``slow`` (``pytest -m slow``). Tolerances are the physical targets; where a short version
uses a shorter horizon or a coarser resolution, the comment says what that changes.
"""

from __future__ import annotations

import pytest

from torchsph.cases import CASES
from torchsph.cases.dam_break import validate as dam_break


def test_dam_break_front_follows_martin_and_moyce():
    # 20 particles across the column (the acceptance: 50), to T = 2.5: the acceptance's target,
    # 0.15 RMS in Z without a time shift.
    r = dam_break(20, t_end_nd=2.5)
    assert r["error"] <= 0.15
    assert r["fluid_inside_walls_max"] == 0


@pytest.mark.slow
def test_dam_break_full():
    r = dam_break(50)
    assert r["error"] <= 0.15
    assert r["T_end"] >= 8.0 - 1e-6
    assert r["fluid_inside_walls_max"] == 0


def test_the_reference_is_martin_and_moyce_sorted_by_time():
    ref = CASES["dam-break"].reference()
    assert ref.shape[1] == 2 and ref.shape[0] > 10
    assert (ref[1:, 0] >= ref[:-1, 0]).all() and ref[0, 1] >= 1.0  # Z starts at the column width
