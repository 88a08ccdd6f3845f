"""Run time against error: resolution x integrator x kernel x time-step factor x pressure sweeps.

For the dam break (front against Martin & Moyce), Taylor–Green (kinetic-energy decay), transient
Poiseuille (profile against the series) and the hydrostatic tank (pressure against rho g (H - y)),
every combination of the sweep below is run once; a run that blows up is recorded with its cause.
Writes ``benchmarks/results/runtime_vs_error.{json,md}`` and one log–log Pareto plot per case
(``runtime_vs_error_<case>.png``: error against wall time, the non-dominated runs joined, the scene's
default settings starred; runs with more than one Jacobi sweep of the pressure equation per step,
``EISPHConfig.pressure_sweeps``, are drawn filled black-edged).

    .venv/bin/python benchmarks/runtime_vs_error.py             # full sweep (144 runs, about half an hour)
    .venv/bin/python benchmarks/runtime_vs_error.py --quick     # two resolutions, a few minutes
    .venv/bin/python benchmarks/runtime_vs_error.py --cases taylor-green dam-break
    .venv/bin/python benchmarks/runtime_vs_error.py --cases dam-break --sweeps 1 8 --force

The sweep resumes: runs already in the JSON are not repeated (``--force`` repeats them).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from neighbours import cpu_model  # the script's own folder is on sys.path

from torchsph.cases import default_config
from torchsph.cases.dam_break import validate as dam_break
from torchsph.cases.hydrostatic import validate as hydrostatic
from torchsph.cases.poiseuille import validate as poiseuille
from torchsph.cases.taylor_green import validate as taylor_green
from torchsph.integrate.loop import SimulationError
from torchsph.trajectory.atomic import atomic_write_text

INTEGRATORS = ("symplectic-euler", "rk2", "rk4")
KERNELS = ("wendland_c2", "cubic_spline")
CFL_FACTORS = (1.0, 2.0, 4.0)  # times the scene's default Courant number
PRESSURE_SWEEPS = (1,)  # Jacobi sweeps per step; --sweeps adds more


@dataclass(frozen=True)
class Case:
    """One validation case of the sweep: how to run it and which of its errors is plotted."""

    scene: str
    run: Callable[..., dict]
    resolutions: tuple[int, ...]
    quick_resolutions: tuple[int, ...]
    error_key: str
    error_label: str
    arguments: tuple[tuple[str, float], ...] = ()


CASES = {
    "dam-break": Case("dam-break", dam_break, (12, 25), (8, 12), "error", "RMS(Z - Z_MM), T <= 2.5",
                      (("t_end_nd", 2.6),)),
    "taylor-green": Case("taylor-green", taylor_green, (16, 32), (12, 16), "error",
                         "max |E/E0 - e^(2bt)| / e^(2bt), t <= 1"),
    "poiseuille": Case("poiseuille", poiseuille, (10, 20), (8, 12), "transient_error",
                       "max |u - u_series| / u_max, t <= 0.45 s", (("t_end", 0.5),)),
    "hydrostatic": Case("hydrostatic", hydrostatic, (10, 20), (8, 12), "error",
                        "max L2(p)/(rho g H), t >= 5 sqrt(H/g)"),
}


def _key(row: dict) -> tuple:
    return (row["case"], row["resolution"], row["integrator"], row["kernel"], row["cfl"],
            row.get("pressure_sweeps", 1))


def _default_solver(scene: str):
    return default_config(scene).solver


def run_one(case: Case, resolution: int, integrator: str, kernel: str, cfl: float, sweeps: int = 1) -> dict:
    """One run of the sweep as a row; a blow-up gives a row with ``failed`` set to its cause."""
    settings = dict(integrator=integrator, kernel=kernel, cfl=cfl, pressure_sweeps=sweeps)
    load = os.getloadavg()[0]
    started = time.perf_counter()
    try:
        row = case.run(resolution, **dict(case.arguments), **settings)
        failed = None
    except SimulationError as exc:
        row, failed = {}, str(exc)
    default = _default_solver(case.scene)
    return {
        "case": case.scene, "resolution": resolution, "integrator": integrator, "kernel": kernel, "cfl": cfl,
        "pressure_sweeps": sweeps,
        "default_settings": (integrator, kernel, cfl, sweeps) == (default.integrator, default.kernel, default.cfl,
                                                                  default.pressure_sweeps),
        "error": row.get(case.error_key, math.nan), "wall_time_s": row.get("wall_time_s",
                                                                           time.perf_counter() - started),
        "steps": row.get("steps", 0), "particles": row.get("particles", 0),
        "particle_steps_per_s": row.get("particle_steps_per_s", 0.0), "load_average": load, "failed": failed,
    }


def pareto_front(rows: list[dict]) -> list[dict]:
    """The runs no other run beats in both wall time and error, in order of wall time."""
    ok = sorted((r for r in rows if not r["failed"] and math.isfinite(r["error"])),
                key=lambda r: (r["wall_time_s"], r["error"]))
    front, best = [], math.inf
    for r in ok:
        if r["error"] < best:
            front.append(r)
            best = r["error"]
    return front


def _label(r: dict) -> str:
    return (f"{r['resolution']}, {r['integrator']}, {r['kernel']}, C={r['cfl']:g}"
            + (f", {r['pressure_sweeps']} sweeps" if r.get("pressure_sweeps", 1) > 1 else ""))


def _summary(rows: list[dict]) -> str:
    lines = []
    for name in CASES:
        case_rows = [r for r in rows if r["case"] == name]
        if not case_rows:
            continue
        front = pareto_front(case_rows)
        on_front = {_key(r) for r in front}
        failed = [r for r in case_rows if r["failed"]]
        lines.append(f"**{name}** ({CASES[name].error_label}): {len(case_rows)} runs, {len(failed)} blew up, "
                     f"{len(front)} on the front.")
        for r in front:
            lines.append(f"- front: {_label(r)}: error {r['error']:.4g}, {r['wall_time_s']:.2f} s"
                         + (" (default settings)" if r["default_settings"] else ""))
        for r in sorted((r for r in case_rows if r["default_settings"]), key=lambda r: r["resolution"]):
            if _key(r) in on_front:
                continue
            if r["failed"]:
                lines.append(f"- default settings at {r['resolution']}: blew up ({r['failed']})")
                continue
            better = [f for f in front if f["wall_time_s"] <= r["wall_time_s"] and f["error"] <= r["error"]]
            beaten = min(better, key=lambda f: f["error"]) if better else None
            lines.append(f"- default settings at {r['resolution']}: error {r['error']:.4g} in "
                         f"{r['wall_time_s']:.2f} s, dominated by {_label(beaten) if beaten else '?'}")
        lines.append("")
    return "\n".join(lines)


def _table(rows: list[dict]) -> str:
    lines = ["| case | resolution | integrator | kernel | C | sweeps | error | wall s | steps | particle-steps/s | note |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (list(CASES).index(r["case"]), r["resolution"], r["wall_time_s"])):
        note = "blew up" if r["failed"] else ("default" if r["default_settings"] else "")
        error = "—" if r["failed"] else f"{r['error']:.4g}"
        lines.append(f"| {r['case']} | {r['resolution']} | {r['integrator']} | {r['kernel']} | {r['cfl']:g} | "
                     f"{r.get('pressure_sweeps', 1)} | {error} | {r['wall_time_s']:.2f} | {r['steps']} | {r['particle_steps_per_s']:.3g} | "
                     f"{note} |")
    return "\n".join(lines)


def _plot(rows: list[dict], out: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter
    except ImportError:
        return
    markers = {"wendland_c2": "o", "cubic_spline": "s", "wendland_c4": "^", "quintic_spline": "D"}
    for name, case in CASES.items():
        case_rows = [r for r in rows if r["case"] == name and not r["failed"] and math.isfinite(r["error"])]
        if not case_rows:
            continue
        fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
        for i, integrator in enumerate(INTEGRATORS):
            for kernel, marker in markers.items():
                for swept in (False, True):
                    sel = [r for r in case_rows if r["integrator"] == integrator and r["kernel"] == kernel
                           and (r.get("pressure_sweeps", 1) > 1) == swept]
                    if sel:
                        ax.scatter([r["wall_time_s"] for r in sel], [r["error"] for r in sel], marker=marker,
                                   color=f"C{i}", alpha=0.7, edgecolor="k" if swept else "none",
                                   label=f"{integrator}, {kernel}" + (", > 1 sweep" if swept else ""))
        front = pareto_front(case_rows)
        ax.plot([r["wall_time_s"] for r in front], [r["error"] for r in front], "k-", lw=1, label="Pareto front")
        defaults = [r for r in case_rows if r["default_settings"]]
        ax.scatter([r["wall_time_s"] for r in defaults], [r["error"] for r in defaults], marker="*", s=180,
                   facecolor="none", edgecolor="k", label="default settings")
        for r in defaults:
            ax.annotate(str(r["resolution"]), (r["wall_time_s"], r["error"]), textcoords="offset points",
                        xytext=(6, 4), fontsize=8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        for axis in (ax.xaxis, ax.yaxis):  # plain numbers at 1, 2, 5 per decade: no crowded 10^x labels
            axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
            axis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
            axis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("wall time [s]")
        ax.set_ylabel(case.error_label)
        ax.set_title(f"{name}: error against run time (numbers: resolution)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
        fig.tight_layout()
        fig.savefig(out / f"runtime_vs_error_{name.replace('-', '_')}.png")
        plt.close(fig)



def _machine_line(machine: dict) -> str:
    """The machine a results table was measured on, as its first line."""
    return (f"Machine: {machine['cpu']}, {machine['threads']} thread(s), torch {machine['torch']}, "
            f"{machine['date']}.")

def _save(rows: list[dict], out: Path, name: str) -> None:
    machine = {"cpu": cpu_model(), "threads": torch.get_num_threads(),
               "torch": torch.__version__, "date": time.strftime("%Y-%m-%d")}
    for suffix, text in ((".json", json.dumps({"machine": machine, "rows": rows}, indent=1)),
                         (".md", _machine_line(machine) + "\n\n" + _summary(rows) + "\n" + _table(rows) + "\n")):
        atomic_write_text(out / f"{name}{suffix}", text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="two small resolutions per case")
    parser.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--force", action="store_true", help="repeat runs already recorded")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--sweeps", nargs="*", type=int, default=list(PRESSURE_SWEEPS),
                        help="pressure sweeps per step to run (default: 1)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    name = "runtime_vs_error_quick" if args.quick else "runtime_vs_error"
    previous = args.out / f"{name}.json"
    rows = json.loads(previous.read_text())["rows"] if previous.exists() else []
    if os.getloadavg()[0] > 0.5:
        print(f"warning: load average {os.getloadavg()[0]:.2f}: timings are unreliable", file=sys.stderr)
    for case_name in args.cases:
        case = CASES[case_name]
        default_cfl = _default_solver(case.scene).cfl
        resolutions = case.quick_resolutions if args.quick else case.resolutions
        for resolution, integrator, kernel, factor, sweeps in itertools.product(resolutions, INTEGRATORS, KERNELS,
                                                                                CFL_FACTORS, args.sweeps):
            cfl = min(default_cfl * factor, 1.0)
            key = (case.scene, resolution, integrator, kernel, cfl, sweeps)
            if any(_key(r) == key for r in rows) and not args.force:
                continue
            row = run_one(case, resolution, integrator, kernel, cfl, sweeps)
            rows = [r for r in rows if _key(r) != key] + [row]
            status = f"blew up: {row['failed']}" if row["failed"] else f"error {row['error']:.4g}"
            print(f"{case.scene} {resolution} {integrator} {kernel} C={cfl:g} sweeps={sweeps}: {status}, "
                  f"{row['wall_time_s']:.2f} s", flush=True)
            _save(rows, args.out, name)  # after every run: an interrupted sweep keeps what it finished
    _save(rows, args.out, name)
    print(_summary(rows))
    _plot(rows, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
