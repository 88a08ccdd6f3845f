"""The tensors of one simulation."""

from torchsph.particles.kinds import ParticleKind
from torchsph.particles.state import ParticleState

__all__ = ["ParticleKind", "ParticleState"]
