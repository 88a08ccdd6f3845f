"""Validation against analytic solutions and experiment.

The default run holds short versions; the full acceptance runs of ``benchmarks/validation.py`` are
marked ``slow`` (``pytest -m slow``). Tolerances are the physical targets; where a short version
uses a shorter horizon or a coarser resolution, the comment says what that changes.
"""

from __future__ import annotations

import math

import pytest

from torchsph.cases.dam_break import validate as dam_break
from torchsph.cases.hydrostatic import validate as hydrostatic
from torchsph.cases.lid_driven_cavity import validate as lid_driven_cavity
from torchsph.cases.lid_driven_cavity_3d import validate as lid_driven_cavity_3d
from torchsph.cases.poiseuille import validate as poiseuille
from torchsph.cases.taylor_green import validate as taylor_green


def test_hydrostatic_tank_settles_to_rho_g_h():
    # 40 particles over the depth (the acceptance resolution), to t = 5 sqrt(H/g) instead of 20.
    r = hydrostatic(40, t_end=5.0 * math.sqrt(1.0 / 9.81))
    assert r["error"] <= 0.02  # L2(p - rho g (H - y)) / (rho g H) after settling
    assert r["max_speed_over_sqrt_gH"] <= 0.005
    assert abs(r["bottom_force_over_weight"] - 1.0) <= 0.01


def test_dam_break_front_follows_martin_and_moyce():
    # 20 particles across the column (the acceptance: 50), to T = 2.5: the acceptance's target,
    # 0.15 RMS in Z without a time shift.
    r = dam_break(20, t_end_nd=2.5)
    assert r["error"] <= 0.15
    assert r["fluid_inside_walls_max"] == 0


def test_taylor_green_energy_decay_rate():
    # The acceptance resolution, 50 x 50, to t = 0.5 instead of 1: the kinetic energy follows e^{2bt}
    # within the acceptance's 2 %.
    r = taylor_green(50, t_end=0.5)
    assert r["error"] <= 0.02


def test_poiseuille_profile_transient_and_steady():
    # 16 particles across the channel (the acceptance: 40): within the acceptance's 3 % of u_max at the
    # reference times of Morris et al. (1997) and 1 % at steady state (t = 1 s, 22 decay times).
    r = poiseuille(16)
    assert r["transient_error"] <= 0.03
    assert r["error"] <= 0.01


def test_lid_driven_cavity_centrelines_match_ghia():
    # 30 particles per side (the acceptance: 50) to t = 15 s, averaged over the last 5 s. SPH's
    # no-slip walls sit half a spacing outside the fluid and smooth the boundary layers over a
    # kernel width, so the centrelines deviate by O(dx / L) from Ghia's 129^2 solution: the tolerance.
    r = lid_driven_cavity(30, t_end=15.0)
    assert r["error"] <= 1.0 / 30
    assert r["fluid_inside_walls_max"] == 0


# ------------------------------------------------------------------------------------ full runs


@pytest.mark.slow
def test_hydrostatic_full():
    r = hydrostatic(40)
    assert r["error"] <= 0.02
    assert r["max_speed_over_sqrt_gH"] <= 0.005
    assert abs(r["bottom_force_over_weight"] - 1.0) <= 0.01


@pytest.mark.slow
def test_taylor_green_full():
    coarse = taylor_green(50)
    assert coarse["error"] <= 0.02
    fine = taylor_green(100)
    assert fine["error"] < coarse["error"]


@pytest.mark.slow
def test_poiseuille_full():
    r = poiseuille(40)
    assert r["error"] <= 0.01  # steady state
    assert r["transient_error"] <= 0.03


@pytest.mark.slow
def test_dam_break_full():
    r = dam_break(50)
    assert r["error"] <= 0.15
    assert r["T_end"] >= 8.0 - 1e-6
    assert r["fluid_inside_walls_max"] == 0


@pytest.mark.slow
def test_lid_driven_cavity_full():
    r = lid_driven_cavity(50)  # to t = 20 s
    assert r["error"] <= 1.0 / 50  # O(dx / L), as in the short version
    assert r["fluid_inside_walls_max"] == 0


@pytest.mark.slow
def test_lid_driven_cavity_3d_full():
    # The LDC 3D dataset cavity (24 across, periodic z, h = dx) to t = 20 s: its flow is the 2D one,
    # so the z-averaged centrelines meet Ghia's to O(dx / L), and no fluid enters the walls.
    r = lid_driven_cavity_3d(24)
    assert r["error"] <= 1.0 / 24
    assert r["fluid_inside_walls_max"] == 0
