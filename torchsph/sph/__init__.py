"""SPH maths shared by every scheme: kernels, the neighbour sum, operators."""

from torchsph.sph.kernels import KERNELS, CubicSpline, Kernel, QuinticSpline, WendlandC2, WendlandC4, kernel_from_name
from torchsph.sph.scatter import sum_over_neighbours

__all__ = ["Kernel", "CubicSpline", "QuinticSpline", "WendlandC2", "WendlandC4", "KERNELS", "kernel_from_name",
           "sum_over_neighbours"]
