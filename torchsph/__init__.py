"""torchsph: explicit incompressible SPH (EISPH) in PyTorch.

Data flow: scene -> particles -> neighbour pairs -> EISPH step -> integrator -> trajectory writer -> loader.
"""

from torchsph._version import __version__
from torchsph.api import RunResult, run
from torchsph.backend import retain_freed_memory
from torchsph.compile import CompiledStep, compile_step
from torchsph.eisph import EISPHConfig, EISPHStep, StepResult, ViscosityForm, WallSlip
from torchsph.integrate.integrators import RK4, Heun, SymplecticEuler, integrator_from_name
from torchsph.integrate.loop import simulate
from torchsph.trajectory import SimulationError
from torchsph.learning import PhysicalParameters, rollout
from torchsph.neighbours import Domain, NeighbourPairs, VerletList, build_verlet_list, cell_order, find_pairs
from torchsph.particles import ParticleKind, ParticleState
from torchsph.scene.scenes import SCENES, Scene, build_scene, default_config
from torchsph.sph import (
    KERNELS,
    CubicSpline,
    Kernel,
    QuinticSpline,
    WendlandC2,
    WendlandC4,
    kernel_from_name,
    sum_over_neighbours,
)

__all__ = [
    "__version__",
    "run",
    "RunResult",
    "simulate",
    "compile_step",
    "CompiledStep",
    "rollout",
    "retain_freed_memory",
    "PhysicalParameters",
    "SimulationError",
    "Scene",
    "SCENES",
    "build_scene",
    "default_config",
    "ParticleState",
    "ParticleKind",
    "EISPHConfig",
    "EISPHStep",
    "StepResult",
    "ViscosityForm",
    "WallSlip",
    "SymplecticEuler",
    "Heun",
    "RK4",
    "integrator_from_name",
    "Domain",
    "NeighbourPairs",
    "find_pairs",
    "cell_order",
    "VerletList",
    "build_verlet_list",
    "Kernel",
    "CubicSpline",
    "QuinticSpline",
    "WendlandC2",
    "WendlandC4",
    "KERNELS",
    "kernel_from_name",
    "sum_over_neighbours",
]
