"""Each built-in scene's validation metric, computed from its frames.

The validation cases (``hydrostatic``, ``taylor_green``, ``poiseuille``, ``dam_break``,
``lid_driven_cavity``) take the
resolution, an integrator and any other ``SolverSettings`` key as a keyword (``kernel=``, ``cfl=``);
``None`` keeps the scene's default.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import torch

from torchsph.integrate.loop import RunStats, simulate
from torchsph.io.runfile import Frame
from torchsph.particles.kinds import ParticleKind
from torchsph.particles.state import ParticleState
from torchsph.scene import metrics
from torchsph.scene.dataset_scenes import LidDrivenCavity3DConfig
from torchsph.scene.scenes import (
    DamBreakConfig,
    HydrostaticConfig,
    LidDrivenCavityConfig,
    PoiseuilleConfig,
    Scene,
    TaylorGreenConfig,
    build_scene,
)

__all__ = ["dam_break_front", "scene_metrics", "hydrostatic", "taylor_green", "poiseuille", "dam_break",
           "lid_driven_cavity", "lid_driven_cavity_3d", "cavity_errors",
           "POISEUILLE_TIMES"]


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
    if isinstance(cfg, (LidDrivenCavityConfig, LidDrivenCavity3DConfig)):
        errors = cavity_errors(scene, frames)
        if errors is None:
            return {}
        return {"ghia_centreline_rms": errors["rms"], "ghia_centreline_max": errors["max"],
                "averaged_from": errors["averaged_from"], "time": last.time}
    if isinstance(cfg, TaylorGreenConfig):
        def energy(f: Frame) -> float:
            return float((f.velocity[fluid] ** 2).sum())
        ratio = energy(last) / energy(frames[0])
        exact = math.exp(2.0 * cfg.decay_rate * last.time)
        return {"kinetic_energy_ratio": ratio, "analytic_ratio": exact,
                "kinetic_energy_relative_error": abs(ratio - exact) / exact, "time": last.time}
    return {}


def cavity_errors(scene: Scene, frames: list[Frame], *, average: float | None = None) -> dict | None:
    """The cavity's centrelines against Ghia et al. (1982), averaged over the frames of the last
    ``average`` seconds (default: the last quarter of the run); ``None`` unless Re = 100 (their table).

    See :func:`torchsph.scene.metrics.cavity_centreline_errors`; adds ``averaged_from`` [s].
    """
    cfg = scene.config
    if abs(cfg.reynolds - 100.0) > 1e-9:
        return None
    fluid = _kinds_in_id_order(scene) == int(ParticleKind.FLUID)
    t_last = frames[-1].time
    start = t_last - (0.25 * t_last if average is None else average) - 1e-9
    late = [f for f in frames if f.time >= start] or frames[-1:]
    kernel = scene.step.kernel
    if scene.state.dim == 3:
        # The cavity extruded along a periodic z: its flow is the 2D one, so the centrelines are
        # interpolated over the particles projected onto the x-y plane (a z average), 2D kernel.
        kernel = type(kernel)(kernel.smoothing_length, 2)
    errors = metrics.cavity_centreline_errors([f.position[fluid][:, :2] for f in late],
                                              [f.velocity[fluid][:, :2] for f in late], kernel,
                                              lid_velocity=cfg.lid_velocity)
    return {**errors, "averaged_from": late[0].time}


# ----------------------------------------------------------------------------- validation cases

POISEUILLE_TIMES = (0.0225, 0.045, 0.1125, 0.225, 0.45)


def _with_solver(cfg, integrator: str | None, solver: dict):
    """The config with other solver settings (``SolverSettings`` keys); ``None`` keeps the scene's default."""
    changes = {key: value for key, value in {"integrator": integrator, **solver}.items() if value is not None}
    if not changes:
        return cfg
    return dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, **changes))


def _run(scene, **kwargs):
    stats = RunStats()
    frames = list(simulate(scene, progress=False, stats=stats, **kwargs))
    return frames, stats


def _row(case, resolution, scene, error_name, error, stats, extra=None):
    return {"case": case, "resolution": resolution, "integrator": scene.solver.integrator,
            "kernel": scene.solver.kernel, "h_over_dx": scene.solver.smoothing_length_ratio, "metric": error_name,
            "error": error, "wall_time_s": stats.wall_time, "steps": stats.steps,
            "particles": stats.num_particles,
            "particle_steps_per_s": stats.particle_steps_per_second, **(extra or {})}


def hydrostatic(resolution: int, integrator: str | None = None, t_end: float | None = None,
    **solver: Any) -> dict:
    """L2 pressure error / (rho g H) at the end (t = 20 sqrt(H/g)) and the worst max|u| after settling."""
    cfg = HydrostaticConfig(resolution=resolution, t_end=t_end)
    cfg = _with_solver(cfg, integrator, solver)
    scene = build_scene(cfg)
    frames, stats = _run(scene, frame_interval=scene.t_end / 20)
    settle = 0.25 * scene.t_end if t_end is None else 0.4 * scene.t_end
    later = [scene_metrics(scene, [frames[0], f]) for f in frames if f.time >= settle]
    worst_l2 = max(m["pressure_l2_error"] for m in later)
    worst_u = max(m["max_speed_over_sqrt_gH"] for m in later)
    kinds = scene.state.kind[scene.state.particle_id.argsort()]
    last = frames[-1]
    final = ParticleState.create(last.position, mass=scene.state.mass[0].item(), density=cfg.rest_density,
                                 velocity=last.velocity, pressure=last.pressure, kind=kinds)
    bottom = (~final.is_fluid) & (final.position[:, 1] < 0)
    force = metrics.wall_force(final, scene.step.kernel, scene.step.config, wall_mask=bottom)
    weight = float(final.mass[final.is_fluid].sum()) * cfg.gravity
    return _row("hydrostatic", resolution, scene, "max L2(p)/(rho g H), t >= 5 sqrt(H/g)", worst_l2, stats,
                {"max_speed_over_sqrt_gH": worst_u, "fluid_particles": int((kinds == 0).sum()),
                 "bottom_force_over_weight": float(-force[1]) / weight})


def taylor_green(resolution: int, integrator: str | None = None, t_end: float = 1.0,
    **solver: Any) -> dict:
    """Max relative kinetic-energy error against e^{2bt} over 0 < t <= t_end."""
    cfg = TaylorGreenConfig(resolution=resolution, t_end=t_end)
    cfg = _with_solver(cfg, integrator, solver)
    scene = build_scene(cfg)
    frames, stats = _run(scene, frame_interval=t_end / 20)
    errors = [scene_metrics(scene, [frames[0], f])["kinetic_energy_relative_error"] for f in frames[1:]]
    curve = [(f.time, scene_metrics(scene, [frames[0], f])["kinetic_energy_ratio"]) for f in frames]
    return _row("taylor-green", resolution, scene, f"max |E/E0 - e^(2bt)| / e^(2bt), t <= {t_end:g}",
                max(errors), stats, {"curve": curve})


def poiseuille(resolution: int, integrator: str | None = None, t_end: float = 1.0,
    **solver: Any) -> dict:
    """Max |u - u_series| / u_max at the reference times (transient) and at t_end (steady)."""
    cfg = PoiseuilleConfig(resolution=resolution, t_end=t_end)
    cfg = _with_solver(cfg, integrator, solver)
    scene = build_scene(cfg)
    frames, stats = _run(scene, frame_interval=0.0225)
    fluid = scene.state.kind[scene.state.particle_id.argsort()] == 0
    transient, profiles, curves = 0.0, {}, {}
    for f in frames:
        near = [t for t in POISEUILLE_TIMES if abs(f.time - t) < 1e-9]
        if not near and abs(f.time - t_end) > 1e-9:
            continue
        y = f.position[fluid, 1].numpy()
        u = f.velocity[fluid, 0].numpy()
        exact = metrics.poiseuille_velocity(y, f.time, width=cfg.channel_width, body_force=cfg.body_force,
                                            viscosity=cfg.viscosity)
        err = float(np.abs(u - exact).max() / cfg.max_velocity)
        profiles[f"{f.time:.4g}"] = err
        order = np.argsort(y)
        curves[f"{f.time:.4g}"] = (y[order].tolist(), u[order].tolist())
        if near:
            transient = max(transient, err)
    steady = profiles[f"{t_end:.4g}"]
    return _row("poiseuille", resolution, scene, "max |u - u_exact| / u_max at t_end (steady)", steady, stats,
                {"transient_error": transient, "errors_by_time": profiles, "profiles": curves,
                 "channel_width": cfg.channel_width, "body_force": cfg.body_force, "viscosity": cfg.viscosity,
                 "max_velocity": cfg.max_velocity})


def dam_break(resolution: int, integrator: str | None = None, t_end_nd: float = 8.0,
    **solver: Any) -> dict:
    """RMS of Z against Martin & Moyce for T <= 2.5 (no time shift); the run goes on to T = t_end_nd."""
    cfg = DamBreakConfig(resolution=resolution)
    cfg = _with_solver(cfg, integrator, solver)
    scene = build_scene(cfg)
    frames, stats = _run(scene, t_end=t_end_nd * cfg.time_scale, frame_interval=0.05 * cfg.time_scale)
    times, front = dam_break_front(scene, frames)
    ref = metrics.martin_moyce_front(max_time=2.5)
    early = times <= 2.5 + 1e-9
    rms = metrics.front_rms_error(times[early], front[early], ref)
    # No fluid particle inside a wall: walls are x < 0, x > L, y < 0.
    fluid = scene.state.kind[scene.state.particle_id.argsort()] == 0
    inside = 0
    for f in frames:
        x = f.position[fluid]
        inside = max(inside, int(((x[:, 0] < 0) | (x[:, 0] > cfg.length) | (x[:, 1] < 0)).sum()))
    return _row("dam-break", resolution, scene, "RMS(Z - Z_MM), T <= 2.5", rms, stats,
                {"fluid_inside_walls_max": inside, "T_end": float(times[-1]), "curve": list(zip(times.tolist(),
                                                                                                  front.tolist()))})


def lid_driven_cavity(resolution: int, integrator: str | None = None, t_end: float = 20.0, average: float = 5.0,
                      **solver: Any) -> dict:
    """RMS of the centreline velocities against Ghia et al. (1982), Re = 100, in units of the lid speed.

    Runs to ``t_end`` (20 s: about 20 lid transits, steady to the eye from about 10 s) and averages the
    interpolated centrelines over the frames of the last ``average`` seconds (one every 0.25 s).
    Also reports whether every fluid particle stayed inside the cavity.
    """
    return _cavity_row("lid-driven-cavity", _with_solver(LidDrivenCavityConfig(resolution=resolution, t_end=t_end),
                                                        integrator, solver),
                       "RMS(u, v - Ghia) / U on the centrelines, Re = 100", average)


def lid_driven_cavity_3d(resolution: int = 24, integrator: str | None = None, t_end: float = 20.0,
                         average: float = 5.0, **solver: Any) -> dict:
    """The LDC 3D cavity (periodic z) against Ghia et al. (1982), Re = 100: its z-averaged centrelines.

    As :func:`lid_driven_cavity`, for ``lid-driven-cavity-3d`` with its default solver (h = dx). At
    Re = 100 the spanwise-periodic flow stays two-dimensional, so the 2D reference holds.
    """
    return _cavity_row("lid-driven-cavity-3d", _with_solver(LidDrivenCavity3DConfig(resolution=resolution,
                                                                                    t_end=t_end), integrator, solver),
                       "RMS(u, v - Ghia) / U on the z-averaged centrelines", average)


def _cavity_row(case: str, cfg, metric: str, average: float) -> dict:
    """Run a cavity config, frames every 0.25 s: its Ghia errors and whether fluid stayed in the cavity."""
    scene = build_scene(cfg)
    frames, stats = _run(scene, frame_interval=0.25)
    fluid = _kinds_in_id_order(scene) == int(ParticleKind.FLUID)
    errors = cavity_errors(scene, frames, average=average)
    in_plane = [f.position[fluid][:, :2] for f in frames]  # z of the 3D cavity is periodic
    inside = max(int(((x < 0) | (x > 1)).any(dim=1).sum()) for x in in_plane)
    return _row(case, cfg.resolution, scene, metric, errors["rms"], stats,
                {"max_error": errors["max"], "u_rms": errors["u_rms"], "v_rms": errors["v_rms"],
                 "profiles": errors["profiles"], "fluid_inside_walls_max": inside, "T_end": float(frames[-1].time)})