"""Validation of the EISPH solver against analytic solutions and experiment.

Cases: the hydrostatic tank (p = rho g (H - y)), Taylor–Green (kinetic-energy decay e^{2bt}),
transient Poiseuille (Morris et al. 1997 series) and the Martin & Moyce (1952) dam break (surge
front). Writes ``benchmarks/results/validation.{json,md}`` and PNG plots.

    .venv/bin/python benchmarks/validation.py            # full resolution (tens of minutes)
    .venv/bin/python benchmarks/validation.py --quick    # small versions (about a minute)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchsph.integrate.loop import RunStats, simulate
from torchsph.scene import metrics
from torchsph.scene.scenes import (
    DamBreakConfig,
    HydrostaticConfig,
    PoiseuilleConfig,
    SolverSettings,
    TaylorGreenConfig,
    build_scene,
)
from torchsph.scene.validation import dam_break_front, scene_metrics

POISEUILLE_TIMES = (0.0225, 0.045, 0.1125, 0.225, 0.45)


def _run(scene, **kwargs):
    stats = RunStats()
    frames = list(simulate(scene, progress=False, stats=stats, **kwargs))
    return frames, stats


def _row(case, resolution, integrator, error_name, error, stats, extra=None):
    return {"case": case, "resolution": resolution, "integrator": integrator, "metric": error_name,
            "error": error, "wall_time_s": stats.wall_time, "steps": stats.steps,
            "particles": stats.num_particles,
            "particle_steps_per_s": stats.particle_steps_per_second, **(extra or {})}


def hydrostatic(resolution: int, integrator: str = "symplectic-euler") -> dict:
    """L2 pressure error / (rho g H) at the end (t = 20 sqrt(H/g)) and the worst max|u| after settling."""
    cfg = HydrostaticConfig(resolution=resolution, solver=SolverSettings(integrator=integrator))
    scene = build_scene(cfg)
    frames, stats = _run(scene, frame_interval=scene.t_end / 20)
    settle = 0.25 * scene.t_end
    later = [scene_metrics(scene, [frames[0], f]) for f in frames if f.time >= settle]
    worst_l2 = max(m["pressure_l2_error"] for m in later)
    worst_u = max(m["max_speed_over_sqrt_gH"] for m in later)
    kinds = scene.state.kind[scene.state.particle_id.argsort()]
    return _row("hydrostatic", resolution, integrator, "max L2(p)/(rho g H), t >= 5 sqrt(H/g)", worst_l2, stats,
                {"max_speed_over_sqrt_gH": worst_u, "fluid_particles": int((kinds == 0).sum())})


def taylor_green(resolution: int, integrator: str = "symplectic-euler", t_end: float = 1.0) -> dict:
    """Max relative kinetic-energy error against e^{2bt} over 0 < t <= t_end."""
    cfg = TaylorGreenConfig(resolution=resolution, t_end=t_end, solver=SolverSettings(integrator=integrator,
                                                                                         viscosity_form="morris"))
    scene = build_scene(cfg)
    frames, stats = _run(scene, frame_interval=t_end / 20)
    errors = [scene_metrics(scene, [frames[0], f])["kinetic_energy_relative_error"] for f in frames[1:]]
    curve = [(f.time, scene_metrics(scene, [frames[0], f])["kinetic_energy_ratio"]) for f in frames]
    return _row("taylor-green", resolution, integrator, f"max |E/E0 - e^(2bt)| / e^(2bt), t <= {t_end:g}",
                max(errors), stats, {"curve": curve})


def poiseuille(resolution: int, integrator: str = "symplectic-euler", t_end: float = 1.0) -> dict:
    """Max |u - u_series| / u_max at the reference times (transient) and at t_end (steady)."""
    cfg = PoiseuilleConfig(resolution=resolution, t_end=t_end, solver=SolverSettings(integrator=integrator,
                                                                                        viscosity_form="morris"))
    scene = build_scene(cfg)
    frames, stats = _run(scene, frame_interval=0.0225)
    fluid = scene.state.kind[scene.state.particle_id.argsort()] == 0
    transient, profiles = 0.0, {}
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
        if near:
            transient = max(transient, err)
    steady = profiles[f"{t_end:.4g}"]
    return _row("poiseuille", resolution, integrator, "max |u - u_exact| / u_max at t_end (steady)", steady, stats,
                {"transient_error": transient, "errors_by_time": profiles})


def dam_break(resolution: int, integrator: str = "symplectic-euler", t_end_nd: float = 8.0) -> dict:
    """RMS of Z against Martin & Moyce for T <= 2.5 (no time shift); the run goes on to T = t_end_nd."""
    cfg = DamBreakConfig(resolution=resolution, solver=SolverSettings(integrator=integrator))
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
    return _row("dam-break", resolution, integrator, "RMS(Z - Z_MM), T <= 2.5", rms, stats,
                {"fluid_inside_walls_max": inside, "T_end": float(times[-1]), "curve": list(zip(times.tolist(),
                                                                                                  front.tolist()))})


def _table(rows: list[dict]) -> str:
    lines = ["| case | resolution | integrator | metric | error | wall s | particle-steps/s |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['resolution']} | {r['integrator']} | {r['metric']} | {r['error']:.4f} | "
                     f"{r['wall_time_s']:.1f} | {r['particle_steps_per_s']:.3g} |")
    return "\n".join(lines)


def _plots(rows: list[dict], out: Path) -> None:
    try:
        from torchsph.io.plots import plot_curves, plot_front
    except ImportError:
        return
    for r in rows:
        if r["case"] == "dam-break":
            t, z = np.array(r["curve"]).T
            plot_front(t, z, metrics.martin_moyce_front(), out / f"validation_dam_break_{r['resolution']}.png")
        if r["case"] == "taylor-green":
            t, e = np.array(r["curve"]).T
            b = TaylorGreenConfig().decay_rate
            plot_curves([("torchsph", t, e, "o-"), ("analytic e^{2bt}", t, np.exp(2 * b * t), "k--")],
                        out / f"validation_taylor_green_{r['resolution']}.png", xlabel="t [s]",
                        ylabel="E / E0", title="Taylor–Green, Re = 100", logy=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small resolutions")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--cases", nargs="*", default=["hydrostatic", "taylor-green", "poiseuille", "dam-break"])
    args = parser.parse_args(argv)
    torch.set_num_threads(2)
    args.out.mkdir(parents=True, exist_ok=True)
    if os.getloadavg()[0] > 0.5:
        print(f"warning: load average {os.getloadavg()[0]:.2f}: timings are unreliable", file=sys.stderr)
    plan = {
        "hydrostatic": [(hydrostatic, 12 if args.quick else 40)],
        "taylor-green": [(taylor_green, 16 if args.quick else 50)] + ([] if args.quick else [(taylor_green, 100)]),
        "poiseuille": [(poiseuille, 10 if args.quick else 40)],
        "dam-break": [(dam_break, 10 if args.quick else 50)],
    }
    rows = []
    for case in args.cases:
        for fn, res in plan[case]:
            started = time.perf_counter()
            row = fn(res)
            rows.append(row)
            print(f"{case} {res}: {row['metric']} = {row['error']:.4f} ({time.perf_counter() - started:.0f} s)",
                  flush=True)
    table = _table(rows)
    print(table)
    machine = {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
               "torch": torch.__version__, "date": time.strftime("%Y-%m-%d")}
    name = "validation_quick" if args.quick else "validation"
    (args.out / f"{name}.json").write_text(json.dumps({"machine": machine, "rows": rows}, indent=1))
    (args.out / f"{name}.md").write_text(table + "\n")
    _plots(rows, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
