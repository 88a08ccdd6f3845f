"""What a run holds in memory, estimated before it starts, against what the machine has available.

The step's memory is dominated by arrays with one entry per neighbour pair: the Verlet list (pairs
within ``support (1 + skin_ratio)``), the pairs within the support the step evaluates, their kernel
geometry and the per-pair terms of each stage, and at a rebuild the candidate pairs of the cell
stencil, which outnumber the kept pairs by the stencil's volume over the sphere's (more so in 3D).
The estimate counts those arrays per Verlet pair, as int64 index arrays and float arrays of the
scene's dtype, plus the particles' own state; ``tests/integrate/test_memory_estimate.py`` holds it
against the anonymous memory high-water mark of small runs.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import torch

from torchsph.scene.scene import SolverSettings

__all__ = ["neighbours_per_particle", "run_memory_bytes", "available_memory_bytes", "check_run_memory",
           "format_bytes"]

_INDEX_BYTES = 8
_FLOAT_BYTES = {"float32": 4, "float64": 8}


def _index_arrays_per_pair(dim: int) -> int:
    # receiver and sender of the Verlet list and of the step's list, the cached CSR order, and the
    # rebuild's candidate ranks (the stencil holds more candidates per pair as d grows)
    return 4 + 3 * dim


def _float_arrays_per_pair(dim: int, shifting: bool) -> int:
    # r_ij and |r_ij| of both lists, the kernel value, gradient and Laplacian weights, the stages'
    # gathered and scaled pair terms (vectors of d), and the candidates' squared distances: they grow
    # as d^2 (d-vectors times a stencil that grows with d). Shifting adds its own gradient terms.
    return 5 * dim * dim - 1 + (2 * dim + 4 if shifting else 0)


def _particle_arrays(dim: int) -> int:
    # position, velocity, their stage copies and increments (d each); pressure, density, mass, and
    # the per-particle sums of the step
    return 6 * dim + 10


def neighbours_per_particle(solver: SolverSettings, dim: int) -> float:
    """Pairs per particle in the Verlet list of a particle inside the fluid: the lattice sites within
    ``support (1 + skin_ratio)``, i.e. the volume of that ball in units of dx^d."""
    radius = solver.support_ratio() * (1.0 + solver.skin_ratio)
    ball = math.pi * radius ** 2 if dim == 2 else 4.0 / 3.0 * math.pi * radius ** 3 if dim == 3 else 2.0 * radius
    return ball


def run_memory_bytes(num_particles: int, dim: int, solver: SolverSettings, *, shifting: bool = False) -> int:
    """Estimated peak memory [bytes] of stepping ``num_particles`` particles in ``dim`` dimensions."""
    float_bytes = _FLOAT_BYTES.get(solver.dtype, 8)
    pairs = num_particles * neighbours_per_particle(solver, dim)
    per_pair = _INDEX_BYTES * _index_arrays_per_pair(dim) + float_bytes * _float_arrays_per_pair(dim, shifting)
    per_particle = float_bytes * _particle_arrays(dim) + _INDEX_BYTES * 4
    return int(pairs * per_pair + num_particles * per_particle)


def _meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_available() -> int | None:
    """What a cgroup v2 memory limit (a container's) leaves, if one is set."""
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit == "max":
            return None
        return int(limit) - int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
    except (OSError, ValueError):
        return None


def available_memory_bytes(device: torch.device | str | None = None) -> int | None:
    """Memory [bytes] a run could still take here: free device memory on a GPU; else the system's
    available memory (``MemAvailable``, a container's limit if lower; else free physical pages).
    ``None`` where it cannot be told."""
    device = torch.device(device) if device is not None else torch.device("cpu")
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    if device.type != "cpu":
        return None
    found = [value for value in (_meminfo_available(), _cgroup_available()) if value is not None]
    if not found:
        try:
            found = [os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")]
        except (ValueError, OSError, AttributeError):
            return None
    return max(0, min(found))


def format_bytes(count: float) -> str:
    """``12.3 GiB``: a byte count in binary units."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if count < 1024 or unit == "PiB":
            return f"{count:.3g} {unit}" if unit != "B" else f"{int(count)} B"
        count /= 1024
    raise AssertionError("unreachable")


def check_run_memory(num_particles: int, dim: int, solver: SolverSettings, *, shifting: bool = False,
                     device: torch.device | str | None = None, what: str = "the scene",
                     available: int | None = None) -> int:
    """The estimate of :func:`run_memory_bytes`; refused if it exceeds the memory available.

    Args:
        what: names the setting that sized the run in the message (``"resolution = 100000"``).
        available: bytes available (default :func:`available_memory_bytes` on ``device``).

    Raises:
        ValueError: ``"<what>: the run's estimated memory must fit the <available> available, got <estimate>
            (<N> particles, <k> neighbours each)"``.
    """
    estimate = run_memory_bytes(num_particles, dim, solver, shifting=shifting)
    if available is None:
        available = available_memory_bytes(device)
    if available is not None and estimate > available:
        raise ValueError(f"{what}: the run's estimated memory must fit the {format_bytes(available)} available, "
                         f"got {format_bytes(estimate)} ({num_particles:.3g} particles, "
                         f"{neighbours_per_particle(solver, dim):.0f} neighbours each)")
    return estimate
