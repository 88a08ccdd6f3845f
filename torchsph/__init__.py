"""torchsph: explicit incompressible SPH (EISPH) in PyTorch.

Data flow: scene -> particles -> neighbour pairs -> EISPH step -> integrator -> trajectory writer -> loader.
"""

from torchsph._version import __version__
from torchsph.neighbours import Domain, NeighbourPairs, VerletList, build_verlet_list, cell_order, find_pairs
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
