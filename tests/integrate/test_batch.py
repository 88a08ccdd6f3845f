"""Batches of independent scenes equal the scenes run one by one."""

from __future__ import annotations

import pytest
import torch

from torchsph.integrate.batch import concatenate_states, run_batched, split_states
from torchsph.integrate.integrators import integrator_from_name
from torchsph.scene.scenes import DamBreakConfig, TaylorGreenConfig, build_scene

F64 = torch.float64


def _jittered(scene, seed: int):
    g = torch.Generator().manual_seed(seed)
    s = scene.state
    noise = 0.1 * scene.particle_spacing * (torch.rand(s.position.shape, generator=g, dtype=F64) - 0.5)
    position = torch.where(s.is_fluid.unsqueeze(1), s.position + noise, s.position)
    if scene.domain is not None:
        position = scene.domain.wrap(position)
    return s.replace(position=position)


@pytest.mark.parametrize("name", ["symplectic-euler", "rk2"])
@pytest.mark.parametrize("case", ["taylor-green", "dam-break"])
def test_batched_scenes_equal_one_by_one(case, name):
    # Taylor-Green pins each scene's mean pressure (periodic box, no free surface); the dam break has
    # walls and a free surface. Three differently jittered copies of each.
    cfg = TaylorGreenConfig(resolution=12) if case == "taylor-green" else DamBreakConfig(resolution=6)
    scene = build_scene(cfg)
    states = [_jittered(scene, seed) for seed in range(3)]
    integrator = integrator_from_name(name, scene.step)
    cutoff = scene.step.kernel.support_radius
    dt = 0.2 * scene.step.kernel.smoothing_length / max(scene.reference_speed, 1e-12)
    together = run_batched(integrator, states, num_steps=5, dt=dt, cutoff=cutoff, domain=scene.domain)
    for s, got in zip(states, together):
        alone = run_batched(integrator, [s], num_steps=5, dt=dt, cutoff=cutoff, domain=scene.domain)[0]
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
    with pytest.raises(ValueError, match="time"):
        concatenate_states([s, s.replace(time=1.0)])
    with pytest.raises(ValueError, match="float32"):
        concatenate_states([s, s.to(dtype=torch.float32)])
    with pytest.raises(ValueError, match="already a batch"):
        concatenate_states([concatenate_states([s])])
