"""Particle walls (Adami et al. 2012): the wall-receiver pairs the wall pass reads."""

from __future__ import annotations

import pytest
import torch

import torchsph.eisph.particle_walls as boundary
from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.eisph.particle_walls import wall_fluid_pairs
from torchsph.neighbours import NeighbourPairs, find_pairs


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
