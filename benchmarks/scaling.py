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
apart and reported per particle too. Sizes alternate (A B C A B C ...) over ``--repeats`` rounds
and the table quotes medians. Linearity: each size's µs per particle-step against the median over
the sizes of that dimension, the target being within ±20 % (issue 7).

Allocator: by default the process first calls ``torchsph.retain_freed_memory()``, as the ``torchsph``
command line does (freed temporaries are reused instead of faulted in again every step);
``--allocator default`` leaves glibc's ``malloc`` as it is, as in a script that does not call it.

Peak memory: every size once more in a fresh process (as ``benchmarks/neighbours.py`` does): the
scene is built, a small warm-up runs, the kernel's RSS high-water mark is reset, then one rebuild
and ``--memory-steps`` steps run; reported is the extra resident memory at the peak, per particle.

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
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from compile import start_time_step  # noqa: E402
from neighbours import ForeignLoad, _reset_peak, _status_kib, busy_cores, cpu_model  # noqa: E402

import torchsph  # noqa: E402

from torchsph.integrate.integrators import integrator_from_name  # noqa: E402
from torchsph.io.atomic import atomic_write_text  # noqa: E402
from torchsph.neighbours.pairs import cell_order  # noqa: E402
from torchsph.neighbours.verlet import build_verlet_list  # noqa: E402
from torchsph.scene.dataset_scenes import TaylorGreen3DConfig  # noqa: E402
from torchsph.scene.scenes import DamBreakConfig, build_scene  # noqa: E402

#: (dimension, resolution): dam-break resolution r gives about 2.05 r² particles (walls included), TGV 3D r³.
SIZES = {2: (70, 221, 700), 3: (22, 46)}
QUICK_SIZES = {2: (65, 112), 3: (22,)}
REBUILD_EVERY = 10
ALLOCATORS = {"retain": "`torchsph.retain_freed_memory()` (as the `torchsph` command line)",
              "default": "glibc's default (no `retain_freed_memory()`)"}


def scene_config(dim: int, resolution: int):
    return DamBreakConfig(resolution=resolution) if dim == 2 else TaylorGreen3DConfig(resolution=resolution)


class Workload:
    """One scene in float32: its start state, a fixed dt, the Verlet-list settings of ``simulate``."""

    def __init__(self, dim: int, resolution: int, steps: int):
        self.dim, self.resolution, self.steps = dim, resolution, steps
        self.scene = build_scene(scene_config(dim, resolution))
        self.state = self.scene.state.to(dtype=torch.float32)
        self.support = self.scene.step.kernel.support_radius
        self.skin = self.scene.solver.skin_ratio * self.support
        self.dt = start_time_step(self.scene)
        self.integrator = integrator_from_name("symplectic-euler", self.scene.step)

    @property
    def num_particles(self) -> int:
        return self.state.num_particles

    def run(self, steps: int | None = None) -> tuple[float, float, float]:
        """Seconds in steps, seconds in rebuilds, mean pairs per particle of the step lists."""
        state, step_s, rebuild_s, pairs_seen = self.state, 0.0, 0.0, []
        max_speed = float(state.velocity.norm(dim=1).max())
        with torch.no_grad():
            for k in range(self.steps if steps is None else steps):
                if k % REBUILD_EVERY == 0:
                    started = time.perf_counter()
                    state = state.permute(cell_order(state.position, cell_size=self.support + self.skin,
                                                     domain=self.scene.domain))
                    verlet = build_verlet_list(state.position, cutoff=self.support, skin=self.skin,
                                               domain=self.scene.domain)
                    rebuild_s += time.perf_counter() - started
                margin = 1.5 * self.dt * max_speed
                started = time.perf_counter()
                pairs = verlet.within(state.position, self.support + 2.0 * margin)
                state = self.integrator(state, pairs, self.dt).state
                step_s += time.perf_counter() - started
                pairs_seen.append(pairs.num_pairs / self.num_particles)
                max_speed = float(state.velocity[state.is_fluid].norm(dim=1).max())
        if not bool(torch.isfinite(state.position).all()):
            raise RuntimeError(f"{self.dim}D resolution {self.resolution}: non-finite positions")
        return step_s, rebuild_s, statistics.fmean(pairs_seen)


# ----------------------------------------------------------------------------------------------
# peak memory in a fresh process


def memory_worker(dim: int, resolution: int, steps: int, threads: int, allocator: str) -> None:
    torch.set_num_threads(threads)
    if allocator == "retain":
        torchsph.retain_freed_memory()
    Workload(dim, QUICK_SIZES[dim][0] // 2, 2).run()  # lazy initialisation off the books
    work = Workload(dim, resolution, steps)
    gc.collect()
    baseline = _status_kib("VmRSS")
    exact = _reset_peak() and baseline is not None
    work.run()
    peak = _status_kib("VmHWM")
    print(json.dumps({"dim": dim, "resolution": resolution, "n": work.num_particles,
                      "extra_mib": (peak - baseline) / 1024 if peak and baseline else None, "exact": exact}))


def measure_memory(dim: int, resolution: int, steps: int, threads: int, allocator: str) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(dim), str(resolution), str(steps),
           "--threads", str(threads), "--allocator", allocator]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(ROOT))
    if proc.returncode != 0:
        return {"crashed": f"exit status {proc.returncode}", "stderr": proc.stderr[-2000:]}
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
        "every particle (fluid and walls). vs median: µs per particle-step over the median of that "
        "dimension's sizes (target ±20 %). Peak: extra resident memory of one run (rebuild + "
        f"{args.memory_steps} steps) in a fresh process, per particle.",
        "",
        "| d | scene | N | pairs/particle | step µs/particle-step | vs median | rebuild µs/particle | "
        "peak MiB | peak bytes/particle | other cores |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        mem = r.get("memory", {})
        if "extra_mib" in mem and mem["extra_mib"] is not None:
            peak = f"{mem['extra_mib']:.0f}{'' if mem.get('exact') else ' ~'}"
            per = f"{mem['extra_mib'] * 2**20 / r['n']:.0f}"
        else:
            peak = per = mem.get("crashed", "–")
        lines.append(f"| {r['dim']} | {r['scene']} | {r['n']} | {r['pairs_per_particle']:.1f} | "
                     f"{r['us_per_particle_step']:.3f} | {r['vs_median']:+.0%} | {r['rebuild_us_per_particle']:.3f} | "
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
    parser.add_argument("--memory-steps", type=int, default=3)
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    parser.add_argument("--allocator", choices=sorted(ALLOCATORS), default="retain",
                        help="retain: call torchsph.retain_freed_memory() first, as the CLI does (default)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--worker", nargs=3, type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        memory_worker(*args.worker, threads=args.threads, allocator=args.allocator)
        return 0
    busy_start = busy_cores()
    if args.allocator == "retain" and not torchsph.retain_freed_memory():
        print("retain_freed_memory() is not available here (not glibc): timing the default allocator", flush=True)
    args.steps = args.steps or (10 if args.quick else 20)
    args.repeats = args.repeats or (2 if args.quick else 3)
    torch.set_num_threads(args.threads)
    sizes = QUICK_SIZES if args.quick else SIZES
    info = {"date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "cpu": cpu_model(),
            "cpu_count": os.cpu_count(), "threads": args.threads, "python": platform.python_version(),
            "torch": torch.__version__, "busy_start": busy_start, "allocator": args.allocator}
    works = [Workload(dim, res, args.steps) for dim in sorted(sizes) for res in sizes[dim]]
    for w in works:
        print(f"{w.dim}D resolution {w.resolution}: N = {w.num_particles}, dt = {w.dt:.3g} s", flush=True)
        w.run(2)  # warm-up
    samples = {id(w): [] for w in works}
    with ForeignLoad() as foreign:
        for round_ in range(args.repeats):
            for w in works:
                step_s, rebuild_s, pairs = w.run()
                samples[id(w)].append((step_s, rebuild_s, pairs))
                print(f"  round {round_ + 1}: {w.dim}D N = {w.num_particles}: "
                      f"{step_s / (w.steps * w.num_particles) * 1e6:.3f} µs/particle-step", flush=True)
    rows = []
    for w in works:
        s = samples[id(w)]
        rebuilds = -(-w.steps // REBUILD_EVERY)
        rows.append({"dim": w.dim, "scene": w.scene.name, "resolution": w.resolution, "n": w.num_particles,
                     "dt": w.dt, "pairs_per_particle": s[0][2],
                     "us_per_particle_step": statistics.median(x[0] for x in s) / (w.steps * w.num_particles) * 1e6,
                     "rebuild_us_per_particle": statistics.median(x[1] for x in s) / (rebuilds * w.num_particles) * 1e6,
                     "samples_step_s": [x[0] for x in s], "foreign_load": foreign.value})
    for dim in sorted(sizes):
        median = statistics.median(r["us_per_particle_step"] for r in rows if r["dim"] == dim)
        for r in rows:
            if r["dim"] == dim:
                r["vs_median"] = r["us_per_particle_step"] / median - 1.0
    del works
    gc.collect()
    if not args.no_memory:
        for r in rows:
            r["memory"] = measure_memory(r["dim"], r["resolution"], args.memory_steps, args.threads, args.allocator)
            print(f"  peak memory {r['dim']}D N = {r['n']}: {r['memory']}", flush=True)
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
