"""Helpers the case files share: the dtype and device of a build, and the validation-run plumbing."""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import torch
from torch import Tensor

from torchsph.integrate.loop import RunStats, simulate
from torchsph.trajectory import Frame
from torchsph.particles.kinds import ParticleKind
from torchsph.scene.scene import Scene, SolverSettings, wall_layer_count

__all__ = ["build_dtype", "fluid_in_id_order", "with_solver", "run_frames", "validation_row", "JAX_SPH_WALL_LAYERS",
           "dataset_wall_layers"]

#: jax-sph's wall thickness in particle layers. The export's bounds (the outer wall corner moved to
#: 0) and the full-width lid row follow from it, so a kernel of shorter reach keeps all three.
JAX_SPH_WALL_LAYERS = 3


def build_dtype(config: object, dtype: torch.dtype | None) -> torch.dtype:
    """The dtype a builder makes its tensors in: ``dtype``, else the config's ``solver.dtype``."""
    return dtype if dtype is not None else config.solver.torch_dtype


def dataset_wall_layers(solver: SolverSettings) -> int:
    """Wall layers of a LagrangeBench scene: jax-sph's three, or more when the kernel reaches further."""
    return max(JAX_SPH_WALL_LAYERS, wall_layer_count(solver))


def fluid_in_id_order(scene: Scene) -> Tensor:
    """``[N]`` bool: the fluid rows of frames (rows in particle_id order)."""
    kind = scene.state.kind.index_select(0, torch.argsort(scene.state.particle_id))
    return kind == int(ParticleKind.FLUID)


def with_solver(cfg: Any, integrator: str | None, solver: dict) -> Any:
    """The config with other solver settings (``SolverSettings`` keys); ``None`` keeps the scene's default."""
    changes = {key: value for key, value in {"integrator": integrator, **solver}.items() if value is not None}
    if not changes:
        return cfg
    return dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, **changes))


def run_frames(scene: Scene, **kwargs: Any) -> tuple[list[Frame], RunStats]:
    """All frames of ``simulate(scene, **kwargs)`` and its ``RunStats``."""
    stats = RunStats()
    frames = list(simulate(scene, progress=False, stats=stats, **kwargs))
    return frames, stats


def validation_row(case: str, resolution: int, scene: Scene, error_name: str, error: float, stats: RunStats,
                   extra: dict | None = None) -> dict:
    """One row of a validation table: the case, its settings, the error and the run's cost."""
    return {"case": case, "resolution": resolution, "integrator": scene.solver.integrator,
            "kernel": scene.solver.kernel, "h_over_dx": scene.solver.smoothing_length_ratio, "metric": error_name,
            "error": error, "wall_time_s": stats.wall_time, "steps": stats.steps,
            "particles": stats.num_particles,
            "particle_steps_per_s": stats.particle_steps_per_second, **(extra or {})}


def frames_of(run: Any) -> Sequence[Frame]:
    """Every frame of a run file, in time order."""
    return [run.frame(i) for i in range(run.num_frames)]
