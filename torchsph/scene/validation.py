"""Each built-in scene's validation metric, computed from its frames."""

from __future__ import annotations

import math

import numpy as np
import torch

from torchsph.io.runfile import Frame
from torchsph.particles.kinds import ParticleKind
from torchsph.scene import metrics
from torchsph.scene.scenes import (
    DamBreakConfig,
    HydrostaticConfig,
    PoiseuilleConfig,
    Scene,
    TaylorGreenConfig,
)

__all__ = ["dam_break_front", "scene_metrics"]


def _kinds_in_id_order(scene: Scene) -> torch.Tensor:
    return scene.state.kind.index_select(0, torch.argsort(scene.state.particle_id))


def dam_break_front(scene: Scene, frames: list[Frame]) -> tuple[np.ndarray, np.ndarray]:
    """``(T, Z)`` of the surge front, T = t sqrt(2 g / a), Z = z / a; front = furthest fluid particle
    within 3 dx of the bed."""
    cfg: DamBreakConfig = scene.config
    fluid = _kinds_in_id_order(scene) == int(ParticleKind.FLUID)
    times = np.array([f.time / cfg.time_scale for f in frames])
    front = np.array([metrics.surge_front(f.position, fluid, layer=3.0 * scene.particle_spacing) / cfg.column_width
                      for f in frames])
    return times, front


def scene_metrics(scene: Scene, frames: list[Frame]) -> dict:
    """The scene's validation figures (empty for scenes without a reference)."""
    cfg = scene.config
    last = frames[-1]
    fluid = _kinds_in_id_order(scene) == int(ParticleKind.FLUID)
    if isinstance(cfg, DamBreakConfig):
        times, front = dam_break_front(scene, frames)
        out = {"front_final_Z": float(front[-1]), "T_final": float(times[-1])}
        if times[-1] >= 1.0:
            ref = metrics.martin_moyce_front(max_time=min(2.5, float(times[-1])))
            out["front_rms_error_T_le_2.5"] = metrics.front_rms_error(times, front, ref)
        return out
    if isinstance(cfg, HydrostaticConfig):
        y = last.position[fluid, 1]
        exact = cfg.rest_density * cfg.gravity * (cfg.depth - y)
        scale = cfg.rest_density * cfg.gravity * cfg.depth
        return {
            "pressure_l2_error": float(((last.pressure[fluid] - exact) ** 2).mean().sqrt() / scale),
            "max_speed_over_sqrt_gH": float(last.velocity[fluid].norm(dim=1).max() / math.sqrt(cfg.gravity * cfg.depth)),
        }
    if isinstance(cfg, PoiseuilleConfig):
        y = last.position[fluid, 1].numpy()
        u = last.velocity[fluid, 0].numpy()
        exact = metrics.poiseuille_velocity(y, last.time, width=cfg.channel_width, body_force=cfg.body_force,
                                            viscosity=cfg.viscosity)
        return {"profile_max_error_over_umax": float(np.abs(u - exact).max() / cfg.max_velocity),
                "time": last.time}
    if isinstance(cfg, TaylorGreenConfig):
        def energy(f: Frame) -> float:
            return float((f.velocity[fluid] ** 2).sum())
        ratio = energy(last) / energy(frames[0])
        exact = math.exp(2.0 * cfg.decay_rate * last.time)
        return {"kinetic_energy_ratio": ratio, "analytic_ratio": exact,
                "kinetic_energy_relative_error": abs(ratio - exact) / exact, "time": last.time}
    return {}
