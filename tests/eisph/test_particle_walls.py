"""Particle walls (Adami et al. 2012): the wall-receiver pairs the wall pass reads."""

from __future__ import annotations

import pytest
import torch

import torchsph.eisph.particle_walls as boundary
from torchsph.cases import CASES, build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.eisph.config import EISPHConfig, WallSlip
from torchsph.eisph.particle_walls import adami_wall_state, wall_fluid_pairs
from torchsph.eisph.stages import NonPressureAcceleration
from torchsph.integrate.setup import build_step, step_config
from torchsph.neighbours import NeighbourPairs, find_pairs
from torchsph.neighbours.domain import Domain
from torchsph.particles.kinds import ParticleKind
from torchsph.scene.assemble import assemble_state
from torchsph.scene.files import load_scene_file
from torchsph.scene.sampling import lattice_block
from torchsph.scene.scene import SolverSettings, scene_kernel
from torchsph.sph.operators import pair_geometry


def _masked(pairs: NeighbourPairs, is_fluid: torch.Tensor) -> torch.Tensor:
    use = (~is_fluid)[pairs.receiver] & is_fluid[pairs.sender]
    return use.nonzero().squeeze(1)


@pytest.mark.parametrize("rows_from", [0, 10**9], ids=["rows", "mask"])
def test_wall_fluid_pairs_from_the_receiver_rows_equal_the_mask(monkeypatch, rows_from):
    monkeypatch.setattr(boundary, "_ROWS_FROM_PAIRS", rows_from)
    scene = build_scene(DamBreakConfig(resolution=12))
    state = scene.state
    pairs = find_pairs(state.position, cutoff=scene.kernel.support_radius, domain=scene.domain)
    idx = wall_fluid_pairs(pairs, state.is_fluid)
    expected = _masked(pairs, state.is_fluid)
    assert expected.numel() > 0
    assert torch.equal(idx, expected)
    # Every wall, fluid, no wall: the same as the mask too.
    for is_fluid in (torch.zeros_like(state.is_fluid), torch.ones_like(state.is_fluid),
                     torch.arange(state.num_particles) % 3 == 0):
        assert torch.equal(wall_fluid_pairs(pairs, is_fluid), _masked(pairs, is_fluid))


def test_wall_fluid_pairs_of_pairs_not_sorted_by_receiver(monkeypatch):
    monkeypatch.setattr(boundary, "_ROWS_FROM_PAIRS", 0)
    scene = build_scene(DamBreakConfig(resolution=12))
    state = scene.state
    pairs = find_pairs(state.position, cutoff=scene.kernel.support_radius, domain=scene.domain)
    order = torch.randperm(pairs.num_pairs, generator=torch.Generator().manual_seed(0))
    shuffled = NeighbourPairs(pairs.receiver[order], pairs.sender[order], pairs.r_ij[order], pairs.dist[order],
                              pairs.num_particles, pairs.cutoff, pairs.domain)
    assert torch.equal(wall_fluid_pairs(shuffled, state.is_fluid), _masked(shuffled, state.is_fluid))


# ------------------------------------------------------------------------------------------ wall slip


def _sliding_layer(slip: str):
    """A fluid layer sliding at a uniform U = 1 m/s over a floor of wall particles at rest: the
    viscous acceleration of each fluid particle, and its height above the floor [m]."""
    dx, nu = 0.01, 1e-3
    fluid = lattice_block([0.0, 0.0], [0.4, 0.08], dx)
    floor = lattice_block([0.0, -3 * dx], [0.4, 0.0], dx)
    state = assemble_state(fluid, [(floor, ParticleKind.WALL, (0.0, 0.0))], rest_density=1000.0, spacing=dx,
                           fluid_velocity=torch.tensor([1.0, 0.0], dtype=torch.float64).expand_as(fluid).clone())
    kernel = scene_kernel(SolverSettings(), dx, 2)
    pairs = find_pairs(state.position, cutoff=kernel.support_radius,
                       domain=Domain(lower=(0.0, -1.0), upper=(0.4, 1.0), periodic=(True, False)))
    geometry = pair_geometry(pairs, kernel, eta_sq=0.01 * kernel.smoothing_length ** 2)
    config = step_config(EISPHConfig(viscosity=nu), SolverSettings(wall_slip=slip))
    zero = torch.zeros_like(state.position)
    wall = adami_wall_state(state.pressure, state.velocity, state.density, zero, state.is_fluid, geometry)
    volume = state.mass / state.density
    accel = NonPressureAcceleration(config)(state, geometry, wall, zero, volume, nu)
    return accel[state.is_fluid], state.position[state.is_fluid, 1]


def test_a_free_slip_floor_exerts_no_shear_and_a_no_slip_one_drags_the_layer_beside_it():
    # A uniform flow has no velocity gradient: with the floor out of the viscous sum (free slip) the
    # viscous acceleration is zero to rounding. No slip (Adami et al. 2012): the floor's ghost
    # velocity -U drags the particles within the kernel's reach of it, and only those.
    free, _ = _sliding_layer("free-slip")
    assert free.abs().max() < 1e-9
    drag, y = _sliding_layer("no-slip")
    near = y < 0.021  # within the support (2 h = 2.6 dx) of the first wall layer (y = -dx / 2)
    assert (drag[near, 0] < 0).all()
    assert (drag[y < 0.01, 0] < -1.0).all()  # the first row: nu U / dx^2 = 10 m/s^2 sets the scale
    assert drag[~near].abs().max() < 1e-9


def test_solver_wall_slip_reaches_the_step_from_a_scene_file(tmp_path):
    path = tmp_path / "slip.toml"
    path.write_text('scene = "dam-break"\nresolution = 8\n[solver]\nwall_slip = "free-slip"\n')
    scene = build_scene(load_scene_file(path, {name: case.config for name, case in CASES.items()}))
    assert build_step(scene).config.wall_slip is WallSlip.FREE_SLIP
    assert build_step(build_scene(DamBreakConfig(resolution=8))).config.wall_slip is WallSlip.NO_SLIP
    with pytest.raises(ValueError, match="solver.wall_slip"):
        SolverSettings(wall_slip="partial")


def test_pair_fluid_flags_are_the_gathered_kinds_made_once_per_list_and_mask():
    """The flags are ``is_fluid`` at each pair's receiver and sender; a list's re-evaluations share
    them, and another mask (or the same one changed in place) gets its own."""
    from torchsph.neighbours.pairs import find_pairs

    g = torch.Generator().manual_seed(3)
    x = torch.rand(60, 2, generator=g, dtype=torch.float64)
    fluid = torch.rand(60, generator=g) < 0.6
    pairs = find_pairs(x, cutoff=0.3)
    receiver_fluid, sender_fluid = boundary.pair_fluid_flags(pairs, fluid)
    assert torch.equal(receiver_fluid, fluid[pairs.receiver]) and torch.equal(sender_fluid, fluid[pairs.sender])
    again = boundary.pair_fluid_flags(pairs.at(x + 0.0), fluid)
    assert again[0] is receiver_fluid and again[1] is sender_fluid
    other = ~fluid
    assert torch.equal(boundary.pair_fluid_flags(pairs, other)[0], other[pairs.receiver])
    fluid[:30] = True  # in place
    assert torch.equal(boundary.pair_fluid_flags(pairs, fluid)[1], fluid[pairs.sender])
