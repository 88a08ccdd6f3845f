"""Stress tests of the EISPH solver (docs/validation.md §5): time-step limits, long runs, hard cases.

1. Time-step sweep: per integrator (symplectic-euler, rk2, rk4), Taylor–Green, the dam break (25
   across, the main job) and the fast dam break of examples/scenes/dam-break-fast.toml (density-map
   walls, 4 pressure sweeps, run at C = 0.4) at rising Courant numbers C = dt U_ref / h
   (``solver.cfl`` up to 1, a fixed ``solver.dt`` beyond) until the run blows up; the table gives the
   first C that fails and the margin of the case's default C. Each run takes the same number of
   steps (an instability grows per step, not per second). ``--sweep-cases`` and ``--integrators``
   rerun some cases and keep the others' rows.
2. Long runs: 10^5 steps of Taylor–Green 16 x 16 (total momentum drift; kinetic energy against the
   analytic decay e^{2bt}) and the dam break to T = t sqrt(2 g / a) = 20 (sloshing toward rest: the
   kinetic energy left, fluid particles inside the walls).
3. Hard cases: Taylor–Green at Re = 10^4, strongly disordered starts (0.3–0.5 dx of jitter), a jet
   hitting a wall at high speed, and a falling block whose splash throws isolated particles.

Every case streams its frames into a run file, as ``torchsph run`` does, and must end either cleanly
or with a ``SimulationError`` naming the step and the cause; afterwards the file at the path must be
absent or all-finite (column ``file``): a blown-up state never reaches the disk.
Writes ``benchmarks/results/stress.{json,md}`` (``stress_quick.*`` with ``--quick``) after every case.

    .venv/bin/python benchmarks/stress.py            # full (an hour or more on 2 cores)
    .venv/bin/python benchmarks/stress.py --quick    # short versions (a few minutes)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.cases.taylor_green import TaylorGreenConfig, taylor_green_velocity
from torchsph.integrate.loop import RunStats, SimulationError, simulate
from torchsph.integrate.timestep import time_step_limits
from torchsph.trajectory.atomic import atomic_write_text
from torchsph.io.runfile import Frame, RunFileWriter, read_run_file
from torchsph.neighbours.pairs import find_pairs
from torchsph.scene.files import config_to_dict
from torchsph.scene.scene import Scene

INTEGRATORS = ("symplectic-euler", "rk2", "rk4")
#: Courant numbers C = dt U_ref / h of the sweep (with each case's default C added)
COURANT = (0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 5.0)
COURANT_QUICK = (0.1, 0.3, 1.0, 1.5, 2.0, 5.0)


# ---------------------------------------------------------------------------------------------- running


@dataclasses.dataclass
class Outcome:
    """How one run ended. ``error`` is the SimulationError text, ``None`` for a clean finish."""

    stats: RunStats
    error: str | None
    failed_step: int | None
    file: str  # "absent", "finite (T frames)" or "NON-FINITE" (a bug: must never happen)


def _file_check(path: Path) -> str:
    if not path.exists():
        return "absent"
    run = read_run_file(path)
    finite = all(np.isfinite(getattr(run, name)).all() for name in ("time", "position", "velocity", "pressure",
                                                                     "density"))
    return f"finite ({run.num_frames} frames)" if finite else "NON-FINITE"


def _run(scene: Scene, path: Path, *, t_end: float, frame_interval: float, on_frame: Callable[[Frame], None],
         max_steps: int | None = None, note: dict | None = None) -> Outcome:
    """Run ``scene`` into the run file ``path`` the way ``torchsph.run`` does; ``on_frame`` sees each frame."""
    kinds = scene.state.kind[scene.state.particle_id.argsort()]
    config = {**config_to_dict(scene.config), "stress": note or {}}
    stats = RunStats()
    error, failed_step = None, None
    writer = RunFileWriter(path, particle_type=kinds, config=config)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a fixed dt beyond a limit: that is the point here
            for frame in simulate(scene, t_end=t_end, frame_interval=frame_interval, max_steps=max_steps,
                                  progress=False, stats=stats):
                writer.append(frame)
                on_frame(frame)
        writer.close()
    except SimulationError as exc:
        writer.abort()
        error, failed_step = str(exc), exc.step
    except BaseException:
        writer.abort()
        raise
    return Outcome(stats, error, failed_step, _file_check(path))


def _fluid_mask(scene: Scene) -> torch.Tensor:
    """``[N]`` bool in particle_id order (the row order of frames)."""
    return scene.state.kind[scene.state.particle_id.argsort()] == 0


def _row(section: str, case: str, scene: Scene, setting: str, outcome: Outcome, **detail) -> dict:
    stats = outcome.stats
    return {"section": section, "case": case, "integrator": scene.solver.integrator, "setting": setting,
            "particles": scene.state.num_particles, "outcome": "ok" if outcome.error is None else outcome.error,
            "failed_step": outcome.failed_step, "steps": stats.steps, "wall_time_s": stats.wall_time,
            "file": outcome.file, **detail}


# ---------------------------------------------------------------------------------------------- scenes


def _with_solver(config, **changes):
    return dataclasses.replace(config, solver=dataclasses.replace(config.solver, **changes))


def _jittered(scene: Scene, amplitude: float, seed: int = 0) -> Scene:
    """Fluid particles moved by uniform noise in [-amplitude, amplitude] dx per axis; Taylor–Green's
    velocity and pressure re-evaluated at the moved positions (the flow stays the exact one)."""
    s = scene.state
    gen = torch.Generator().manual_seed(seed)
    noise = (2.0 * torch.rand(s.position.shape, generator=gen, dtype=s.position.dtype) - 1.0)
    fluid = s.is_fluid.unsqueeze(1)
    position = torch.where(fluid, s.position + amplitude * scene.particle_spacing * noise, s.position)
    if scene.domain is not None:
        position = scene.domain.wrap(position)
    changes = {"position": position}
    cfg = scene.config
    if isinstance(cfg, TaylorGreenConfig):
        changes["velocity"] = taylor_green_velocity(position, cfg.velocity)
        x, y = position[:, 0] * (4 * math.pi), position[:, 1] * (4 * math.pi)
        changes["pressure"] = (-0.25 * cfg.rest_density * cfg.velocity**2 * (torch.cos(x) + torch.cos(y))
                               + cfg.background_pressure)
    return dataclasses.replace(scene, state=s.replace(**changes))


def _moving_block(cfg: DamBreakConfig, velocity: tuple[float, float], lift: float) -> Scene:
    """The dam-break column lifted by ``lift`` [m] and launched at ``velocity`` [m/s], pressure 0 (a block
    in flight carries no hydrostatic pressure); the scene's reference speed is raised to the launch speed."""
    scene = build_scene(cfg)
    s = scene.state
    fluid = s.is_fluid.unsqueeze(1)
    launch = torch.tensor(velocity, dtype=s.position.dtype).expand_as(s.velocity)
    state = s.replace(position=torch.where(fluid, s.position + torch.tensor([0.0, lift], dtype=s.position.dtype),
                                           s.position),
                      velocity=torch.where(fluid, launch, s.velocity),
                      pressure=torch.where(s.is_fluid, torch.zeros_like(s.pressure), s.pressure))
    speed = math.hypot(*velocity)
    return dataclasses.replace(scene, state=state, reference_speed=max(scene.reference_speed, speed))


# ---------------------------------------------------------------------------------------------- measures


def _kinetic_energy(frame: Frame, mass: torch.Tensor, fluid: torch.Tensor) -> float:
    """0.5 sum m |u|^2 over fluid particles [J] (per unit depth in 2D: [J/m])."""
    return 0.5 * float((mass[fluid] * (frame.velocity[fluid] ** 2).sum(dim=1)).sum())


def _inside_walls(frame: Frame, fluid: torch.Tensor, length: float) -> int:
    """Fluid particles inside a tank wall (x < 0, x > L or y < 0)."""
    x = frame.position[fluid]
    return int(((x[:, 0] < 0) | (x[:, 0] > length) | (x[:, 1] < 0)).sum())


def _isolated(frame: Frame, fluid: torch.Tensor, support: float) -> int:
    """Fluid particles with no other fluid particle within the kernel support."""
    x = frame.position[fluid]
    pairs = find_pairs(x, cutoff=support)
    return int((pairs.neighbour_counts() == 0).sum())


# ---------------------------------------------------------------------------------------------- 1. sweep


def _sweep_cases(quick: bool) -> dict[str, tuple[object, float]]:
    """The swept scenes and the Courant number each runs at by default: the built-in Taylor–Green and
    dam break (25 across: the main job, at its default C), and the dam break of
    examples/scenes/dam-break-fast.toml (density-map walls, 4 pressure sweeps, alpha = 0.1, float32,
    C = 0.4: the peers' ``eisph-map-c04``)."""
    dam = DamBreakConfig(resolution=8 if quick else 25)
    fast = _with_solver(dataclasses.replace(DamBreakConfig(resolution=8 if quick else 10), walls="density-map"),
                        pressure_sweeps=4, artificial_viscosity=0.1, dtype="float32")
    tgv = TaylorGreenConfig(resolution=16)
    return {"taylor-green": (tgv, tgv.solver.cfl), "dam-break": (dam, dam.solver.cfl), "dam-break-fast": (fast, 0.4)}


SWEEP_CASES = tuple(_sweep_cases(quick=False))


def sweep(quick: bool, directory: Path, report: Callable[[dict], None],
          cases: tuple[str, ...] = SWEEP_CASES, integrators: tuple[str, ...] = INTEGRATORS) -> None:
    """Raise C per integrator and case until the run fails; later C are not tried."""
    steps = 150 if quick else 1000
    for name, (base, default_courant) in _sweep_cases(quick).items():
        if name not in cases:
            continue
        courants = sorted(set(COURANT_QUICK if quick else COURANT) | {default_courant})
        for integrator in integrators:
            for courant in courants:
                probe = build_scene(_with_solver(base, integrator=integrator))
                h = probe.kernel.smoothing_length
                if courant <= 1.0:  # the adaptive step at this Courant number (other limits still apply)
                    cfg, setting = _with_solver(base, integrator=integrator, cfl=courant), f"cfl = {courant:g}"
                else:  # beyond the allowed cfl range: a fixed dt at that Courant number
                    dt = courant * h / probe.reference_speed
                    cfg, setting = _with_solver(base, integrator=integrator, dt=dt), f"dt = {dt:.3g} s"
                scene = build_scene(cfg)
                limits = time_step_limits(smoothing_length=h, max_speed=0.0, reference_speed=scene.reference_speed,
                                          viscosity=scene.physics.viscosity,
                                          max_body_acceleration=scene.max_body_acceleration, cfl=min(courant, 1.0))
                nominal = limits.dt if courant <= 1.0 else courant * h / scene.reference_speed
                # t_end and frames far apart enough that landing on frame times barely changes dt;
                # the adaptive dt only shrinks from here, so max_steps ends every run at the same count.
                t_end = steps * nominal
                outcome = _run(scene, directory / f"sweep_{name}_{integrator}_{courant:g}.h5", t_end=t_end,
                               frame_interval=t_end / 4, max_steps=steps, on_frame=lambda frame: None,
                               note={"courant": courant})
                # The frame landing can shrink dt: report the Courant number actually used.
                used = outcome.stats.max_dt * scene.reference_speed / h if outcome.stats.steps else courant
                beyond = [n for n in ("viscous", "body_force") if outcome.stats.max_dt > getattr(limits, n)]
                report(_row("sweep", name, scene, setting, outcome, courant=courant, courant_used=used,
                            beyond_other_limits=", ".join(beyond) or "-"))
                if outcome.error is not None:
                    break


def sweep_summary(rows: list[dict]) -> list[dict]:
    """Per case and integrator: the largest C that ran clean, the first that failed, the default's margin."""
    out = []
    for name, (_, default) in _sweep_cases(quick=False).items():
        for integrator in INTEGRATORS:
            mine = [r for r in rows if r["section"] == "sweep" and r["case"] == name and r["integrator"] == integrator]
            if not mine:
                continue
            ok = [r["courant_used"] for r in mine if r["outcome"] == "ok"]
            failed = [r for r in mine if r["outcome"] != "ok"]
            first = failed[0]["courant_used"] if failed else None
            out.append({"case": name, "integrator": integrator, "default_C": default,
                        "largest_clean_C": max(ok, default=None),
                        "first_failing_C": first, "margin": None if first is None else first / default,
                        "failure": failed[0]["outcome"] if failed else f"none up to C = {mine[-1]['courant']:g}"})
    return out


# ---------------------------------------------------------------------------------------------- 2. long runs


def long_taylor_green(quick: bool, directory: Path, report: Callable[[dict], None], steps: int | None = None) -> None:
    """Taylor–Green 16 x 16 for 10^5 steps (1 000 with --quick): momentum drift, energy against e^{2bt}."""
    cfg = TaylorGreenConfig(resolution=16)
    scene = build_scene(cfg)
    steps = steps if steps is not None else 1_000 if quick else 100_000
    h = scene.kernel.smoothing_length
    t_end = 1.01 * steps * cfg.solver.cfl * h / scene.reference_speed  # max_steps stops it first
    fluid = _fluid_mask(scene)
    mass = scene.state.mass[scene.state.particle_id.argsort()]
    total_mass = float(mass[fluid].sum())
    record = {"E0": None, "drift": 0.0, "growth": 0.0, "last_E": None, "table": []}
    marks = [0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500]

    def on_frame(frame: Frame) -> None:
        energy = _kinetic_energy(frame, mass, fluid)
        momentum = (mass[fluid].unsqueeze(1) * frame.velocity[fluid]).sum(dim=0)
        record["drift"] = max(record["drift"], float(momentum.norm()) / (total_mass * cfg.velocity))
        if record["E0"] is None:
            record["E0"] = energy
        elif record["last_E"] > 1e-12 * record["E0"]:  # below that, relative changes are round-off noise
            record["growth"] = max(record["growth"], energy / record["last_E"] - 1.0)
        record["last_E"] = energy
        record["last_t"] = frame.time
        if marks and frame.time >= marks[0] - 1e-9:
            while marks and frame.time >= marks[0] - 1e-9:
                marks.pop(0)
            record["table"].append(_energy_row(frame.time, energy))

    def _energy_row(t: float, energy: float) -> dict:
        ratio = energy / record["E0"]
        exact = math.exp(2.0 * cfg.decay_rate * t)
        return {"t": t, "E_over_E0": ratio, "analytic": exact,
                "relative_error": abs(ratio - exact) / exact if exact > 1e-300 else math.inf}

    outcome = _run(scene, directory / "long_tgv.h5", t_end=t_end, frame_interval=0.5, max_steps=steps,
                   on_frame=on_frame)
    if record["E0"] is not None and (not record["table"] or record["table"][-1]["t"] != record["last_t"]):
        record["table"].append(_energy_row(record["last_t"], record["last_E"]))  # the last frame too
    report(_row("long", "taylor-green 16x16", scene, f"{steps} steps, Re = {cfg.reynolds:g}", outcome,
                momentum_drift_over_MU=record["drift"], max_energy_growth_between_frames=record["growth"],
                final_E_over_E0=(record["last_E"] or 0.0) / (record["E0"] or 1.0), energy_table=record["table"]))


def long_dam_break(quick: bool, directory: Path, report: Callable[[dict], None]) -> None:
    """The dam break to T = 20 (10 with --quick): kinetic energy left, fluid inside the walls."""
    cfg = DamBreakConfig(resolution=10 if quick else 20)
    scene = build_scene(cfg)
    t_nd = 10.0 if quick else 20.0
    fluid = _fluid_mask(scene)
    mass = scene.state.mass[scene.state.particle_id.argsort()]
    weight_height = float(mass[fluid].sum()) * cfg.gravity * cfg.height  # M g H: the energy scale [J/m]
    record = {"ke_max": 0.0, "ke_end": 0.0, "inside_max": 0, "speed_end": 0.0}

    def on_frame(frame: Frame) -> None:
        ke = _kinetic_energy(frame, mass, fluid)
        record["ke_max"] = max(record["ke_max"], ke)
        record["ke_end"] = ke
        record["inside_max"] = max(record["inside_max"], _inside_walls(frame, fluid, cfg.length))
        record["speed_end"] = float(frame.velocity[fluid].norm(dim=1).max())

    outcome = _run(scene, directory / "long_dam_break.h5", t_end=t_nd * cfg.time_scale,
                   frame_interval=0.1 * cfg.time_scale, on_frame=on_frame)
    report(_row("long", f"dam-break {cfg.resolution}", scene, f"T = {t_nd:g}", outcome,
                KE_end_over_MgH=record["ke_end"] / weight_height, KE_max_over_MgH=record["ke_max"] / weight_height,
                KE_end_over_KE_max=record["ke_end"] / max(record["ke_max"], 1e-300),
                max_speed_end_over_sqrt_gH=record["speed_end"] / math.sqrt(cfg.gravity * cfg.height),
                fluid_inside_walls_max=record["inside_max"]))


# ---------------------------------------------------------------------------------------------- 3. hard cases


def _generic_record(scene: Scene):
    """``(on_frame, detail)``: the largest speed / U_ref, isolated particles and fluid inside walls."""
    fluid = _fluid_mask(scene)
    support = scene.kernel.support_radius
    cfg = scene.config
    length = cfg.length if isinstance(cfg, DamBreakConfig) else None
    mass = scene.state.mass[scene.state.particle_id.argsort()]
    detail = {"max_speed_over_U_ref": 0.0, "isolated_max": 0, "fluid_inside_walls_max": 0}
    energy0: list[float] = []

    def on_frame(frame: Frame) -> None:
        if isinstance(cfg, TaylorGreenConfig):  # E/E0 against e^{2bt} at the latest frame
            energy = _kinetic_energy(frame, mass, fluid)
            if not energy0:
                energy0.append(energy)
            detail["E_over_analytic_end"] = energy / energy0[0] / math.exp(2.0 * cfg.decay_rate * frame.time)
        speed = float(frame.velocity[fluid].norm(dim=1).max())
        detail["max_speed_over_U_ref"] = max(detail["max_speed_over_U_ref"], speed / scene.reference_speed)
        if scene.domain is None:  # free surfaces: particles can fly off alone
            detail["isolated_max"] = max(detail["isolated_max"], _isolated(frame, fluid, support))
        if length is not None:
            detail["fluid_inside_walls_max"] = max(detail["fluid_inside_walls_max"],
                                                   _inside_walls(frame, fluid, length))
    return on_frame, detail


def hard_cases(quick: bool, directory: Path, report: Callable[[dict], None]) -> None:
    res_tgv = 16 if quick else 32
    res_db = 8 if quick else 16
    cases: list[tuple[str, str, Scene, float]] = []
    # Re = 10^4: viscosity 1e-4, barely any physical dissipation left to damp particle noise
    tgv_hi = build_scene(TaylorGreenConfig(resolution=res_tgv, reynolds=1e4, t_end=1.0))
    cases.append(("taylor-green Re = 1e4", f"{res_tgv}x{res_tgv}", tgv_hi, 0.5 if quick else 2.0))
    for amplitude in (0.3, 0.5):
        tgv = build_scene(TaylorGreenConfig(resolution=res_tgv, t_end=1.0))
        cases.append((f"taylor-green jitter {amplitude:g} dx", f"{res_tgv}x{res_tgv}", _jittered(tgv, amplitude),
                      0.3 if quick else 1.0))
    dam = DamBreakConfig(resolution=res_db)
    cases.append(("dam-break jitter 0.4 dx", f"res {res_db}", _jittered(build_scene(dam), 0.4),
                  (3.0 if quick else 8.0) * dam.time_scale))
    # A block sliding at 3 m/s (about 4 sqrt(2 g a)) into the right wall: it runs up a tall wall, falls back.
    jet_cfg = DamBreakConfig(resolution=res_db, column_height=0.5 * dam.column_width, tank_height=12 * dam.column_width)
    cases.append(("jet into a wall, 3 m/s", f"res {res_db}", _moving_block(jet_cfg, (3.0, 0.0), 0.0),
                  0.1 if quick else 0.3))
    # A block thrown down at 3 m/s from one column width up: the impact sheets throw single particles off.
    splash_cfg = DamBreakConfig(resolution=res_db, column_height=dam.column_width, tank_height=8 * dam.column_width)
    cases.append(("splash: block thrown down at 3 m/s", f"res {res_db}",
                  _moving_block(splash_cfg, (0.0, -3.0), dam.column_width), 0.08 if quick else 0.25))
    for k, (name, setting, scene, t_end) in enumerate(cases):
        on_frame, detail = _generic_record(scene)
        outcome = _run(scene, directory / f"hard_{k}.h5", t_end=t_end, frame_interval=t_end / 20, on_frame=on_frame)
        report(_row("hard", name, scene, f"{setting}, t_end = {t_end:.3g} s", outcome, **detail))


# ---------------------------------------------------------------------------------------------- output


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.3g}"
    return "-" if value is None else str(value)


def _tables(rows: list[dict]) -> str:
    parts = []
    summary = sweep_summary(rows)
    if summary:
        lines = ["## Time-step sweep: C = dt U_ref / h at which each integrator first fails", "",
                 "| case | integrator | default C | largest clean C | first failing C | margin | failure |",
                 "|---|---|---|---|---|---|---|"]
        for s in summary:
            lines.append(f"| {s['case']} | {s['integrator']} | {s['default_C']:g} | {_fmt(s['largest_clean_C'])} | "
                         f"{_fmt(s['first_failing_C'])} | {_fmt(s['margin'])} | {s['failure']} |")
        parts.append("\n".join(lines))
    columns = {"sweep": ("courant_used", "beyond_other_limits"),
               "long": ("momentum_drift_over_MU", "max_energy_growth_between_frames", "final_E_over_E0",
                        "KE_end_over_MgH", "KE_end_over_KE_max", "max_speed_end_over_sqrt_gH",
                        "fluid_inside_walls_max"),
               "hard": ("max_speed_over_U_ref", "E_over_analytic_end", "isolated_max", "fluid_inside_walls_max")}
    titles = {"sweep": "Sweep runs", "long": "Long runs", "hard": "Hard cases"}
    for section, keys in columns.items():
        mine = [r for r in rows if r["section"] == section]
        if not mine:
            continue
        lines = [f"## {titles[section]}", "", "| case | integrator | setting | N | outcome | steps | wall s | file | "
                 "details |", "|---|---|---|---|---|---|---|---|---|"]
        for r in mine:
            details = ", ".join(f"{k} = {_fmt(r[k])}" for k in keys if k in r)
            outcome = r["outcome"].replace("|", "\\|")
            lines.append(f"| {r['case']} | {r['integrator']} | {r['setting']} | {r['particles']} | {outcome} | "
                         f"{r['steps']} | {r['wall_time_s']:.1f} | {r['file']} | {details} |")
        parts.append("\n".join(lines))
        for r in mine:
            if r.get("energy_table"):
                table = ["", f"Kinetic energy of {r['case']} against e^(2bt):", "", "| t [s] | E/E0 | e^(2bt) | "
                         "relative error |", "|---|---|---|---|"]
                table += [f"| {e['t']:.3g} | {e['E_over_E0']:.4g} | {e['analytic']:.4g} | {e['relative_error']:.3g} |"
                          for e in r["energy_table"]]
                parts.append("\n".join(table))
    return "\n\n".join(parts)



def _machine_line(machine: dict) -> str:
    """The machine a results table was measured on, as its first line."""
    return (f"Machine: {machine['cpu']}, {machine['threads']} thread(s), torch {machine['torch']}, "
            f"{machine['date']}.")

def _save(rows: list[dict], args: argparse.Namespace, started: float) -> None:
    machine = {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
               "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
               "load_average": os.getloadavg()[0], "total_wall_s": time.perf_counter() - started}
    name = "stress_quick" if args.quick else "stress"
    previous = args.out / f"{name}.json"
    if previous.exists():  # keep the rows of the sections this run did not repeat
        kept = [r for r in json.loads(previous.read_text())["rows"] if r["section"] not in args.sections
                or (r["section"] == "sweep" and (r["case"] not in args.sweep_cases
                                                 or r["integrator"] not in args.integrators))]
        rows = kept + rows
    payload = {"machine": machine, "summary": sweep_summary(rows), "rows": rows}
    for suffix, text in ((".json", json.dumps(payload, indent=1, default=float)), (".md", _machine_line(machine) + "\n\n" + _tables(rows) + "\n")):
        atomic_write_text(args.out / f"{name}{suffix}", text)  # an interrupted run never leaves half a table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="short versions (a few minutes)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--sections", nargs="*", default=["sweep", "long", "hard"],
                        choices=["sweep", "long", "hard"])
    parser.add_argument("--sweep-cases", nargs="*", default=list(SWEEP_CASES), choices=SWEEP_CASES,
                        help="the time-step sweep's cases (default all); the others' rows are kept")
    parser.add_argument("--integrators", nargs="*", default=list(INTEGRATORS), choices=INTEGRATORS,
                        help="the time-step sweep's integrators (default all); the others' rows are kept")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    if os.getloadavg()[0] > 0.5:
        print(f"warning: load average {os.getloadavg()[0]:.2f}: timings are unreliable", file=sys.stderr)
    rows: list[dict] = []
    started = time.perf_counter()

    def report(row: dict) -> None:
        rows.append(row)
        print(f"[{time.perf_counter() - started:6.0f} s] {row['section']} {row['case']} {row['integrator']} "
              f"{row['setting']}: {row['outcome']} ({row['steps']} steps, {row['wall_time_s']:.1f} s, "
              f"file {row['file']})", flush=True)
        if row["file"] == "NON-FINITE":
            print("ERROR: a non-finite value reached the disk", file=sys.stderr)
        _save(rows, args, started)  # after every case: an interrupted run keeps what it finished

    sections = {"sweep": lambda q, d, r: sweep(q, d, r, tuple(args.sweep_cases), tuple(args.integrators)),
                "long": lambda q, d, r: (long_taylor_green(q, d, r), long_dam_break(q, d, r)), "hard": hard_cases}
    with tempfile.TemporaryDirectory(prefix="torchsph-stress-") as directory:
        for name in args.sections:
            sections[name](args.quick, Path(directory), report)
    print(_tables(rows))
    return 1 if any(r["file"] == "NON-FINITE" for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
