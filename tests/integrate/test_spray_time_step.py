"""Ballistic spray does not set everyone's time step (torchsph.integrate.timestep.split_speeds and
TimeStepRule), and stays ballistic and outside the walls at its own, longer step."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.integrate.loop import RunStats, simulate
from torchsph.integrate.policies import TimeStepRule
from torchsph.integrate.timestep import (BALLISTIC_DISPLACEMENT, SPRAY_NEIGHBOURS, ballistic_radius, split_speeds,
                                         time_step_limits)
from torchsph.particles.kinds import ParticleKind

DX = 0.01
RADIUS = ballistic_radius(2.6 * DX, DX)


def _block_and_drops(drops, block_speed=3.0):
    """A 10 x 10 fluid block at ``block_speed`` [m/s] along x, a wall row below it, and ``drops``:
    ``(position, velocity)`` pairs of extra fluid particles."""
    g = torch.arange(10, dtype=torch.float64) * DX
    block = torch.cartesian_prod(g, g)
    wall = torch.stack([torch.arange(-5, 15, dtype=torch.float64) * DX, torch.full((20,), -DX)], dim=1)
    x = torch.cat([block, torch.tensor([p for p, _ in drops], dtype=torch.float64).reshape(-1, 2), wall])
    u = torch.zeros_like(x)
    u[:100, 0] = block_speed
    for k, (_, v) in enumerate(drops):
        u[100 + k] = torch.tensor(v, dtype=torch.float64)
    fluid = torch.zeros(x.shape[0], dtype=torch.bool)
    fluid[:100 + len(drops)] = True
    return x, u, fluid


def _brute_force(x, u, fluid, above):
    """The definition, particle by particle: spray has at most SPRAY_NEIGHBOURS other fluid particles
    within RADIUS; U_bulk is the largest speed of the rest (above at most where all faster ones are spray)."""
    speed = u.norm(dim=1)
    bulk, spray = [], []
    for i in torch.nonzero(fluid).flatten().tolist():
        others = int(((x[fluid] - x[i]).norm(dim=1) < RADIUS).sum()) - 1
        (spray if others <= SPRAY_NEIGHBOURS else bulk).append(float(speed[i]))
    u_bulk = max(bulk, default=0.0)
    u_bulk = u_bulk if u_bulk > above else min(above, max(u_bulk, max(spray, default=0.0)))
    faster = [s for s in spray if s > u_bulk]
    return u_bulk, max(faster, default=0.0)


@pytest.mark.parametrize("drops, expected", [
    ([], (3.0, 0.0)),  # no spray: the block's speed
    ([((0.3, 0.05), (8.0, 0.0))], (3.0, 8.0)),  # a lone drop far off: its own speed, apart
    ([((0.3, 0.05), (8.0, 0.0)), ((0.3, 0.06), (7.0, 1.0))], (3.0, 8.0)),  # a pair is spray too
    ([((0.3 + 0.01 * k, 0.05), (8.0, 0.0)) for k in range(4)], (8.0, 0.0)),  # four together: a jet, bulk
    ([((0.09 + RADIUS * 0.9, 0.05), (8.0, 0.0))], (8.0, 0.0)),  # within reach of the block: bulk
])
def test_split_speeds_tells_lone_spray_from_the_bulk(drops, expected):
    x, u, fluid = _block_and_drops(drops)
    got = split_speeds(x, u, fluid, above=2.0, radius=RADIUS, chunk=2)
    assert got == pytest.approx(expected, abs=1e-12)
    assert got == pytest.approx(_brute_force(x, u, fluid, 2.0), abs=1e-12)


def test_split_speeds_below_the_reference_speed_examines_nothing():
    x, u, fluid = _block_and_drops([((0.3, 0.05), (1.5, 0.0))], block_speed=1.0)
    assert split_speeds(x, u, fluid, above=2.0, radius=RADIUS) == (1.5, 0.0)


def test_the_rule_gives_spray_its_ballistic_limit_and_the_rest_the_courant_limit():
    x, u, fluid = _block_and_drops([((0.3, 0.05), (12.0, 0.0))])
    kind = torch.where(fluid, int(ParticleKind.FLUID), int(ParticleKind.WALL))
    from torchsph.particles.state import ParticleState
    state = ParticleState.create(x, mass=DX * DX, density=1.0, velocity=u, kind=kind)
    common = dict(smoothing_length=1.3 * DX, reference_speed=2.0, viscosity=0.0, max_body_acceleration=9.81, cfl=0.4)
    rule = TimeStepRule(**common, particle_spacing=DX, support_radius=2.6 * DX)
    dt, limiting = rule(12.0, time=0.0, next_frame=1.0, t_end=1.0, first=True, state=state)
    assert limiting == "ballistic" and dt == pytest.approx(BALLISTIC_DISPLACEMENT * DX / 12.0, rel=1e-15)
    assert dt > 0.4 * 1.3 * DX / 12.0  # longer than the Courant limit the drop would set for everyone
    plain = TimeStepRule(**common)  # without dx: every speed counts, as before
    assert plain(12.0, time=0.0, next_frame=1.0, t_end=1.0, first=True, state=state) == (
        pytest.approx(0.4 * 1.3 * DX / 12.0, rel=1e-15), "advective")
    slow = state.replace(velocity=torch.where(fluid.unsqueeze(1), u.clamp_max(3.0), u))  # drop slower than the block
    assert rule(3.0, time=0.0, next_frame=1.0, t_end=1.0, first=True, state=slow) == (
        pytest.approx(0.4 * 1.3 * DX / 3.0, rel=1e-15), "advective")
    limits = time_step_limits(**common, max_speed=3.0, spray_speed=12.0, particle_spacing=DX)
    assert limits.limiting == "ballistic" and limits.dt == limits.ballistic


def _with_drop(velocity, height_in_dx: float):
    """The dam break (8 across) with one more fluid particle, ``height_in_dx`` dx up at mid-tank."""
    scene = build_scene(DamBreakConfig(resolution=8))
    s = scene.state
    dx = scene.particle_spacing
    one = s.select(torch.nonzero(s.is_fluid).flatten()[:1])
    drop = one.replace(position=torch.tensor([[0.5 * scene.config.length, height_in_dx * dx]], dtype=s.position.dtype),
                       velocity=torch.tensor([velocity], dtype=s.position.dtype),
                       pressure=torch.zeros(1, dtype=s.position.dtype), particle_id=s.particle_id.max().reshape(1) + 1)
    return dataclasses.replace(scene, state=s.joined(drop))


def test_a_lone_drop_flies_on_a_parabola_at_its_own_step_and_stops_at_the_wall():
    """A drop thrown at 5 U_ref towards the far wall: the steps are the ballistic limit (dx per step),
    not the Courant limit its speed would set for all; each step moves it at most dx; its path is the
    parabola x0 + u0 t + g t^2 / 2 within symplectic Euler's g dt t; it never enters the wall."""
    scene = _with_drop((0.0, 0.0), 14.0)
    u0 = 5.0 * scene.reference_speed
    scene = _with_drop((u0, 0.0), 14.0)
    dx, h, g = scene.particle_spacing, scene.kernel.smoothing_length, scene.max_body_acceleration
    drop_id = int(scene.state.particle_id.max())
    x0 = scene.state.position[-1].clone()
    stats = RunStats()
    frames = list(simulate(scene, t_end=0.05, frame_interval=1e-9, progress=False, stats=stats))
    assert stats.limiting.get("ballistic", 0) > 10
    assert stats.min_dt > 1.5 * scene.solver.cfl * h / u0  # the drop did not set the Courant limit
    path = torch.stack([f.position[drop_id] for f in frames])
    # dx at the speed the step was chosen from; gravity adds at most g dt^2 within the step
    assert float((path[1:] - path[:-1]).norm(dim=1).max()) <= BALLISTIC_DISPLACEMENT * dx + g * stats.max_dt ** 2
    length = scene.config.length
    hit = next(k for k, f in enumerate(frames) if float(f.velocity[drop_id, 0]) < 0.5 * u0)
    for f in frames[:hit]:  # in flight: ballistic
        t = f.time
        exact = x0 + torch.tensor([u0 * t, -0.5 * g * t * t], dtype=x0.dtype)
        assert float((f.position[drop_id] - exact).norm()) <= g * stats.max_dt * t + 1e-12
    # The wall's lattice face: half a spacing before its first layer (the lattice continues the
    # fluid's, so that layer lies up to dx beyond the tank length).
    walls = scene.state.position[~scene.state.is_fluid]
    face = float(walls[walls[:, 0] > length, 0].min()) - 0.5 * dx
    assert max(float(f.position[drop_id, 0]) for f in frames) <= face  # never past the wall face
    # The contact took its speed into the wall (what the wall's pressure does with it afterwards is
    # slow: it holds the drop against gravity); the rest of its flight stays on the fluid side.
    assert abs(float(frames[hit].velocity[drop_id, 0])) < 1e-3 * u0
    assert all(math.isfinite(float(v)) for v in frames[-1].velocity[drop_id])
