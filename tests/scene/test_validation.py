"""The validation helpers of ``torchsph.scene.validation``."""

from __future__ import annotations

import torch

from torchsph.io.runfile import Frame
from torchsph.particles.kinds import ParticleKind
from torchsph.cases._cavity import cavity_centreline_errors
from torchsph.cases.lid_driven_cavity_3d import LidDrivenCavity3DConfig
from torchsph.cases import build_scene
from torchsph.cases._cavity import cavity_errors


def test_3d_cavity_centrelines_are_the_z_average_of_its_layers():
    # A velocity field that does not vary along z: the 3D cavity's centrelines (particles projected
    # onto x-y, 2D kernel of the same h) equal those of any single z layer of it.
    scene = build_scene(LidDrivenCavity3DConfig(resolution=12, depth=0.25))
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
