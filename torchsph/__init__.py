"""torchsph: explicit incompressible SPH (EISPH) in PyTorch.

Data flow: scene -> particles -> neighbour pairs -> EISPH step -> integrator -> trajectory writer -> loader.
"""

from torchsph._version import __version__
from torchsph.api import RunResult, build_scene, generate_dataset, load_recipe, recipe_from_dict, run
from torchsph.backend import retain_freed_memory
from torchsph.cases import CASES, Case, default_config
from torchsph.integrate.compile import CompiledStep, compile_step
from torchsph.eisph import EISPHConfig, EISPHStep, StepResult, ViscosityForm, WallSlip
from torchsph.integrate.integrators import RK4, Heun, SymplecticEuler, integrator_from_name
from torchsph.integrate.loop import simulate
from torchsph.integrate.setup import build_step
from torchsph.trajectory import SimulationError
from torchsph.learning import PhysicalParameters, rollout
from torchsph.neighbours import Domain, NeighbourPairs, VerletList, build_verlet_list, cell_order, find_pairs
from torchsph.particles import ParticleKind, ParticleState
from torchsph.scene.scene import Scene, SolverSettings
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

def __getattr__(name: str) -> object:
    # SCENES: the registry as ``{name: (config class, builder)}``, read from ``CASES`` each time.
    if name == "SCENES":
        return {case_name: (case.config, case.build) for case_name, case in CASES.items()}
    raise AttributeError(f"module 'torchsph' has no attribute {name!r}")


__all__ = [
    "__version__",
    "run",
    "RunResult",
    "generate_dataset",
    "load_recipe",
    "recipe_from_dict",
    "simulate",
    "compile_step",
    "CompiledStep",
    "rollout",
    "retain_freed_memory",
    "PhysicalParameters",
    "SimulationError",
    "Scene",
    "SolverSettings",
    "SCENES",
    "CASES",
    "Case",
    "build_scene",
    "build_step",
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
