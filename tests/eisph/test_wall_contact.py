"""The no-penetration contact of fluid and wall particles (torchsph.eisph.wall_contact)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.eisph.wall_contact import wall_contact
from torchsph.integrate.loop import RunStats, simulate
from torchsph.neighbours.pairs import find_pairs
from torchsph.particles.kinds import ParticleKind
from torchsph.particles.state import ParticleState

DX = 0.01
R_C = 0.75 * DX


def _wall_and_particle(start, end, velocity, wall_velocity=(0.0, 0.0)):
    """Three wall layers at x = -0.5, -1.5, -2.5 dx (the face at x = 0), y = -10 .. 10 dx, and one
    fluid particle that moved from ``start`` to ``end`` [m] in a step, with ``velocity`` [m/s]."""
    ys = torch.arange(-10, 11, dtype=torch.float64) * DX
    walls = torch.stack([torch.cat([torch.full_like(ys, -(k + 0.5) * DX) for k in range(3)]), ys.repeat(3)], dim=1)
    position = torch.cat([torch.tensor([end], dtype=torch.float64), walls])
    n = position.shape[0]
    kind = torch.full((n,), int(ParticleKind.WALL), dtype=torch.int64)
    kind[0] = int(ParticleKind.FLUID)
    v = torch.tensor([wall_velocity], dtype=torch.float64).repeat(n, 1)
    v[0] = torch.tensor(velocity, dtype=torch.float64)
    state = ParticleState.create(position, mass=DX * DX, density=1.0, velocity=v, kind=kind)
    previous = position.clone()
    previous[0] = torch.tensor(start, dtype=torch.float64)
    pairs = find_pairs(previous, cutoff=2.6 * DX + 2.0 * DX)  # the support and the step's travel
    return state, previous, pairs


def _nearest_wall(state: ParticleState) -> float:
    return float((state.position[1:] - state.position[0]).norm(dim=1).min())


@pytest.mark.parametrize("y", [0.0, 0.5 * DX, 0.3 * DX])
def test_a_particle_thrown_past_the_first_layer_is_stopped_at_the_contact_distance(y):
    """A step long enough to land behind the first layer (1.5 dx into the wall) ends on the fluid side of
    the face, at least r_c from every wall particle, with its velocity into the wall dropped and its
    velocity along the wall kept, wherever along the layer it meets it."""
    state, previous, pairs = _wall_and_particle((0.6 * DX, y), (-0.9 * DX, y), (-3.0, 0.4))
    out = wall_contact(state, pairs, R_C, previous_position=previous[:, :])
    x = out.position[0]
    assert float(x[0]) > 0.0  # the fluid side of the wall face
    assert _nearest_wall(out) >= R_C * (1 - 1e-3)  # Jacobi passes: to a fraction of a per cent
    u = out.velocity[0]
    # The layers reach 10 dx either way: the wall normal is x to within the end effects, far out.
    assert float(u[1]) == pytest.approx(0.4, abs=1e-9)
    assert float(u[0]) == pytest.approx(0.0, abs=1e-9)
    assert torch.equal(out.position[1:], state.position[1:]) and torch.equal(out.velocity[1:], state.velocity[1:])


def test_without_the_replayed_path_a_particle_behind_the_first_layer_stays_in_the_wall():
    """Why the step's path is replayed: at the end position alone the first layer pushes into the wall
    as much as the second pushes out, and the particle stays behind the face."""
    state, previous, pairs = _wall_and_particle((0.6 * DX, 0.0), (-0.9 * DX, 0.0), (-3.0, 0.0))
    out = wall_contact(state, pairs, R_C)
    assert float(out.position[0, 0]) < 0.0


def test_velocity_into_a_moving_wall_is_dropped_relative_to_the_wall():
    """A wall sliding along y at 1 m/s: the normal part of the relative velocity goes, the tangential
    velocity of the particle is its own."""
    state, previous, pairs = _wall_and_particle((0.8 * DX, 0.0), (0.1 * DX, 0.0), (-1.0, 0.25),
                                                wall_velocity=(0.0, 1.0))
    out = wall_contact(state, pairs, R_C, previous_position=previous)
    assert out.velocity[0].tolist() == pytest.approx([0.0, 0.25], abs=1e-12)
    assert _nearest_wall(out) >= R_C * (1 - 1e-3)


def _wall_and_particles(moves):
    """``_wall_and_particle``'s walls with one fluid particle per ``(start, end, velocity)`` of ``moves``."""
    ys = torch.arange(-10, 11, dtype=torch.float64) * DX
    walls = torch.stack([torch.cat([torch.full_like(ys, -(k + 0.5) * DX) for k in range(3)]), ys.repeat(3)], dim=1)
    f = len(moves)
    position = torch.cat([torch.tensor([end for _, end, _ in moves], dtype=torch.float64), walls])
    kind = torch.full((position.shape[0],), int(ParticleKind.WALL), dtype=torch.int64)
    kind[:f] = int(ParticleKind.FLUID)
    v = torch.zeros_like(position)
    v[:f] = torch.tensor([u for _, _, u in moves], dtype=torch.float64)
    state = ParticleState.create(position, mass=DX * DX, density=1.0, velocity=v, kind=kind)
    previous = position.clone()
    previous[:f] = torch.tensor([start for start, _, _ in moves], dtype=torch.float64)
    return state, previous, find_pairs(previous, cutoff=2.6 * DX + 2.0 * DX)


def test_each_particle_in_contact_gets_what_it_gets_alone_bitwise():
    """The projection runs on the rows of the particles in reach only: two particles thrown at the
    wall far apart along it, one that comes within reach without touching, and one clear of it end
    bitwise where each ends alone (the same moves) (the wall normal reads the wall particles within 3 r_c, so they do
    not interact), and the walls keep their state."""
    # The two thrown ones travel as far (the moves of the replayed path are the longest travel's).
    moves = [((0.6 * DX, -5 * DX), (-0.9 * DX, -5 * DX), (-3.0, 0.4)),
             ((1.6 * DX, 5 * DX), (0.1 * DX, 5 * DX), (-1.0, 0.25)),
             ((1.7 * DX, 0.0), (0.9 * DX, 0.0), (-1.0, 0.0)),
             ((4.0 * DX, 1 * DX), (4.0 * DX, 1.1 * DX), (0.0, 1.0))]
    state, previous, pairs = _wall_and_particles(moves)
    out = wall_contact(state, pairs, R_C, previous_position=previous)
    f = len(moves)
    assert torch.equal(out.position[f:], state.position[f:]) and torch.equal(out.velocity[f:], state.velocity[f:])
    for i, move in enumerate(moves):
        alone, alone_previous, alone_pairs = _wall_and_particles([move])
        expected = wall_contact(alone, alone_pairs, R_C, previous_position=alone_previous)
        assert torch.equal(out.position[i], expected.position[0]) and torch.equal(out.velocity[i], expected.velocity[0])
    assert not torch.equal(out.position[0], state.position[0]) and not torch.equal(out.position[1], state.position[1])
    assert torch.equal(out.position[2:f], state.position[2:f])


def test_a_particle_clear_of_the_walls_is_left_bitwise_alone():
    state, previous, pairs = _wall_and_particle((1.2 * DX, 0.0), (0.9 * DX, 0.1 * DX), (-1.0, 0.0))
    assert wall_contact(state, pairs, R_C, previous_position=previous) is state


def test_a_fluid_at_rest_never_touches_the_walls():
    """At rest the fluid sits one spacing from the first wall layer: the contact (r_c = 0.75 dx) leaves
    the hydrostatic start bitwise as it is."""
    scene = build_scene(DamBreakConfig(resolution=8))
    state = scene.state
    pairs = find_pairs(state.position, cutoff=scene.kernel.support_radius)
    assert wall_contact(state, pairs, 0.75 * scene.particle_spacing, previous_position=state.position) is state


def _faces(scene):
    """``(left, right, bed)`` [m]: the wall lattice's faces, half a spacing before each first layer (the
    lattice continues the fluid's, so the far wall's first layer lies up to dx beyond the tank length)."""
    walls = scene.state.position[~scene.state.is_fluid]
    half = 0.5 * scene.particle_spacing
    length = scene.config.length
    return (float(walls[walls[:, 0] < 0, 0].max()) + half, float(walls[walls[:, 0] > length, 0].min()) - half,
            float(walls[walls[:, 1] < 0, 1].max()) + half)


def _thrown_block(contact: float):
    """The dam-break column (8 across) thrown at the far wall at 3 m/s (1.4 U_ref), at the scene's C."""
    cfg = DamBreakConfig(resolution=8)
    cfg = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, wall_contact=contact))
    scene = build_scene(cfg)
    s = scene.state
    velocity = torch.where(s.is_fluid.unsqueeze(1), torch.tensor([3.0, 0.0], dtype=s.velocity.dtype), s.velocity)
    return cfg, scene, s.replace(velocity=velocity)


def test_a_block_thrown_at_a_wall_never_enters_it_at_the_default_time_step():
    """The fluid reaches the far wall at 1.4 U_ref and piles up against it; no fluid particle is ever
    past a wall face, in any frame."""
    cfg, scene, start = _thrown_block(scene_contact := DamBreakConfig().solver.wall_contact)
    assert scene_contact > 1 / math.sqrt(2) and scene.solver.cfl >= 0.3  # the defaults this is about
    fluid = scene.state.kind[scene.state.particle_id.argsort()] == int(ParticleKind.FLUID)
    left, right, bed = _faces(scene)
    stats = RunStats()
    deepest = 0.0
    for frame in simulate(scene, state=start, t_end=0.15, frame_interval=0.0025, progress=False, stats=stats):
        x = frame.position[fluid]
        deepest = max(deepest, float((left - x[:, 0]).max()), float((x[:, 0] - right).max()),
                      float((bed - x[:, 1]).max()))
    assert deepest <= 0.0, f"a fluid particle {deepest / scene.particle_spacing:.3f} dx inside a wall"
    assert stats.steps > 50


def test_without_the_contact_the_thrown_block_gets_into_the_wall():
    """The same throw with the contact off: fluid passes the far wall's face (the case the contact is for)."""
    cfg, scene, start = _thrown_block(0.0)
    fluid = scene.state.kind[scene.state.particle_id.argsort()] == int(ParticleKind.FLUID)
    right = _faces(scene)[1]
    deepest = -math.inf
    try:
        for frame in simulate(scene, state=start, t_end=0.15, frame_interval=0.0025, progress=False):
            deepest = max(deepest, float((frame.position[fluid][:, 0] - right).max()))
    except Exception:  # noqa: BLE001 - a particle leaving the closed box is the same failure
        deepest = math.inf
    assert deepest > 0.0


def test_a_tiny_contact_distance_or_a_runaway_travel_caps_the_moves():
    """The moves of r_c / 2 are capped (``MAX_MOVES``): a contact distance of 1e-300 m or a travel of
    1e300 m finishes in at most that many moves instead of stalling the step; the result is finite."""
    state, previous, pairs = _wall_and_particle((0.6 * DX, 0.0), (-0.9 * DX, 0.0), (-3.0, 0.0))
    out = wall_contact(state, pairs, 1e-300, previous_position=previous)
    assert torch.isfinite(out.position).all()
    far = previous.clone()
    far[0, 0] = 1e300
    out = wall_contact(state, pairs, R_C, previous_position=far)
    assert torch.isfinite(out.position).all()


@pytest.mark.parametrize("value", [1e-300, 0.05, 1.0, 2.5, -0.1, float("nan"), True])
def test_solver_wall_contact_out_of_range_is_refused_naming_the_field(value):
    from torchsph.scene.scene import SolverSettings

    with pytest.raises(ValueError, match=r"solver\.wall_contact"):
        SolverSettings(wall_contact=value)


@pytest.mark.parametrize("value", [0.0, 0.1, 0.75, 0.99])
def test_solver_wall_contact_in_range_is_accepted(value):
    from torchsph.scene.scene import SolverSettings

    assert SolverSettings(wall_contact=value).wall_contact == value
