"""Particle walls against density and volume maps (issue 6 §4).

Cases: the hydrostatic tank (pressure error near the bottom and the side walls, force on the
bottom over the fluid's weight, fluid particles inside the walls over the run) and the Martin &
Moyce (1952) dam break (surge front against the experiment), each with ``walls = particles``
(Adami et al. 2012), ``density-map`` (Koschier & Bender 2017) and ``volume-map`` (Bender et al.
2019); then the map build time and interpolation error against the map grid spacing. Writes
``benchmarks/results/boundaries{_quick}.{json,md}``.

    .venv/bin/python benchmarks/boundaries.py --quick    # small versions (a few minutes)
    .venv/bin/python benchmarks/boundaries.py            # 40 particles over H, dam break at 25
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

from torchsph.boundary.maps import boundary_values_by_quadrature, build_map
from torchsph.boundary.sdf import HalfSpace
from torchsph.eisph.map_boundaries import map_boundary_forces
from torchsph.integrate.loop import RunStats, simulate
from torchsph.particles.state import ParticleState
from torchsph.scene import metrics
from torchsph.scene.map_walls import MAP_SPACING_RATIO, open_tank, tank_map_bounds
from torchsph.scene.scenes import DamBreakConfig, HydrostaticConfig, build_scene
from torchsph.scene.validation import dam_break_front
from torchsph.sph.kernels import kernel_from_name

WALLS = ("particles", "density-map", "volume-map")


def _fluid_mask(scene) -> torch.Tensor:
    return scene.state.kind.index_select(0, torch.argsort(scene.state.particle_id)) == 0


def _inside(position: torch.Tensor, length: float) -> tuple[int, float]:
    """Fluid particles beyond a tank wall (x < 0, x > length, y < 0) and the smallest wall distance [m]."""
    distance = torch.minimum(torch.minimum(position[:, 0], length - position[:, 0]), position[:, 1])
    return int((distance < 0).sum()), float(distance.min())


def _counter(scene) -> dict:
    stage = scene.step.map_boundaries
    if stage is None:
        return {"projections": 0, "projection_steps": 0}
    return {"projections": stage.counter.particles, "projection_steps": stage.counter.firing_calls}


def hydrostatic_case(resolution: int, walls: str, t_end_nd: float) -> dict:
    cfg = HydrostaticConfig(resolution=resolution, walls=walls)
    started = time.perf_counter()
    scene = build_scene(cfg)
    build = time.perf_counter() - started
    dx = scene.particle_spacing
    t_end = t_end_nd * math.sqrt(cfg.depth / cfg.gravity)
    stats = RunStats()
    fluid = _fluid_mask(scene)
    inside, closest = 0, math.inf
    frames = []
    for frame in simulate(scene, t_end=t_end, frame_interval=t_end / 50, progress=False, stats=stats):
        n_in, d_min = _inside(frame.position[fluid], cfg.width)
        inside, closest = max(inside, n_in), min(closest, d_min)
        frames.append(frame)
    last = frames[-1]
    x, p = last.position[fluid], last.pressure[fluid]
    scale = cfg.rest_density * cfg.gravity * cfg.depth
    error = (p - cfg.rest_density * cfg.gravity * (cfg.depth - x[:, 1])) / scale
    bottom = x[:, 1] < 2 * dx
    side = (x[:, 0] < 2 * dx) | (x[:, 0] > cfg.width - 2 * dx)
    kinds = scene.state.kind.index_select(0, torch.argsort(scene.state.particle_id))
    final = ParticleState.create(last.position, mass=scene.state.mass[0].item(), density=cfg.rest_density,
                                 velocity=last.velocity, pressure=last.pressure, kind=kinds)
    weight = float(final.mass[final.is_fluid].sum()) * cfg.gravity
    if walls == "particles":
        force = metrics.wall_force(final, scene.step.kernel, scene.step.config,
                                   wall_mask=(~final.is_fluid) & (final.position[:, 1] < 0))
    else:
        force = map_boundary_forces(scene.step, final)[0]
    return {"case": "hydrostatic", "walls": walls, "resolution": resolution, "T_end": t_end_nd,
            "pressure_l2": float(error.pow(2).mean().sqrt()),
            "bottom_bias": float(error[bottom].mean()), "bottom_l2": float(error[bottom].pow(2).mean().sqrt()),
            "side_l2": float(error[side].pow(2).mean().sqrt()),
            "force_over_weight": -float(force[1]) / weight,
            "max_speed_over_sqrt_gH": float(last.velocity[fluid].norm(dim=1).max() / math.sqrt(cfg.gravity * cfg.depth)),
            "inside_walls_max": inside, "closest_over_dx": closest / dx, **_counter(scene),
            "particles": stats.num_particles, "steps": stats.steps, "build_s": build, "wall_s": stats.wall_time,
            "ms_per_step": 1e3 * stats.wall_time / max(stats.steps, 1)}


def dam_break_case(resolution: int, walls: str, t_end_nd: float) -> dict:
    cfg = DamBreakConfig(resolution=resolution, walls=walls)
    started = time.perf_counter()
    scene = build_scene(cfg)
    build = time.perf_counter() - started
    stats = RunStats()
    fluid = _fluid_mask(scene)
    inside, closest = 0, math.inf
    frames = []
    for frame in simulate(scene, t_end=t_end_nd * cfg.time_scale, frame_interval=0.05 * cfg.time_scale,
                          progress=False, stats=stats):
        n_in, d_min = _inside(frame.position[fluid], cfg.length)
        inside, closest = max(inside, n_in), min(closest, d_min)
        frames.append(frame)
    times, front = dam_break_front(scene, frames)
    reference = metrics.martin_moyce_front(max_time=min(2.5, float(times[-1])))
    return {"case": "dam-break", "walls": walls, "resolution": resolution, "T_end": t_end_nd,
            "front_rms_T_le_2_5": metrics.front_rms_error(times, front, reference), "front_final_Z": float(front[-1]),
            "inside_walls_max": inside, "closest_over_dx": closest / scene.particle_spacing, **_counter(scene),
            "particles": stats.num_particles, "steps": stats.steps, "build_s": build, "wall_s": stats.wall_time,
            "ms_per_step": 1e3 * stats.wall_time / max(stats.steps, 1)}


def _plane_value(kernel, kind: str, s: float) -> float:
    """Exact ``∫ W`` (density) or ``∫ 1`` (volume) over the solid ``y < 0`` of the support at height ``s``
    (1D adaptive quadrature over circles of radius rho: the solid arc is ``2 rho acos(s / rho)``)."""
    from scipy import integrate

    r = kernel.support_radius
    if s >= r:
        return 0.0
    weight = (lambda rho: float(kernel.w(torch.tensor([rho], dtype=torch.float64))[0])) if kind == "density" \
        else (lambda rho: 1.0)
    return integrate.quad(lambda rho: weight(rho) * 2.0 * rho * math.acos(min(1.0, s / rho)) if rho > s else 0.0,
                          max(s, 0.0), r, points=[kernel.smoothing_length] if s < kernel.smoothing_length else None,
                          epsabs=1e-13, epsrel=1e-11, limit=200)[0]


def map_build_case(resolution: int, ratio: float, kind: str) -> dict:
    """Build time of the hydrostatic tank's map (no cache) and its error on the floor.

    ``map_error``: the map (quadrature at the nodes + interpolation) against the exact plane integral,
    at random points over the middle of the floor; ``quadrature_error``: the ray quadrature at the same
    points, so that the interpolation's share is ``map_error`` beyond it.
    """
    dx = 1.0 / resolution
    kernel = kernel_from_name("wendland_c2", 1.3 * dx, 2)
    started = time.perf_counter()
    tank = build_map(open_tank(1.0), kernel, kind=kind, spacing=ratio * dx,
                     bounds=tank_map_bounds(1.0, 1.25, kernel, dx))
    build = time.perf_counter() - started
    g = torch.Generator().manual_seed(0)
    x = torch.rand((200, 2), generator=g, dtype=torch.float64) * torch.tensor([0.4, kernel.support_radius]) \
        + torch.tensor([0.3, 0.0])
    exact = torch.tensor([_plane_value(kernel, kind, float(s)) for s in x[:, 1]], dtype=torch.float64)
    quadrature = boundary_values_by_quadrature(HalfSpace((0.0, 0.0), (0.0, 1.0)), kernel, x, kind=kind)
    sample = tank.sample(x)
    return {"case": "map-build", "kind": kind, "resolution": resolution, "spacing_over_dx": ratio,
            "nodes": tank.num_nodes, "build_s": build,
            "map_error": float((sample.value - exact).abs().max() / tank.full_value),
            "quadrature_error": float((quadrature - exact).abs().max() / tank.full_value)}


def step_time_case(resolution: int, repeats: int) -> list[dict]:
    """Minimum over ``repeats`` interleaved calls of one step of the hydrostatic tank per wall model [ms]
    (the minimum and the interleaving keep a shared machine's load out of the comparison), with the map
    stage's own share: the contact sums and the (prefiltered) anti-penetration projection."""
    from torchsph.neighbours import find_pairs

    cases = {}
    for walls in WALLS:
        scene = build_scene(HydrostaticConfig(resolution=resolution, walls=walls))
        pairs = find_pairs(scene.state.position, cutoff=(1.0 + scene.solver.skin_ratio) * scene.step.support_radius)
        cases[walls] = (scene, pairs)
    best = {w: [math.inf, math.inf, math.inf] for w in WALLS}
    dt = 0.1 * cases["particles"][0].step.kernel.smoothing_length / cases["particles"][0].reference_speed
    with torch.no_grad():
        for _ in range(repeats):
            for walls, (scene, pairs) in cases.items():
                state = scene.state
                started = time.perf_counter()
                result = scene.step(state, pairs, dt)
                best[walls][0] = min(best[walls][0], time.perf_counter() - started)
                stage = scene.step.map_boundaries
                if stage is not None:
                    started = time.perf_counter()
                    contact = stage(state, scene.step.config.rest_density)
                    best[walls][1] = min(best[walls][1], time.perf_counter() - started)
                    started = time.perf_counter()
                    stage.project(result.state, previous=state, contact=contact)
                    best[walls][2] = min(best[walls][2], time.perf_counter() - started)
    rows = []
    for walls, (scene, pairs) in cases.items():
        step, contact, project = best[walls]
        rows.append({"case": "step-time", "walls": walls, "resolution": resolution, "particles": scene.state.num_particles,
                     "pairs": int(pairs.receiver.numel()), "step_ms": 1e3 * step,
                     "contact_ms": 1e3 * contact if math.isfinite(contact) else None,
                     "project_ms": 1e3 * project if math.isfinite(project) else None})
    return rows


def _table(rows: list[dict]) -> str:
    hydro = [r for r in rows if r["case"] == "hydrostatic"]
    dam = [r for r in rows if r["case"] == "dam-break"]
    build = [r for r in rows if r["case"] == "map-build"]
    timing = [r for r in rows if r["case"] == "step-time"]
    out = []
    if hydro:
        out += ["Hydrostatic tank (errors / (rho g H) at the end; bottom, side: within 2 dx of the wall)", "",
                "| walls | res | T_end | L2(p) | bottom bias | bottom L2 | side L2 | F_bottom / weight | max u / sqrt(gH) "
                "| inside walls (max) | closest / dx | projections | steps | ms/step |",
                "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in hydro:
            out.append(f"| {r['walls']} | {r['resolution']} | {r['T_end']:g} | {r['pressure_l2']:.4f} | "
                       f"{r['bottom_bias']:+.4f} | {r['bottom_l2']:.4f} | {r['side_l2']:.4f} | "
                       f"{r['force_over_weight']:.4f} | {r['max_speed_over_sqrt_gH']:.4f} | {r['inside_walls_max']} | "
                       f"{r['closest_over_dx']:.3f} | {r['projections']} | {r['steps']} | {r['ms_per_step']:.1f} |")
        out.append("")
    if dam:
        out += ["Dam break (Martin & Moyce 1952, n^2 = 2)", "",
                "| walls | res | T_end | front RMS (T <= 2.5) | Z at T_end | inside walls (max) | closest / dx "
                "| projections | steps | ms/step |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in dam:
            out.append(f"| {r['walls']} | {r['resolution']} | {r['T_end']:g} | {r['front_rms_T_le_2_5']:.4f} | "
                       f"{r['front_final_Z']:.3f} | {r['inside_walls_max']} | {r['closest_over_dx']:.3f} | "
                       f"{r['projections']} | {r['steps']} | {r['ms_per_step']:.1f} |")
        out.append("")
    if timing:
        out += ["One step of the hydrostatic tank (min over interleaved repeats, symplectic Euler)", "",
                "| walls | res | particles | pairs | step ms | map contact ms | map projection ms |",
                "|---|---|---|---|---|---|---|"]
        for r in timing:
            fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
            out.append(f"| {r['walls']} | {r['resolution']} | {r['particles']} | {r['pairs']} | {r['step_ms']:.2f} | "
                       f"{fmt(r['contact_ms'])} | {fmt(r['project_ms'])} |")
        out.append("")
    if build:
        out += ["Map build (hydrostatic tank, Wendland C2, h = 1.3 dx, ray quadrature, no cache)", "",
                "| kind | res | spacing / dx | band nodes | build s | max map error / full value "
                "| of which ray quadrature |", "|---|---|---|---|---|---|---|"]
        for r in build:
            out.append(f"| {r['kind']} | {r['resolution']} | {r['spacing_over_dx']:g} | {r['nodes']} | "
                       f"{r['build_s']:.2f} | {r['map_error']:.2e} | {r['quadrature_error']:.2e} |")
        out.append("")
    return "\n".join(out)


def _save(rows: list[dict], out: Path, name: str) -> None:
    machine = {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
               "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"), "load_average": os.getloadavg()[0]}
    for suffix, text in ((".json", json.dumps({"machine": machine, "rows": rows}, indent=1)),
                         (".md", _table(rows) + "\n")):
        target = out / f"{name}{suffix}"
        tmp = target.with_suffix(suffix + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, target)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small resolutions and short runs")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--cases", nargs="*", default=["hydrostatic", "dam-break", "step-time", "map-build"])
    args = parser.parse_args(argv)
    torch.set_num_threads(2)
    args.out.mkdir(parents=True, exist_ok=True)
    if os.getloadavg()[0] > 0.5:
        print(f"warning: load average {os.getloadavg()[0]:.2f}: timings are unreliable", file=sys.stderr)
    # Scene maps go to a fresh cache so build times are real builds; the run's own builds are timed.
    os.environ.setdefault("TORCHSPH_MAP_CACHE", tempfile.mkdtemp(prefix="torchsph-maps-"))
    hydro_res, hydro_t = (16, 4.0) if args.quick else (40, 20.0)
    dam_res, dam_t = (10, 3.0) if args.quick else (25, 8.0)
    build_res = (16, 32) if args.quick else (20, 40, 80)
    rows: list[dict] = []
    name = "boundaries_quick" if args.quick else "boundaries"
    for case in args.cases:
        if case == "hydrostatic":
            jobs = [(hydrostatic_case, (hydro_res, w, hydro_t)) for w in WALLS]
        elif case == "dam-break":
            jobs = [(dam_break_case, (dam_res, w, dam_t)) for w in WALLS]
        elif case == "step-time":
            jobs = [(step_time_case, (res, 10 if args.quick else 20)) for res in ((20, 40) if args.quick else (40, 80))]
        elif case == "map-build":
            jobs = [(map_build_case, (res, ratio, kind)) for kind in ("density", "volume") for res in build_res
                    for ratio in (1.0, MAP_SPACING_RATIO, 0.25)]
        else:
            raise SystemExit(f"unknown case {case!r}")
        for fn, job in jobs:
            started = time.perf_counter()
            result = fn(*job)
            rows.extend(result if isinstance(result, list) else [result])
            print(f"{case} {job}: {time.perf_counter() - started:.1f} s", flush=True)
            _save(rows, args.out, name)
    print(_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
