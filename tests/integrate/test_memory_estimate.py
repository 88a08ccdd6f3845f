"""The memory estimate of a run (``torchsph.integrate.memory``) against the peak memory of real runs,
and the particle counts it is given before a scene is built (``torchsph.api``)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from torchsph.api import _estimated_particles, build_scene, resolve_config
from torchsph.integrate.memory import available_memory_bytes, check_run_memory, format_bytes, run_memory_bytes
from torchsph.scene.scene import SolverSettings

REPO = Path(__file__).resolve().parents[2]

# The anonymous memory of stepping a scene (Verlet rebuilds included) over that of the built scene, as
# the command line runs it. With freed memory retained (never returned to the kernel) the anonymous
# resident memory after the steps is their high-water mark. File-backed pages (the libraries' code)
# are left out: how many of them a process maps depends on what other processes left in the page cache.
_PEAK = """
import json, sys, torch
from torchsph.api import build_scene, resolve_config
from torchsph.backend import retain_freed_memory
from torchsph.integrate.loop import simulate
from torchsph.integrate.memory import run_memory_bytes

def anonymous():
    return [int(line.split()[1]) * 1024 for line in open("/proc/self/status") if line.startswith("RssAnon")][0]

assert retain_freed_memory()
torch.set_num_threads(1)
config = resolve_config(sys.argv[1], resolution=int(sys.argv[2]), dtype=sys.argv[3])
scene = build_scene(config)
start = anonymous()
for _ in simulate(scene, max_steps=12, progress=False, frame_interval=1e9):
    pass
estimate = run_memory_bytes(scene.state.num_particles, scene.state.dim, scene.solver,
                            shifting=bool(getattr(config, "shifting", 0.0)))
print(json.dumps({"measured": anonymous() - start, "estimate": estimate}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc and /proc/self/status")
@pytest.mark.parametrize("scene, resolution, dtype", [("dam-break", 40, "float64"), ("taylor-green-3d", 12, "float32")])
def test_the_estimate_is_the_measured_peak_within_a_factor(scene, resolution, dtype):
    done = subprocess.run([sys.executable, "-c", _PEAK, scene, str(resolution), dtype], capture_output=True, text=True,
                          check=True, env={"PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    result = json.loads(done.stdout.splitlines()[-1])
    assert 0.6 < result["measured"] / result["estimate"] < 1.6, result


def test_the_estimate_grows_with_particles_dimension_and_precision():
    solver = SolverSettings()
    assert run_memory_bytes(2000, 2, solver) == pytest.approx(2 * run_memory_bytes(1000, 2, solver), rel=1e-6)
    assert run_memory_bytes(1000, 3, solver) > 5 * run_memory_bytes(1000, 2, solver)
    assert run_memory_bytes(1000, 2, dataclasses.replace(solver, dtype="float32")) < run_memory_bytes(1000, 2, solver)
    assert run_memory_bytes(1000, 2, solver, shifting=True) > run_memory_bytes(1000, 2, solver)


def test_a_run_above_the_available_memory_is_refused_with_the_estimate():
    solver = SolverSettings()
    estimate = run_memory_bytes(10**6, 2, solver)
    assert check_run_memory(10**6, 2, solver, available=estimate) == estimate
    with pytest.raises(ValueError) as refused:
        check_run_memory(10**6, 2, solver, available=estimate // 2, what="resolution = 9999")
    assert str(refused.value) == (f"resolution = 9999: the run's estimated memory must fit the "
                                  f"{format_bytes(estimate // 2)} available, got {format_bytes(estimate)} "
                                  f"(1e+06 particles, 42 neighbours each)")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/meminfo")
def test_the_available_memory_is_some_of_the_physical_memory():
    available = available_memory_bytes()
    assert available is not None and 0 < available <= os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.parametrize("scene, overrides", [
    ("dam-break", {"resolution": 48}),
    ("dam-break", {"resolution": 40, "walls": "density-map"}),
    ("lid-driven-cavity", {"resolution": 40}),
    ("taylor-green-3d", {"resolution": 20}),
    ("lid-driven-cavity-3d", {"resolution": 20}),
    ("dam-break-tank", {"particle_spacing": 0.01}),
    (str(REPO / "examples" / "scenes" / "custom-drop.toml"), {"spacing": 0.005}),
])
def test_the_particle_count_before_the_build_is_the_built_one_within_a_few_percent(scene, overrides):
    config = resolve_config(scene, **overrides)
    what, count, dim = _estimated_particles(config)
    built = build_scene(config)
    assert dim == built.state.dim and what.startswith(next(iter(overrides)))
    assert count == pytest.approx(built.state.num_particles, rel=0.05)


def test_a_scene_as_coarse_as_its_coarse_build_is_sized_by_its_own_build():
    assert _estimated_particles(resolve_config("dam-break", resolution=8)) is None
