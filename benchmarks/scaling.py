#!/usr/bin/env python
"""Cost against size: µs per particle-step of the EISPH step from 10⁴ to 10⁶ particles, and peak memory.

    .venv/bin/python benchmarks/scaling.py            # 2D 1e4 .. 1e6, 3D 1e4 .. 1e5 (about 15 minutes)
    .venv/bin/python benchmarks/scaling.py --allocator default   # the same without retain_freed_memory
    .venv/bin/python benchmarks/scaling.py --quick    # 2D 1e4 and 3e4, 3D 1e4 (about a minute)

Workloads, each from the scene's own start state with its default kernel and support:

* 2D: the dam break (``DamBreakConfig(resolution=r)``, walls as particles, gravity, viscosity) at
  resolutions giving about 10⁴, 10⁵ and 10⁶ particles (fluid and walls, all counted: every particle
  takes part in the pair sums);
* 3D: the Taylor–Green vortex (``TaylorGreen3DConfig``, periodic, no walls).

Each size takes ``--steps`` symplectic-Euler steps of a fixed dt (the scene's advective limit) in
the solver's default dtype, float32, with the Verlet list (skin 0.4 of the support, cell order)
rebuilt every 10 steps and, as in ``simulate``, each step given the list compacted to the pairs
that can reach the support (``VerletList.within``, timed with the step). The rebuilds are timed
apart and reported per particle too. Every (size, round) runs in a fresh process, as a run of
``torchsph run`` would (one scene per process: a 10⁶-particle run leaves a heap behind that slows
a small one in the same process), sizes alternating (A B C A B C ...) over ``--repeats`` rounds;
the table quotes medians. Linearity: each size's µs per particle-step against the median over the
sizes of that dimension, the target being within ±20 % (docs/performance.md §10).

Allocator: by default each process first calls ``torchsph.retain_freed_memory()``, as the
``torchsph`` command line does (freed temporaries are reused instead of faulted in again every
step); ``--allocator default`` leaves glibc's ``malloc`` as it is, as in a script that does not.

Peak memory, in the same processes: once the scene is built, the kernel's RSS high-water mark is
reset; reported is the extra resident memory at the peak of the two warm-up steps and the timed
run (their rebuilds and steps), per particle, the median over the rounds.

Writes ``benchmarks/results/scaling.{json,md}`` (``scaling_default_allocator.*`` with ``--allocator
default``, ``..._quick`` with ``--quick``), atomically.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import gc
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from compile import Workload  # noqa: E402
from neighbours import ForeignLoad, _reset_peak, _status_kib, busy_cores, cpu_model  # noqa: E402

import torchsph  # noqa: E402

from torchsph.cases.dam_break import DamBreakConfig  # noqa: E402
from torchsph.cases.taylor_green_3d import TaylorGreen3DConfig  # noqa: E402
from torchsph.trajectory.atomic import atomic_write_text  # noqa: E402

#: (dimension, resolution): dam-break resolution r gives about 2.05 r² particles (walls included), TGV 3D r³.
SIZES = {2: (70, 221, 700), 3: (22, 46)}
QUICK_SIZES = {2: (65, 112), 3: (22,)}
REBUILD_EVERY = 10
ALLOCATORS = {"retain": "`torchsph.retain_freed_memory()` (as the `torchsph` command line)",
              "default": "glibc's default (no `retain_freed_memory()`)"}


def scene_config(dim: int, resolution: int):
    return DamBreakConfig(resolution=resolution) if dim == 2 else TaylorGreen3DConfig(resolution=resolution)


def timed(work: Workload, steps: int | None = None) -> tuple[float, float, float, float]:
    """Seconds in the steps (``within`` included), seconds in the rebuilds, mean pairs per particle
    of the step lists, seconds of the steps' time in ``within``."""
    step_s, end, counts, rebuild_s = work.run(work.integrator, steps=steps)
    if not bool(torch.isfinite(end.position).all()):
        raise RuntimeError(f"{work.scene.name} N = {work.num_particles}: non-finite positions")
    return step_s, rebuild_s, statistics.fmean(counts) / work.num_particles, work.within_seconds


# ----------------------------------------------------------------------------------------------
# one timed run in a fresh process


def run_worker(dim: int, resolution: int, steps: int, threads: int, allocator: str) -> None:
    """Build, warm up, reset the RSS high-water mark, time one run; print it as JSON."""
    torch.set_num_threads(threads)
    if allocator == "retain" and not torchsph.retain_freed_memory():
        raise SystemExit("retain_freed_memory() is not available here (not glibc); use --allocator default")
    work = Workload(scene_config(dim, resolution), torch.float32, steps, REBUILD_EVERY, "symplectic-euler")
    gc.collect()
    # The baseline before the warm-up: with retain_freed_memory the timed run reuses the warm-up's
    # memory, so its own high-water mark would not show the working set.
    baseline = _status_kib("VmRSS")
    exact = _reset_peak() and baseline is not None
    timed(work, 2)  # warm-up: lazy initialisation, the first rebuild's allocations
    with ForeignLoad() as foreign:
        step_s, rebuild_s, pairs, within_s = timed(work)
    peak = _status_kib("VmHWM")
    print(json.dumps({"dim": dim, "resolution": resolution, "scene": work.scene.name, "n": work.num_particles,
                      "dt": work.dt, "steps": steps, "step_s": step_s, "within_s": within_s, "rebuild_s": rebuild_s,
                      "pairs_per_particle": pairs, "foreign_load": foreign.value,
                      "extra_mib": (peak - baseline) / 1024 if peak and baseline else None, "exact": exact}))


def timed_run(dim: int, resolution: int, steps: int, threads: int, allocator: str) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(dim), str(resolution), str(steps),
           "--threads", str(threads), "--allocator", allocator]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(ROOT))
    if proc.returncode != 0:
        raise RuntimeError(f"{dim}D resolution {resolution}: exit status {proc.returncode}\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------------------------
# report


def markdown(rows: list[dict], info: dict, args) -> str:
    lines = [
        f"{info['date']} · {info['cpu']} · {info['threads']} thread(s) · torch {info['torch']} · "
        f"Python {info['python']} · other processes busy on {info['busy_start']:.2f} cores at start",
        "",
        f"Allocator: {ALLOCATORS[args.allocator]}. "
        "float32, symplectic Euler, fixed dt, eager. 2D: dam break (walls as particles); 3D: Taylor–Green "
        f"(periodic). {args.steps} steps per run, Verlet list rebuilt every {REBUILD_EVERY} steps, each step "
        f"on `VerletList.within`; medians of {args.repeats} alternating rounds. µs per particle-step counts "
        "every particle (fluid and walls); of which `within`: the part of it spent compacting the list "
        "(the rest is the EISPH step module). vs median: µs per particle-step over the median of that "
        "dimension's sizes (target ±20 %). One fresh process per size and round. Peak: extra resident "
        "memory of the run (rebuilds and steps, warm-up included) over the built scene, per particle.",
        "",
        "| d | scene | N | pairs/particle | step µs/particle-step | vs median | of which `within` | "
        "rebuild µs/particle | peak MiB | peak bytes/particle | other cores |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        if r["extra_mib"] is not None:
            peak = f"{r['extra_mib']:.0f}{'' if r['exact'] else ' ~'}"
            per = f"{r['extra_mib'] * 2**20 / r['n']:.0f}"
        else:
            peak = per = "–"
        lines.append(f"| {r['dim']} | {r['scene']} | {r['n']} | {r['pairs_per_particle']:.1f} | "
                     f"{r['us_per_particle_step']:.3f} | {r['vs_median']:+.0%} | {r['within_us_per_particle_step']:.3f} | "
                     f"{r['rebuild_us_per_particle']:.3f} | "
                     f"{peak} | {per} | {r['foreign_load']:.2f} |")
    spread = {d: (min(r["vs_median"] for r in rows if r["dim"] == d), max(r["vs_median"] for r in rows if r["dim"] == d))
              for d in sorted({r["dim"] for r in rows})}
    lines += ["", "Spread of µs per particle-step around the median: " + "; ".join(
        f"{d}D {lo:+.0%} to {hi:+.0%}" for d, (lo, hi) in spread.items()) + "."]
    if info["busy_start"] > 0.5 or any(r["foreign_load"] > 0.5 for r in rows):
        lines.append("**Other jobs shared the cores during this run**: the times are upper bounds.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small sizes only (about a minute)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=None, help="steps per timed run (default 20; quick 10)")
    parser.add_argument("--repeats", type=int, default=None, help="alternating rounds (default 3; quick 2)")
    parser.add_argument("--allocator", choices=sorted(ALLOCATORS), default="retain",
                        help="retain: call torchsph.retain_freed_memory() first, as the CLI does (default)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--worker", nargs=3, type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        run_worker(*args.worker, threads=args.threads, allocator=args.allocator)
        return 0
    args.steps = args.steps or (10 if args.quick else 20)
    args.repeats = args.repeats or (2 if args.quick else 3)
    sizes = QUICK_SIZES if args.quick else SIZES
    info = {"date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "cpu": cpu_model(),
            "cpu_count": os.cpu_count(), "threads": args.threads, "python": platform.python_version(),
            "torch": torch.__version__, "busy_start": busy_cores(), "allocator": args.allocator}
    keys = [(dim, res) for dim in sorted(sizes) for res in sizes[dim]]
    samples: dict[tuple[int, int], list[dict]] = {key: [] for key in keys}
    for round_ in range(args.repeats):
        for dim, res in keys:
            run = timed_run(dim, res, args.steps, args.threads, args.allocator)
            samples[(dim, res)].append(run)
            print(f"  round {round_ + 1}: {dim}D N = {run['n']}: "
                  f"{run['step_s'] / (run['steps'] * run['n']) * 1e6:.3f} µs/particle-step, "
                  f"peak {run['extra_mib']:.0f} MiB", flush=True)
    rows = []
    for dim, res in keys:
        runs = samples[(dim, res)]
        first = runs[0]
        rebuilds = -(-args.steps // REBUILD_EVERY)
        peaks = [r["extra_mib"] for r in runs if r["extra_mib"] is not None]
        rows.append({"dim": dim, "scene": first["scene"], "resolution": res, "n": first["n"], "dt": first["dt"],
                     "pairs_per_particle": first["pairs_per_particle"],
                     "us_per_particle_step": statistics.median(r["step_s"] for r in runs) / (args.steps * first["n"]) * 1e6,
                     "within_us_per_particle_step": statistics.median(r["within_s"] for r in runs)
                     / (args.steps * first["n"]) * 1e6,
                     "rebuild_us_per_particle": statistics.median(r["rebuild_s"] for r in runs) / (rebuilds * first["n"]) * 1e6,
                     "samples_step_s": [r["step_s"] for r in runs],
                     "foreign_load": max(r["foreign_load"] for r in runs),
                     "extra_mib": statistics.median(peaks) if peaks else None,
                     "exact": all(r["exact"] for r in runs)})
    for dim in sorted(sizes):
        median = statistics.median(r["us_per_particle_step"] for r in rows if r["dim"] == dim)
        for r in rows:
            if r["dim"] == dim:
                r["vs_median"] = r["us_per_particle_step"] / median - 1.0
    table = markdown(rows, info, args)
    print("\n" + table)
    args.out.mkdir(parents=True, exist_ok=True)
    name = "scaling" + ("_default_allocator" if args.allocator == "default" else "") + ("_quick" if args.quick else "")
    atomic_write_text(args.out / f"{name}.json", json.dumps({"machine": info, "steps": args.steps,
                                                             "repeats": args.repeats, "rows": rows}, indent=1))
    atomic_write_text(args.out / f"{name}.md", table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
