"""The main job end to end: ``torchsph run dam-break`` as a user runs it, timed as a whole.

Each variant is a separate ``python -m torchsph run ... --json --quiet`` process in a fresh directory
(import, scene build, the run, the HDF5 file and the pictures), run alternately (A B A B ...). The
table gives the medians of the solver's loop time (the run's ``wall_time_s``) and of the whole
process, the steps and the front error the run reports (RMS of Z - Z_MM over T <= 2.5, Martin &
Moyce 1952). Variants:

* ``default``: the built-in scene, nothing changed (what ``torchsph run dam-break`` does);
* ``calibrated-c01``: the solver settings the scene had before its time step was revisited (C = 0.1,
  one pressure sweep, alpha = 0.1, no wall contact), as a scene file: the reference the speed-up is
  quoted against.

    .venv/bin/python benchmarks/main_job.py                 # writes benchmarks/results/main_job.{md,json}
    .venv/bin/python benchmarks/main_job.py --repeats 5 --threads 2
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from neighbours import busy_cores, cpu_model  # noqa: E402
from torchsph.trajectory.atomic import atomic_write_text  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"

#: variant -> scene-file text (``None``: the built-in scene by name)
VARIANTS: dict[str, str | None] = {
    "default": None,
    "calibrated-c01": ('scene = "dam-break"\n\n[solver]\ncfl = 0.1\npressure_sweeps = 1\n'
                       'artificial_viscosity = 0.1\nwall_contact = 0.0\n'),
}


def run_variant(name: str, threads: int) -> dict:
    """One process of variant ``name`` in a fresh directory: its JSON summary and process wall time."""
    with tempfile.TemporaryDirectory(prefix=f"main_job_{name}_") as tmp:
        scene = "dam-break"
        text = VARIANTS[name]
        if text is not None:
            path = Path(tmp) / f"{name}.toml"
            path.write_text(text)
            scene = str(path)
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONPATH=str(ROOT))
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "torchsph", "run", scene, "--json", "--quiet"], cwd=tmp,
                              env=env, capture_output=True, text=True)
        process_s = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"main_job: variant {name} failed (exit {proc.returncode}): {proc.stderr.strip()[-400:]}")
    summary = json.loads(proc.stdout[proc.stdout.index("{"):])
    return {"variant": name, "process_s": process_s, "solver_s": summary["wall_time_s"],
            "steps": summary["steps"], "rms": summary["metrics"].get("front_rms_error_T_le_2.5"),
            "particles": summary["num_particles"], "fluid": summary["num_fluid"], "spilled": summary["spilled"],
            "busy_before": None}


def table(rows: list[dict], variants: list[str]) -> list[dict]:
    out = []
    for name in variants:
        mine = [r for r in rows if r["variant"] == name]
        solver = statistics.median(r["solver_s"] for r in mine)
        out.append({"variant": name, "repeats": len(mine), "particles": mine[0]["particles"],
                    "fluid": mine[0]["fluid"], "steps": mine[0]["steps"],
                    "solver_s": solver, "process_s": statistics.median(r["process_s"] for r in mine),
                    "ms_per_step": 1e3 * solver / max(mine[0]["steps"], 1),
                    "us_per_particle_step": 1e6 * solver / max(mine[0]["steps"] * mine[0]["particles"], 1),
                    "rms": mine[0]["rms"], "spilled": mine[0]["spilled"],
                    "steps_agree": len({r["steps"] for r in mine}) == 1})
    return out


def markdown(summary: list[dict], meta: dict) -> str:
    lines = ["# The main job end to end: `torchsph run dam-break`", "",
             f"Machine: {meta['machine']}, {meta['threads']} thread(s), torch {meta['torch']}; {meta['date']}. "
             f"Command: `{meta['command']}`. Each variant a fresh process, alternated, medians of "
             f"{meta['repeats']} repeats; cores busy with other work before each run: {meta['busy_min']:.2f}–{meta['busy_max']:.2f} (of {meta['cores']}).",
             "", "Solver s: the run loop (`wall_time_s` of `--json`); process s: the whole command (import, build, "
             "run, HDF5 file, pictures). Error: RMS of Z − Z_MM over T ≤ 2.5 (Martin & Moyce 1952).", "",
             "| variant | particles (fluid) | steps | solver s | process s | ms per step | µs per particle-step "
             "| front RMS, T ≤ 2.5 | spilled |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in summary:
        rms = f"{r['rms']:.4f}" if r["rms"] is not None else "—"
        lines.append(f"| {r['variant']} | {r['particles']} ({r['fluid']}) | {r['steps']} | {r['solver_s']:.2f} | "
                     f"{r['process_s']:.2f} | {r['ms_per_step']:.2f} | {r['us_per_particle_step']:.2f} | {rms} | "
                     f"{r['spilled']} |")
    base = {r["variant"]: r for r in summary}
    if "default" in base and "calibrated-c01" in base:
        lines += ["", f"The default's solver time is {base['calibrated-c01']['solver_s'] / base['default']['solver_s']:.2f}x "
                      "shorter than the C = 0.1 reference's in the same run."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="processes per variant (default 3)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads per process (default 2)")
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    parser.add_argument("--out", type=Path, default=RESULTS / "main_job", help="output stem (.md and .json)")
    args = parser.parse_args()
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    for v in variants:
        if v not in VARIANTS:
            parser.error(f"--variants: unknown variant {v!r}; choose from {', '.join(VARIANTS)}")
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    rows, busy = [], []
    for k in range(args.repeats):
        for name in variants:
            busy.append(busy_cores())
            row = run_variant(name, args.threads)
            row["busy_before"] = busy[-1]
            rows.append(row)
            print(f"repeat {k + 1}/{args.repeats} {name}: solver {row['solver_s']:.2f} s, process "
                  f"{row['process_s']:.2f} s, {row['steps']} steps, RMS {row['rms']}", flush=True)
    import torch

    meta = {"machine": f"{cpu_model()}, {os.cpu_count()} cores, {platform.machine()}", "threads": args.threads, "cores": os.cpu_count(),
            "torch": torch.__version__, "date": _dt.datetime.now().isoformat(timespec="seconds"),
            "command": "python benchmarks/main_job.py " + " ".join(sys.argv[1:]), "repeats": args.repeats,
            "busy_min": min(busy), "busy_max": max(busy)}
    summary = table(rows, variants)
    text = markdown(summary, meta)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out.with_suffix(".md"), text)
    atomic_write_text(args.out.with_suffix(".json"), json.dumps({"meta": meta, "summary": summary, "runs": rows},
                                                               indent=2) + "\n")
    print(text)


if __name__ == "__main__":
    main()
