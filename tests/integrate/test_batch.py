"""Batches of independent scenes equal the scenes run one by one."""

from __future__ import annotations

import pytest
import torch

from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.cases.taylor_green import TaylorGreenConfig
from torchsph.integrate.batch import concatenate_states, run_batched, split_states
from torchsph.integrate.integrators import integrator_from_name
from torchsph.integrate.setup import build_step
from torchsph.neighbours import find_pairs

F64 = torch.float64


def _jittered(scene, seed: int):
    g = torch.Generator().manual_seed(seed)
    s = scene.state
    noise = 0.1 * scene.particle_spacing * (torch.rand(s.position.shape, generator=g, dtype=F64) - 0.5)
    position = torch.where(s.is_fluid.unsqueeze(1), s.position + noise, s.position)
    if scene.domain is not None:
        position = scene.domain.wrap(position)
    return s.replace(position=position)


@pytest.mark.parametrize("per_scene_dt", [False, True])
@pytest.mark.parametrize("name", ["symplectic-euler", "rk2"])
@pytest.mark.parametrize("case", ["taylor-green", "dam-break"])
def test_batched_scenes_equal_one_by_one(case, name, per_scene_dt):
    # Taylor-Green pins each scene's mean pressure (periodic box, no free surface); the dam break has
    # walls and a free surface. Three differently jittered copies of each, with a shared time step
    # or one per scene (the explicit pressure scales as 1 / dt^2: a mixed-up dt shows at once).
    cfg = TaylorGreenConfig(resolution=12) if case == "taylor-green" else DamBreakConfig(resolution=6)
    scene = build_scene(cfg)
    states = [_jittered(scene, seed) for seed in range(3)]
    integrator = integrator_from_name(name, build_step(scene))
    cutoff = scene.kernel.support_radius
    dt = 0.2 * scene.kernel.smoothing_length / max(scene.reference_speed, 1e-12)
    dts = [dt, 0.7 * dt, 0.4 * dt] if per_scene_dt else [dt] * 3
    together = run_batched(integrator, states, num_steps=5, dt=dts if per_scene_dt else dt, cutoff=cutoff,
                           domain=scene.domain)
    for s, got, dt_s in zip(states, together, dts):
        alone = run_batched(integrator, [s], num_steps=5, dt=dt_s, cutoff=cutoff, domain=scene.domain)[0]
        assert got.time == pytest.approx(alone.time, rel=1e-12) and alone.time == pytest.approx(5 * dt_s)
        moved = float((alone.position - s.position).abs().max())
        assert moved > 1e-6 * scene.particle_spacing  # not vacuous: the particles did move
        torch.testing.assert_close(got.position, alone.position, rtol=0, atol=1e-12 * scene.particle_spacing)
        scale = float(alone.pressure.abs().max()) + 1e-300
        torch.testing.assert_close(got.pressure, alone.pressure, rtol=0, atol=1e-10 * scale)


def test_concatenate_and_split_round_trip():
    scene = build_scene(TaylorGreenConfig(resolution=8))
    states = [_jittered(scene, seed) for seed in range(2)]
    batch = concatenate_states(states)
    assert batch.num_particles == 2 * states[0].num_particles
    assert torch.equal(torch.bincount(batch.batch), torch.tensor([64, 64]))
    assert len(set(batch.particle_id.tolist())) == batch.num_particles
    for a, b in zip(states, split_states(batch)):
        assert torch.equal(a.position, b.position) and torch.equal(a.particle_id, b.particle_id)


def test_concatenate_rejects_mixed_states():
    s = build_scene(TaylorGreenConfig(resolution=8)).state
    with pytest.raises(ValueError, match="at least one"):
        concatenate_states([])
    with pytest.raises(ValueError, match="float32"):
        concatenate_states([s, s.to(dtype=torch.float32)])
    with pytest.raises(ValueError, match="already a batch"):
        concatenate_states([concatenate_states([s])])


def test_scenes_at_different_times_keep_them():
    s = build_scene(TaylorGreenConfig(resolution=8)).state
    batch = concatenate_states([s, s.replace(time=1.0)])
    assert torch.equal(batch.time, torch.tensor([0.0, 1.0], dtype=F64))
    assert [part.time for part in split_states(batch)] == [0.0, 1.0]
    assert concatenate_states([s, s]).time == 0.0


def test_per_scene_time_steps_are_checked():
    scene = build_scene(TaylorGreenConfig(resolution=8))
    states = [scene.state, scene.state]
    cutoff = scene.kernel.support_radius
    with pytest.raises(ValueError, match="one time step per scene"):
        run_batched(build_step(scene), states, num_steps=1, dt=[1e-3], cutoff=cutoff, domain=scene.domain)
    with pytest.raises(ValueError, match="positive and finite"):
        run_batched(build_step(scene), states, num_steps=1, dt=[1e-3, float("nan")], cutoff=cutoff, domain=scene.domain)
    # A [B] time step needs a batched state.
    pairs = find_pairs(scene.state.position, cutoff=cutoff, domain=scene.domain)
    with pytest.raises(ValueError, match="batched state"):
        build_step(scene)(scene.state, pairs, torch.tensor([1e-3, 1e-3], dtype=F64))
