"""Dataset-generation throughput and the projected cost of every recipe in ``datasets/``.

1. End to end (``generate_dataset``: relaxation, run, export, commit, merge) for TGV 2D and DAM 2D
   over a short horizon: frames per second and particle-steps per second.
2. Solver throughput of every recipe's scene (a few steps after a warm-up, one thread, the
   recipe's dtype), and the projected single-process time of the full recipe:
   ``runs x (run_end / dt) x N_simulated / (particle-steps/s)``. With ``--workers K`` (or K ranks)
   the per-trajectory recipes divide by about K; a time-split recipe is one serial run.

Writes ``benchmarks/results/datasets.{json,md}`` (``datasets_quick.*`` with ``--quick``).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/datasets.py --quick   # about a minute
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/datasets.py           # longer horizons
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/datasets.py --steps-2d 3000 --steps-3d 1500
        # every recipe run thousands of steps from its seed-0 state: a stability check (about 40 min)
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/datasets.py --steps-3d 1500 --recipes ldc3d
        # one recipe again; the saved table keeps the other rows
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
import warnings
from pathlib import Path

import h5py
import torch

from torchsph.cases import CASES
from torchsph.datasets.generate import _prepare_run, generate_dataset, load_recipe, trajectory_path
from torchsph.integrate.loop import RunStats, SimulationError, simulate
from torchsph.trajectory.atomic import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
RECIPES = ("tgv2d", "rpf2d", "ldc2d", "dam2d", "tgv3d", "rpf3d", "ldc3d")
END_TO_END = ("tgv2d", "dam2d")


def end_to_end(name: str, frames: int) -> dict:
    """Generate 3 short trajectories of ``name`` (``frames`` frames each) through the real pipeline."""
    recipe = load_recipe(ROOT / "datasets" / name / "recipe.toml", CASES)
    recipe = dataclasses.replace(recipe, t_end=(frames - 1) * recipe.frame_spacing, max_extra_seeds=0)
    recipe = recipe.with_trajectories(3)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / recipe.name
        started = time.perf_counter()
        report = generate_dataset(recipe, out, progress=False)
        wall = time.perf_counter() - started
        steps = particle_steps = sim_time = 0.0
        for seed in report.generated:
            with h5py.File(trajectory_path(out, seed), "r") as f:
                steps += int(f.attrs["steps"])
                particle_steps += int(f.attrs["steps"]) * int(f.attrs["num_particles_simulated"])
                sim_time += float(f.attrs["wall_time_s"])
        num_frames = frames * len(report.generated)
    return {"recipe": name, "trajectories": len(report.generated), "frames_per_trajectory": frames,
            "wall_time_s": wall, "frames_per_s": num_frames / wall, "particle_steps_per_s": particle_steps / wall,
            "solver_particle_steps_per_s": particle_steps / sim_time if sim_time else 0.0,
            "solver_share": sim_time / wall}


def solver_rate(name: str, steps: int) -> dict:
    """Particle-steps/s of the recipe's scene from its randomised initial state, one thread."""
    recipe = load_recipe(ROOT / "datasets" / name / "recipe.toml", CASES)
    torch.set_num_threads(1)
    scene, _, state = _prepare_run(recipe, recipe.seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in simulate(scene, state=state, t_end=1e9, frame_interval=1e9, dt=recipe.dt, max_steps=2,
                          progress=False):
            pass  # warm-up: first neighbour build, allocator
        stats = RunStats()
        outcome = "ok"
        try:
            for _ in simulate(scene, state=state, t_end=1e9, frame_interval=1e9, dt=recipe.dt, max_steps=steps,
                              progress=False, stats=stats):
                pass
        except SimulationError as exc:  # reported in the table: the recipe itself is unstable
            outcome = f"blew up at step {exc.step}: {exc.cause}"
    rate = stats.particle_steps_per_second
    n = scene.state.num_particles
    runs = recipe.needed_runs
    steps_per_run = round(recipe.run_end / recipe.dt) if recipe.time_split is None else round(
        (recipe.time_split.total_frames - 1) * recipe.frame_spacing / recipe.dt)
    projected = runs * steps_per_run * n / rate
    return {"recipe": name, "dim": scene.state.dim, "num_particles_simulated": n, "dt": recipe.dt,
            "write_every": recipe.write_every, "runs": runs, "steps_per_run": steps_per_run,
            "timed_steps": stats.steps, "outcome": outcome, "particle_steps_per_s": rate, "ms_per_step": 1e3 * stats.wall_time / stats.steps,
            "projected_hours_one_process": projected / 3600.0,
            "parallel": "per trajectory" if recipe.time_split is None else "serial (one long run)"}


def markdown(e2e: list[dict], rates: list[dict], quick: bool) -> str:
    lines = [f"# Dataset generation ({'quick' if quick else 'full'} run)", "",
             f"Machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
             f"{os.cpu_count()} cores, one torch thread per run; CPU shared with other jobs.", "",
             "#### End to end (relax, simulate, export, commit, merge; 3 trajectories)", "",
             "| recipe | frames/traj | wall s | frames/s | particle-steps/s | solver share |", "|---|---|---|---|---|---|"]
    for r in e2e:
        lines.append(f"| {r['recipe']} | {r['frames_per_trajectory']} | {r['wall_time_s']:.1f} | "
                     f"{r['frames_per_s']:.2f} | {r['particle_steps_per_s']:.3g} | {r['solver_share']:.0%} |")
    lines += ["", "#### Solver throughput and projected full-recipe time (one process)", "",
              "| recipe | d | N simulated | dt | runs | steps/run | timed steps | ms/step | particle-steps/s | "
              "projected h | parallel | timed run |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rates:
        lines.append(f"| {r['recipe']} | {r['dim']} | {r['num_particles_simulated']} | {r['dt']:g} | {r['runs']} | "
                     f"{r['steps_per_run']} | {r['timed_steps']} | {r['ms_per_step']:.1f} | "
                     f"{r['particle_steps_per_s']:.3g} | {r['projected_hours_one_process']:.1f} | {r['parallel']} | "
                     f"{r.get('outcome', 'ok')} |")
    lines += ["", "Projected hours divide by about K with `--workers K` or K torchrun ranks for the per-trajectory "
              "recipes; the time-split ones are one serial run.", ""]
    return "\n".join(lines)


def _merged(old: list[dict], new: list[dict]) -> list[dict]:
    rows = {r["recipe"]: r for r in old}
    rows.update({r["recipe"]: r for r in new})
    return [rows[name] for name in RECIPES if name in rows]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short horizons (about a minute)")
    parser.add_argument("--steps-2d", type=int, default=None, metavar="N",
                        help="timed steps of each 2D recipe (default 50; 5 with --quick): also a stability run")
    parser.add_argument("--steps-3d", type=int, default=None, metavar="N",
                        help="timed steps of each 3D recipe (default 10; 2 with --quick)")
    parser.add_argument("--recipes", nargs="*", choices=RECIPES, default=list(RECIPES),
                        help="recipes to run (default all); the saved table keeps the earlier rows of the others")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    frames = 3 if args.quick else 11
    e2e = [end_to_end(name, frames) for name in END_TO_END if name in args.recipes]
    steps_2d = args.steps_2d or (5 if args.quick else 50)
    steps_3d = args.steps_3d or (2 if args.quick else 10)
    rates = [solver_rate(name, steps_2d if "2d" in name else steps_3d) for name in RECIPES if name in args.recipes]
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = "datasets_quick" if args.quick else "datasets"
    previous = RESULTS / f"{stem}.json"
    if previous.exists():  # keep the rows of the recipes this run did not repeat, in recipe order
        old = json.loads(previous.read_text())
        e2e = _merged(old.get("end_to_end", []), e2e)
        rates = _merged(old.get("solver", []), rates)
    payload = {"quick": args.quick, "machine": platform.platform(), "torch": torch.__version__,
               "end_to_end": e2e, "solver": rates}
    atomic_write_text(RESULTS / f"{stem}.json", json.dumps(payload, indent=2) + "\n")
    atomic_write_text(RESULTS / f"{stem}.md", markdown(e2e, rates, args.quick))
    sys.stdout.write(markdown(e2e, rates, args.quick))
    return 0


if __name__ == "__main__":
    sys.exit(main())
