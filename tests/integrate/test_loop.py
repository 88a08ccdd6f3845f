"""Tests for torchsph.integrate.loop.simulate: frames, run statistics and blow-up detection."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.integrate.integrators import integrator_from_name
from torchsph.integrate.loop import simulate
from torchsph.integrate.policies import SPEED_LIMIT_FACTOR
from torchsph.integrate.setup import build_step
from torchsph.trajectory import RunStats, SimulationError
from torchsph.neighbours import cell_order
from torchsph.neighbours.brute_force import brute_force_pairs

F64 = torch.float64


@pytest.fixture(scope="module")
def scene():
    # The loop's mechanics at the old dam-break step (C = 0.1, one sweep): tens of steps in the
    # short runs below.
    cfg = DamBreakConfig(resolution=8)
    solver = dataclasses.replace(cfg.solver, cfl=0.1, pressure_sweeps=1, artificial_viscosity=0.1)
    return build_scene(dataclasses.replace(cfg, solver=solver))


def _first_fluid(scene) -> int:
    return int(scene.state.is_fluid.nonzero()[0])


# ---------------------------------------------------------------------------------------------- frames


def test_frames_in_id_order_and_stats(scene) -> None:
    state0 = scene.state
    # the loop keeps particles in cell order: make sure that is a real reordering of this scene
    order = cell_order(state0.position, cell_size=scene.kernel.support_radius, domain=scene.domain)
    assert not torch.equal(order, torch.arange(state0.num_particles))

    stats = RunStats()
    frames = list(simulate(scene, t_end=2e-3, frame_interval=4e-4, max_steps=5, progress=False, stats=stats))
    assert frames[0].time == 0.0 and frames[0].step == 0
    assert len(frames) >= 2
    n, d = state0.num_particles, state0.dim
    ids = state0.in_id_order()
    for frame in frames:
        assert frame.position.shape == (n, d) and frame.velocity.shape == (n, d)
        assert frame.pressure.shape == (n,) and frame.density.shape == (n,)
        # rows in particle_id order: walls (not advanced) sit exactly where they started, row by row,
        # and every fluid row is still close to its own start (a few steps of ~1e-4 s)
        wall = ids.is_wall
        assert torch.equal(frame.position[wall], ids.position[wall])
        fluid = ids.is_fluid
        assert float((frame.position[fluid] - ids.position[fluid]).norm(dim=1).max()) < 0.5 * scene.particle_spacing
    assert torch.equal(frames[0].position, ids.position)
    assert torch.equal(frames[0].pressure, ids.pressure)
    steps = [f.step for f in frames]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)

    assert stats.steps == 5
    assert stats.rebuilds >= 1
    assert stats.frames == len(frames)
    assert stats.num_particles == n
    assert stats.wall_time > 0
    assert stats.particle_steps_per_second > 0
    assert 0 < stats.min_dt <= stats.max_dt
    assert sum(stats.limiting.values()) == stats.steps  # adaptive dt: each step records its limit


@pytest.mark.parametrize("name", ["symplectic-euler", "rk2", "rk4"])
def test_every_evaluation_sees_every_pair_within_the_support(name: str) -> None:
    """The reused Verlet list holds, at every stage's positions, all pairs closer than the support
    (brute force) but those between two wall particles, which the default step never reads: the
    projection step evaluates at x^n only, so it needs no margin beyond the skin."""
    base = build_scene(DamBreakConfig(resolution=8))
    solver = dataclasses.replace(base.solver, cfl=0.5, skin_ratio=0.15)
    scene = build_scene(dataclasses.replace(base.config, solver=solver))
    step = build_step(scene)
    integrator = integrator_from_name(name, step)
    support = scene.kernel.support_radius
    evaluated = []
    acceleration = step.acceleration

    def checked(state, pairs, dt):
        exact = brute_force_pairs(state.position, cutoff=support)
        fluid = state.is_fluid.tolist()
        have = set(zip(pairs.receiver.tolist(), pairs.sender.tolist()))
        needed = {(i, j) for i, j in zip(exact.receiver.tolist(), exact.sender.tolist()) if fluid[i] or fluid[j]}
        missing = needed - have
        assert not missing, f"{len(missing)} pair(s) within the support missing at evaluation {len(evaluated)}"
        assert not any(not fluid[i] and not fluid[j] for i, j in have), "a wall-wall pair was handed to the step"
        evaluated.append(len(have))
        return acceleration(state, pairs, dt)

    step.acceleration = checked
    stats = RunStats()
    list(simulate(scene, t_end=1.0, max_steps=40, integrator=integrator, progress=False, stats=stats))
    assert len(evaluated) == 40 * integrator.stages
    if name == "symplectic-euler":
        assert integrator.stage_reach == 0.0
        assert stats.rebuilds < stats.steps  # the list is reused between rebuilds


def test_simulate_does_not_change_the_scene_state(scene) -> None:
    before = scene.state.position.clone(), scene.state.velocity.clone(), scene.state.pressure.clone()
    list(simulate(scene, t_end=1e-3, max_steps=3, progress=False))
    assert torch.equal(scene.state.position, before[0])
    assert torch.equal(scene.state.velocity, before[1])
    assert torch.equal(scene.state.pressure, before[2])


def _step_times(scene, **kwargs) -> list[float]:
    """The time after every step of a run (a frame interval shorter than any step: a frame per step)."""
    frames = list(simulate(scene, frame_interval=1e-9, progress=False, **kwargs))
    assert [f.step for f in frames] == list(range(len(frames)))
    return [f.time for f in frames]


@pytest.mark.parametrize("integrator", ["symplectic-euler", "rk2"])
def test_frames_are_the_first_steps_at_or_after_each_interval(scene, integrator: str) -> None:
    interval, t_end = 1e-3, 3e-3
    stats = RunStats()
    frames = list(simulate(scene, t_end=t_end, frame_interval=interval, integrator=integrator, progress=False,
                           stats=stats))
    steps = _step_times(scene, t_end=t_end, integrator=integrator)
    assert stats.steps == len(steps) - 1 >= 6  # several steps between frames (the adaptive dt is ~4e-4 s)
    want = [0] + [next(k for k, t in enumerate(steps) if t >= m * interval - 1e-15) for m in (1, 2)] + [stats.steps]
    assert [f.step for f in frames] == want
    assert [f.time for f in frames] == [steps[k] for k in want]  # each frame carries its step's time
    assert frames[-1].time == pytest.approx(t_end, abs=1e-15)  # the last step lands on the end


def test_fixed_dt_frames(scene) -> None:
    frames = list(simulate(scene, t_end=1e-3, frame_interval=5e-4, dt=1e-4, progress=False))
    assert [f.step for f in frames] == [0, 5, 10]
    assert [f.time for f in frames] == pytest.approx([0.0, 5e-4, 1e-3], abs=1e-12)


# ---------------------------------------------------------------------------------------------- blow-ups


def _run(scene, state, **kwargs):
    return list(simulate(scene, state=state, t_end=2e-3, max_steps=5, progress=False, **kwargs))


def test_nan_velocity_raises(scene) -> None:
    i = _first_fluid(scene)
    velocity = scene.state.velocity.clone()
    velocity[i, 0] = math.nan
    with pytest.raises(SimulationError, match=r"step 0\b.*non-finite") as info:
        _run(scene, scene.state.replace(velocity=velocity))
    assert info.value.step == 0 and info.value.time == 0.0
    assert "non-finite" in info.value.cause


def test_huge_velocity_raises(scene) -> None:
    i = _first_fluid(scene)
    velocity = scene.state.velocity.clone()
    velocity[i, 0] = 100.0 * scene.reference_speed
    assert 100.0 > SPEED_LIMIT_FACTOR
    with pytest.raises(SimulationError, match="reference speed") as info:
        _run(scene, scene.state.replace(velocity=velocity))
    assert "step 0" in str(info.value)


def test_particle_outside_closed_domain_raises(scene) -> None:
    assert scene.bounds is not None
    i = _first_fluid(scene)
    position = scene.state.position.clone()
    position[i, 0] = scene.bounds[0][0] - 5.0 * scene.particle_spacing
    with pytest.raises(SimulationError, match="left the closed domain") as info:
        _run(scene, scene.state.replace(position=position))
    assert "step 0" in str(info.value)


def test_blow_up_during_the_run_names_that_step(scene) -> None:
    """A body force that turns NaN on its third evaluation: the error names step 3 (one evaluation per
    symplectic-Euler step), not the start."""
    calls = {"n": 0}
    gravity = build_step(scene).body_force

    def failing_gravity(position: torch.Tensor) -> torch.Tensor:
        calls["n"] += 1
        g = gravity(position)
        return torch.full_like(g, math.nan) if calls["n"] == 3 else g

    broken = dataclasses.replace(scene, body_force=failing_gravity)
    with pytest.raises(SimulationError, match=r"step 3\b.*non-finite") as info:
        _run(broken, broken.state, integrator="symplectic-euler")
    assert info.value.step == 3
    assert info.value.time > 0.0


def test_valid_run_raises_nothing(scene) -> None:
    frames = _run(scene, scene.state)
    assert all(bool(torch.isfinite(f.position).all()) for f in frames)


def test_restart_from_a_later_time_keeps_frame_spacing_and_end_time(scene) -> None:
    """``simulate(scene, state=s)`` with ``s.time = t0 > 0`` (a resumed run): frames at the first steps past
    t0 + k ``frame_interval`` and the run ends on ``t_end``, as from t = 0."""
    t0, interval, t_end = 0.01, 1e-3, 0.012
    start = scene.state.replace(time=t0)
    frames = list(simulate(scene, state=start, t_end=t_end, frame_interval=interval, progress=False))
    steps = _step_times(scene, state=start, t_end=t_end)
    times = [f.time for f in frames]
    assert times[0] == t0 and times[-1] == pytest.approx(t_end, abs=1e-15)
    assert len(times) == 3  # t0, the first step past t0 + interval, t_end
    assert times[1] == min(t for t in steps if t >= t0 + interval - 1e-15)


# ---------------------------------------------------------------------------------------------- spills


def _spray_over_the_left_wall(scene) -> tuple[torch.Tensor, int]:
    """The scene's state with one fluid particle moved just inside the left wall, 3 dx above its top,
    flying left at 2 m/s: isolated (the support is 2.6 dx), it crosses the wall's plane within ~6 steps."""
    dx, top = scene.particle_spacing, scene.spill_height
    i = _first_fluid(scene)
    position, velocity = scene.state.position.clone(), scene.state.velocity.clone()
    position[i] = torch.tensor([0.3 * dx, top + 3.0 * dx], dtype=F64)
    velocity[i] = torch.tensor([-2.0, 0.0], dtype=F64)
    return scene.state.replace(position=position, velocity=velocity), int(scene.state.particle_id[i])


def test_spray_over_an_open_tank_wall_leaves_the_run(scene) -> None:
    """Fluid that goes over the top of a wall is taken out, frozen where it left, and the rest of the
    run does not see it: the other particles move as in a run without it (the spray particle had no
    neighbours, so only the summation order differs)."""
    assert scene.spill_height == scene.config.wall_height
    state, spray = _spray_over_the_left_wall(scene)
    stats = RunStats()
    frames = list(simulate(scene, state=state, t_end=6e-3, frame_interval=1e-3, progress=False, stats=stats))
    assert stats.spilled == 1
    assert frames[-1].time == pytest.approx(6e-3)
    dx = scene.particle_spacing
    track = torch.stack([f.position[spray] for f in frames])
    left = [k for k, f in enumerate(frames) if float(f.position[spray, 0]) < -0.5 * dx]
    assert left and left[0] >= 2  # it flew for a while, then stopped where it left
    first = left[0]
    assert float(track[first, 1]) > scene.spill_height
    assert float(track[first, 0]) > -0.5 * dx - 2.0 * stats.max_dt  # taken out at the step it crossed
    assert torch.equal(track[first:], track[first].expand_as(track[first:]))
    assert all(float(f.velocity[spray].abs().max()) == 0.0 for f in frames[first:])
    assert float(frames[first - 1].velocity[spray, 0]) == pytest.approx(-2.0, rel=1e-6)

    others = state.particle_id != spray
    without = list(simulate(scene, state=state.select(others), t_end=6e-3, frame_interval=1e-3, progress=False))
    assert [f.step for f in without] == [f.step for f in frames]
    keep = torch.arange(state.num_particles) != spray
    for a, b in zip(frames, without):
        assert torch.allclose(a.position[keep], b.position, rtol=0.0, atol=1e-12)
        assert torch.allclose(a.velocity[keep], b.velocity, rtol=0.0, atol=1e-9)


def test_spray_over_a_wall_is_a_blow_up_in_a_closed_scene(scene) -> None:
    state, _ = _spray_over_the_left_wall(scene)
    closed = dataclasses.replace(scene, spill_height=None)
    with pytest.raises(SimulationError, match="left the closed domain") as info:
        list(simulate(closed, state=state, t_end=6e-3, frame_interval=1e-3, progress=False))
    assert info.value.step >= 2


def test_fluid_outside_the_bounds_below_the_wall_top_is_a_blow_up(scene) -> None:
    """Only the region above the wall top is open: fluid beyond the far wall's plane at mid-height went
    through the wall."""
    i = _first_fluid(scene)
    position = scene.state.position.clone()
    position[i] = torch.tensor([scene.bounds[1][0] + 2.0 * scene.particle_spacing, 0.5 * scene.spill_height],
                               dtype=F64)
    with pytest.raises(SimulationError, match="left the closed domain"):
        _run(scene, scene.state.replace(position=position))


def test_resume_after_a_spill_continues_bitwise(scene, tmp_path) -> None:
    from torchsph.trajectory import LoopCheckpoint

    state, spray = _spray_over_the_left_wall(scene)
    run = dict(state=state, t_end=6e-3, frame_interval=1e-3, progress=False)
    checkpoints: list[LoopCheckpoint] = []
    straight = list(simulate(scene, on_checkpoint=checkpoints.append, **run))
    after = next(c for c in checkpoints if c.spilled is not None and c.frames < len(straight))
    after.save(tmp_path / "loop.pt")
    loaded = LoopCheckpoint.load(tmp_path / "loop.pt")
    assert loaded.spilled is not None and loaded.stats.spilled == 1
    assert loaded.spilled.particle_id.tolist() == [spray]
    run.pop("state")
    resumed = list(simulate(scene, resume_from=loaded, **run))
    assert len(resumed) == len(straight) - after.frames
    for a, b in zip(straight[after.frames:], resumed):
        assert a.step == b.step and a.time == b.time
        assert torch.equal(a.position, b.position) and torch.equal(a.velocity, b.velocity)
        assert torch.equal(a.pressure, b.pressure)
