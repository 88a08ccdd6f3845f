"""The 3D lid-driven cavity against its reference (``torchsph.cases.lid_driven_cavity_3d``).

The default run holds short versions; the full acceptance runs of ``benchmarks/validation.py`` are
marked ``slow`` (``pytest -m slow``). Tolerances are the physical targets; where a short version
uses a shorter horizon or a coarser resolution, the comment says what that changes.
"""

from __future__ import annotations

import pytest
import torch

from torchsph.cases import build_scene
from torchsph.cases._cavity import cavity_centreline_errors, cavity_errors
from torchsph.cases.lid_driven_cavity_3d import LidDrivenCavity3DConfig
from torchsph.cases.lid_driven_cavity_3d import validate as lid_driven_cavity_3d
from torchsph.trajectory import Frame
from torchsph.particles.kinds import ParticleKind


@pytest.mark.slow
def test_lid_driven_cavity_3d_full():
    # The LDC 3D dataset cavity (24 across, periodic z, h = dx) to t = 20 s: its flow is the 2D one,
    # so the z-averaged centrelines meet Ghia's to O(dx / L), and no fluid enters the walls.
    r = lid_driven_cavity_3d(24)
    assert r["error"] <= 1.0 / 24
    assert r["fluid_inside_walls_max"] == 0


def test_3d_cavity_centrelines_are_the_z_average_of_its_layers():
    # A velocity field that does not vary along z: the 3D cavity's centrelines (particles projected
    # onto x-y, 2D kernel of the same h) equal those of any single z layer of it.
    scene = build_scene(LidDrivenCavity3DConfig(resolution=12, depth=0.5))
    state = scene.state.in_id_order()
    x = state.position
    u = torch.stack([torch.sin(torch.pi * x[:, 0]) * (2 * x[:, 1] - 1), -x[:, 0] * (1 - x[:, 0]),
                     torch.zeros_like(x[:, 0])], dim=1)
    frame = Frame(time=1.0, step=1, position=x, velocity=u, pressure=state.pressure, density=state.density)
    errors = cavity_errors(scene, [frame])

    fluid = state.kind == int(ParticleKind.FLUID)
    z0 = fluid & (x[:, 2] == x[fluid, 2].min())
    kernel = type(scene.kernel)(scene.kernel.smoothing_length, 2)
    layer = cavity_centreline_errors([x[z0, :2]], [u[z0, :2]], kernel, lid_velocity=1.0)
    assert torch.isfinite(torch.tensor(errors["rms"]))
    assert abs(errors["rms"] - layer["rms"]) < 1e-12
    assert abs(errors["max"] - layer["max"]) < 1e-12
