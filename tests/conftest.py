"""Shared scenes of the learning tests: a tiny dam break (walls and a free surface), in float64."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch

from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.eisph import EISPHStep
from torchsph.integrate.setup import build_step
from torchsph.neighbours import find_pairs
from torchsph.particles import ParticleState
from torchsph.scene.scene import Scene

F64 = torch.float64
COLUMN = 0.05715  # Martin & Moyce's column width a [m]


@dataclass(frozen=True)
class TinyScene:
    """A built scene, a jittered start state and the scales that make the gradcheck variables O(1)."""

    scene: Scene
    step: EISPHStep
    state: ParticleState
    dt: float
    spacing: float  # dx [m]
    speed: float  # sqrt(g a) [m/s]
    pressure: float  # rho g a [Pa]


def subset(state: ParticleState, index: torch.Tensor) -> ParticleState:
    """The particles ``index`` of ``state`` (every field, ids kept)."""
    return state.replace(**{name: getattr(state, name).index_select(0, index)
                            for name in ("position", "velocity", "mass", "density", "pressure", "kind", "particle_id")})


def tiny_dam_break(seed: int = 0) -> TinyScene:
    """A 4 x 6 water column (24 fluid particles) in the corner of a tank, about 50 particles in all.

    Wall particles farther than one support radius (+5 %) from every fluid particle are dropped:
    Adami's wall state reads fluid senders only, so they cannot reach the fluid within a few steps.
    The fluid starts from the hydrostatic pressure, jittered by ±5 % dx and with random velocities
    up to ±0.025 m/s, which breaks the lattice symmetry (a symmetric start puts wall pressures and
    ∇·r exactly on the kinks of the clamps).
    """
    scene = build_scene(DamBreakConfig(resolution=4, column_height=1.5 * COLUMN, tank_length=2.0 * COLUMN))
    state = scene.state
    support = scene.kernel.support_radius
    pairs = find_pairs(state.position, cutoff=1.05 * support)
    fluid = state.is_fluid
    keep = fluid.clone()
    keep[pairs.receiver[fluid[pairs.sender]]] = True
    state = subset(state, keep.nonzero().squeeze(1))
    fluid_col = state.is_fluid.unsqueeze(1).to(F64)
    dx = COLUMN / 4
    generator = torch.Generator().manual_seed(seed)
    jitter = 0.1 * dx * (torch.rand(state.position.shape, generator=generator, dtype=F64) - 0.5)
    velocity = 0.05 * (torch.rand(state.position.shape, generator=generator, dtype=F64) - 0.5)
    state = state.replace(position=state.position + jitter * fluid_col, velocity=velocity * fluid_col)
    gravity = 9.81
    return TinyScene(scene=scene, step=build_step(scene), state=state, dt=2e-4, spacing=dx,
                     speed=math.sqrt(gravity * COLUMN), pressure=1000.0 * gravity * COLUMN)


@pytest.fixture(scope="module")
def tiny() -> TinyScene:
    return tiny_dam_break()
