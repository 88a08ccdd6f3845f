"""Particle kinds: what each particle is, exported as ``particle_type``."""

from __future__ import annotations

from enum import IntEnum

__all__ = ["ParticleKind"]


class ParticleKind(IntEnum):
    """Kinds of particles. Values are the ``particle_type`` codes written to run files and datasets.

    FLUID particles move with the flow. WALL particles are fixed. MOVING_WALL particles carry a
    prescribed velocity (a lid, a paddle) used by the boundary conditions; like walls they are not
    advanced by the integrator (the lid of a cavity slides along itself).
    """

    FLUID = 0
    WALL = 1
    MOVING_WALL = 2
