"""Batched dataset generation: throughput per recipe and the projected cost of every recipe in ``datasets/``.

1. Solver throughput (particle-steps per CPU second: the cores are shared, and one thread's CPU
   time is what a run costs whatever else runs) of every recipe's scene on one thread, one
   trajectory at a time (B = 1) and
   batched (B from ``automatic_batch_size`` for 2 workers: about 24 000 particles a batch, at most
   the runs a worker gets), both through ``simulate_batched`` from the recipe's randomised
   initial states (a few steps after a warm-up), and the relaxation time of one initial state.
2. Projected cost of the full recipe: ``runs x (steps per run x N / (particle-steps/s) + relaxation)``
   core-hours, and the wall hours on 2 cores (2 workers, one batch each at a time). The time-split
   recipes run their chains (``[dataset.time_split] chains``, each with its own spin-up); the
   "one at a time" column is the jax-sph layout they had before: one serial run of all their frames
   at the B = 1 rate.
3. End to end (``generate_dataset``: relaxation, run, export, commit, merge) of a real chunk of TGV
   2D at the recipe's resolution and horizon, batched and one trajectory a batch, alternated, 2
   workers; the full recipe's wall time projected from the chunk by the trajectory count.

Writes ``benchmarks/results/datasets.{json,md}`` (``datasets_quick.*`` with ``--quick``).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/datasets.py --quick   # a few minutes
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/datasets.py           # longer horizons, 8-trajectory chunk
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/datasets.py --recipes ldc3d --chunk 0
        # one recipe again, no chunk; the saved table keeps the other rows
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

from torchsph.backend import retain_freed_memory
from torchsph.cases import CASES
from torchsph.datasets.generate import _prepare_run, _reproducible, automatic_batch_size, generate_dataset, load_recipe
from torchsph.integrate.batch import SceneFailure, simulate_batched
from torchsph.trajectory import RunStats
from torchsph.trajectory.atomic import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
RECIPES = ("tgv2d", "rpf2d", "ldc2d", "dam2d", "tgv3d", "rpf3d", "ldc3d")
CORES = 2


def _load() -> str:
    """The 1/5/15-minute load averages (the cores are shared with other jobs)."""
    return " / ".join(f"{v:.2f}" for v in os.getloadavg())


def _rate(recipe, prepared, steps: int) -> tuple[float, float, str]:
    """Particle-steps per CPU second and per wall second of the prepared scenes stepped as one batch
    for ``steps`` steps (after a 2-step warm-up: first neighbour builds, allocator), and the outcome.
    One thread: CPU seconds are what the run costs whatever else shares the cores."""
    scenes = [p[0] for p in prepared]
    states = [p[2] for p in prepared]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in simulate_batched(scenes, states=states, t_end=2 * recipe.dt, frame_interval=1e9, dt=recipe.dt):
            pass
        stats = [RunStats() for _ in scenes]
        outcome = "ok"
        started, cpu = time.perf_counter(), time.process_time()
        for event in simulate_batched(scenes, states=states, t_end=steps * recipe.dt, frame_interval=1e9,
                                      dt=recipe.dt, stats=stats):
            if isinstance(event, SceneFailure):  # reported in the table: the recipe itself is unstable
                outcome = f"seed {event.scene} blew up at step {event.error.step}: {event.error.cause}"
        wall, cpu = time.perf_counter() - started, time.process_time() - cpu
    particle_steps = sum(s.steps * p[2].num_particles for s, p in zip(stats, prepared))
    return particle_steps / cpu, particle_steps / wall, outcome


def solver_rates(name: str, steps: int, workers: int = CORES) -> dict:
    """B = 1 and batched throughput of ``name`` on one thread; the projected cost of the full recipe."""
    recipe = load_recipe(ROOT / "datasets" / name / "recipe.toml", CASES)
    runs = recipe.needed_runs
    with _reproducible():
        started = time.process_time()
        first = _prepare_run(recipe, recipe.seed)
        relax_s = time.process_time() - started
        n = first[0].state.num_particles
        batch = recipe.batch_size or automatic_batch_size(n, runs, workers)
        prepared = [first] + [_prepare_run(recipe, recipe.seed + k) for k in range(1, batch)]
        one, one_wall, outcome_one = _rate(recipe, prepared[:1], steps)
        batched, batched_wall, outcome = _rate(recipe, prepared, steps) if batch > 1 else (one, one_wall, outcome_one)
    if recipe.time_split is None:
        steps_per_run = round(recipe.run_end / recipe.dt)
        serial_steps = None
    else:
        split = recipe.time_split
        steps_per_run = (split.total_frames - 1) * recipe.write_every
        serial_steps = (split.skip_frames + split.train + split.valid + split.test - 1) * recipe.write_every
    per_run_s = steps_per_run * n / batched + relax_s
    core_s = runs * per_run_s
    batches = math.ceil(runs / batch)
    wall_s = math.ceil(batches / workers) * batch * per_run_s
    if serial_steps is None:
        before_core_s = runs * (steps_per_run * n / one + relax_s)
        before_wall_s = math.ceil(runs / workers) * (steps_per_run * n / one + relax_s)
    else:  # one serial run of every frame
        before_core_s = before_wall_s = serial_steps * n / one + relax_s
    return {"recipe": name, "dim": first[0].state.dim, "num_particles_simulated": n, "dt": recipe.dt,
            "runs": runs, "kind": "trajectories" if recipe.time_split is None else "chains",
            "steps_per_run": steps_per_run, "timed_steps": steps, "batch_size": batch,
            "particle_steps_per_s_one": one, "particle_steps_per_s_batched": batched, "batch_gain": batched / one,
            "particle_steps_per_wall_s_one": one_wall, "particle_steps_per_wall_s_batched": batched_wall,
            "relaxation_s": relax_s, "core_hours": core_s / 3600, "wall_hours_2_cores": wall_s / 3600,
            "one_at_a_time_core_hours": before_core_s / 3600, "one_at_a_time_wall_hours_2_cores": before_wall_s / 3600,
            "outcome": outcome if outcome != "ok" else outcome_one, "load": _load()}


def tgv_chunk(trajectories: int, batch_size: int | str, workers: int = CORES) -> dict:
    """``trajectories`` full TGV 2D trajectories generated end to end; the full recipe projected."""
    recipe = load_recipe(ROOT / "datasets" / "tgv2d" / "recipe.toml", CASES)
    full = recipe.needed_runs
    chunk = recipe.with_trajectories(trajectories)
    load = _load()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / recipe.name
        started = time.perf_counter()
        cpu_before = _cpu_seconds()
        report = generate_dataset(chunk, out, progress=False, workers=workers, batch_size=batch_size)
        cpu = _cpu_seconds() - cpu_before  # the workers have exited: their time is counted
        wall = time.perf_counter() - started
    return {"trajectories": trajectories, "workers": workers, "batch_size": report.batch_size,
            "wall_s": wall, "cpu_s": cpu, "frames": trajectories * recipe.num_frames, "failed": len(report.failed_seeds),
            "projected_full_wall_min": wall * full / trajectories / 60,
            "projected_full_wall_min_quiet": cpu / workers * full / trajectories / 60,
            "load_before": load, "load_after": _load()}


def _cpu_seconds() -> float:
    """CPU seconds of this process and its finished children (the pool's workers): what a run costs
    whatever else shares the cores."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def markdown(rates: list[dict], chunks: list[dict], quick: bool) -> str:
    lines = [f"# Dataset generation, batched ({'quick' if quick else 'full'} run)", "",
             f"Machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
             f"{os.cpu_count()} cores shared with other jobs (load averages 1/5/15 min in the last column); one "
             "torch thread per process. B: trajectories (chains) per batch (automatic for 2 workers). "
             "Throughput in particle-steps per CPU second of the one-thread process (load-independent); "
             "relaxation in CPU seconds per initial state.", "",
             "#### Throughput and projected full-recipe cost", "",
             "| recipe | d | N | runs | steps/run | B | particle-steps/s B=1 | batched | gain | relax s | "
             "core-h | wall h (2 cores) | one at a time: core-h | wall h | timed run | load |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rates:
        lines.append(
            f"| {r['recipe']} | {r['dim']} | {r['num_particles_simulated']} | {r['runs']} {r['kind']} | "
            f"{r['steps_per_run']} | {r['batch_size']} | {r['particle_steps_per_s_one']:.3g} | "
            f"{r['particle_steps_per_s_batched']:.3g} | {r['batch_gain']:.2f} | {r['relaxation_s']:.1f} | "
            f"{r['core_hours']:.2f} | {r['wall_hours_2_cores']:.2f} | {r['one_at_a_time_core_hours']:.2f} | "
            f"{r['one_at_a_time_wall_hours_2_cores']:.2f} | {r['outcome']} | {r['load']} |")
    if rates:
        total = sum(r["core_hours"] for r in rates)
        before = sum(r["one_at_a_time_core_hours"] for r in rates)
        wall = sum(r["wall_hours_2_cores"] for r in rates)
        lines.append(f"| **total ({len(rates)} recipes)** | | | | | | | | | | **{total:.1f}** | **{wall:.1f}** | "
                     f"**{before:.1f}** | {sum(r['one_at_a_time_wall_hours_2_cores'] for r in rates):.1f} | | |")
    lines += ["", "Core-hours: runs x (steps/run x N / batched particle-steps/s + relaxation). Wall hours: 2 "
              "workers, each a batch at a time. Time-split recipes: their chains, each with its own spin-up; "
              "\"one at a time\" is their former single serial run of all frames at the B = 1 rate.", ""]
    if chunks:
        lines += ["#### TGV 2D end to end (recipe resolution and horizon; relax, run, export, commit, merge)", "",
                  "| trajectories | workers | B | wall s | CPU s | full recipe (200) wall min, as measured | "
                  "on 2 idle cores (CPU s / 2) | load before | load after |", "|---|---|---|---|---|---|---|---|---|"]
        for c in chunks:
            quiet = c.get("projected_full_wall_min_quiet")
            lines.append(f"| {c['trajectories']} | {c['workers']} | {c['batch_size']} | {c['wall_s']:.1f} | "
                         f"{c.get('cpu_s', float('nan')):.1f} | {c['projected_full_wall_min']:.1f} | "
                         f"{'' if quiet is None else f'{quiet:.1f}'} | {c['load_before']} | {c['load_after']} |")
        for b in sorted({c["batch_size"] for c in chunks}):
            walls = [c["projected_full_wall_min"] for c in chunks if c["batch_size"] == b]
            quiet = [c["projected_full_wall_min_quiet"] for c in chunks if c["batch_size"] == b
                     and "projected_full_wall_min_quiet" in c]
            lines.append(f"\nB = {b}: median projected full-recipe wall {statistics.median(walls):.1f} min as "
                         f"measured" + (f", {statistics.median(quiet):.1f} min on 2 idle cores" if quiet else "")
                         + f" ({len(walls)} run(s)).")
        lines += ["", "The cores are shared: the wall times scale with the load; the CPU seconds of the "
                  "generating processes (this one and its workers) do not, and give the wall time on 2 idle cores.",
                  ""]
    return "\n".join(lines)


def _merged(old: list[dict], new: list[dict]) -> list[dict]:
    rows = {r["recipe"]: r for r in old}
    rows.update({r["recipe"]: r for r in new})
    return [rows[name] for name in RECIPES if name in rows]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short horizons, no chunk")
    parser.add_argument("--steps-2d", type=int, default=None, metavar="N", help="timed steps of a 2D recipe (40)")
    parser.add_argument("--steps-3d", type=int, default=None, metavar="N", help="timed steps of a 3D recipe (6)")
    parser.add_argument("--recipes", nargs="*", choices=RECIPES, default=list(RECIPES),
                        help="recipes to run (default all); the saved table keeps the earlier rows of the others")
    parser.add_argument("--chunk", type=int, default=None, metavar="K",
                        help="TGV 2D trajectories of the end-to-end chunk (default 8; none with --quick; 0: none)")
    parser.add_argument("--repeats", type=int, default=2, help="alternated repeats of the chunk (default 2)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    retain_freed_memory()
    steps_2d = args.steps_2d or (8 if args.quick else 40)
    steps_3d = args.steps_3d or (2 if args.quick else 6)
    rates = [solver_rates(name, steps_2d if "2d" in name else steps_3d) for name in RECIPES if name in args.recipes]
    chunk = args.chunk if args.chunk is not None else (0 if args.quick else 8)
    chunks = []
    for _ in range(args.repeats if chunk else 0):
        for batch_size in ("auto", 1):  # alternated: the load drifts
            chunks.append(tgv_chunk(chunk, batch_size))
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = "datasets_quick" if args.quick else "datasets"
    previous = RESULTS / f"{stem}.json"
    if previous.exists():  # keep the rows of the recipes this run did not repeat, in recipe order
        old = json.loads(previous.read_text())
        rates = _merged(old.get("batched", []), rates)
        chunks = chunks or old.get("tgv2d_chunks", [])
    payload = {"quick": args.quick, "machine": platform.platform(), "torch": torch.__version__, "cores": CORES,
               "batched": rates, "tgv2d_chunks": chunks,
               "total_core_hours": sum(r["core_hours"] for r in rates),
               "total_one_at_a_time_core_hours": sum(r["one_at_a_time_core_hours"] for r in rates)}
    atomic_write_text(RESULTS / f"{stem}.json", json.dumps(payload, indent=2) + "\n")
    atomic_write_text(RESULTS / f"{stem}.md", markdown(rates, chunks, args.quick))
    sys.stdout.write(markdown(rates, chunks, args.quick))
    return 0


if __name__ == "__main__":
    sys.exit(main())
