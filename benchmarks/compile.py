#!/usr/bin/env python
"""Eager against ``torch.compile``d steps on the 2D dam break: µs per particle-step, compile time, recompiles.

    .venv/bin/python benchmarks/compile.py            # ~2k and ~20k particles, float32 and float64, 2 threads
    .venv/bin/python benchmarks/compile.py --quick    # ~2k particles, float64 only, fewer steps

Three steppers per scene and dtype: the eager integrator, ``CompiledStep(pairs="dynamic")`` (the pair
count a dynamic dimension) and ``CompiledStep(pairs="padded")`` (a fixed-capacity pair buffer, static
shapes). Each run starts from the same state, takes the same fixed-dt steps, and rebuilds the
Verlet list (cell order, skin as in ``simulate``) every ``--rebuild-every`` steps. Every step gets,
as in ``simulate``, the list compacted to the pairs that can reach the support (``VerletList.within``,
timed with the step, so E changes every step), or for comparison the whole skin list; the neighbour
search itself is not timed (the same for all). Runs alternate (eager, dynamic, padded, eager on the
skin list, dynamic on the skin list, eager, ...) and the table quotes medians.

Compile time is the first call's wall time less one eager step, with a fresh inductor cache (a
temporary ``TORCHINDUCTOR_CACHE_DIR``; ``--warm-cache`` keeps the user's). Dynamo's caches are
reset between scenes, so each scene and dtype compiles its own graph. "recompiles" counts graphs
compiled after the warm-up, during the timed runs (0 expected: a rebuild must not recompile).

Writes ``benchmarks/results/compile.{json,md}`` (``compile_quick.*`` with ``--quick``), atomically.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from neighbours import ForeignLoad, cpu_model  # the same /proc measurements as the neighbour benchmark

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from torch._dynamo.utils import counters  # noqa: E402

from torchsph.cases import build_scene  # noqa: E402
from torchsph.cases.dam_break import DamBreakConfig  # noqa: E402
from torchsph.integrate.compile import CompiledStep  # noqa: E402
from torchsph.integrate.integrators import integrator_from_name  # noqa: E402
from torchsph.integrate.setup import build_step  # noqa: E402
from torchsph.integrate.timestep import time_step_limits  # noqa: E402
from torchsph.trajectory.atomic import atomic_write_text  # noqa: E402
from torchsph.neighbours.pairs import cell_order  # noqa: E402
from torchsph.neighbours.verlet import build_verlet_list  # noqa: E402

#: (name, pair-list mode): "within" = the per-step compacted list ``simulate`` passes, "skin" = the whole
#: Verlet list (skin pairs included)
METHODS = (("eager", "within"), ("compiled, dynamic E", "within"), ("compiled, padded", "within"),
           ("eager", "skin"), ("compiled, dynamic E", "skin"))
FIELDS = ("position", "velocity", "pressure")


# ----------------------------------------------------------------------------------------------
# machine load


def load_average() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


# ----------------------------------------------------------------------------------------------
# the runs


def _graphs() -> int:
    return int(counters["stats"]["unique_graphs"])


def start_time_step(scene) -> float:
    """The scene's time-step limit with the fluid at rest [s] (reference speed, viscosity, body force)."""
    kernel = scene.kernel
    return time_step_limits(smoothing_length=kernel.smoothing_length, max_speed=0.0,
                            reference_speed=scene.reference_speed, viscosity=scene.physics.viscosity,
                            max_body_acceleration=scene.max_body_acceleration, cfl=scene.solver.cfl).dt


class Workload:
    """One scene in one dtype: the start state, dt, and the Verlet-list settings of ``simulate``.

    Also ``benchmarks/scaling.py``'s workload (a dam break or a Taylor–Green box at any size).
    """

    def __init__(self, config, dtype: torch.dtype, steps: int, rebuild_every: int, integrator: str):
        self.scene = build_scene(config)
        self.state = self.scene.state.to(dtype=dtype)
        self.steps = steps
        self.rebuild_every = rebuild_every
        self.support = self.scene.kernel.support_radius
        self.skin = self.scene.solver.skin_ratio * self.support
        self.dt = start_time_step(self.scene)
        self.integrator = integrator_from_name(integrator, build_step(self.scene))

    @property
    def num_particles(self) -> int:
        return self.state.num_particles

    def verlet(self, state):
        """The state in cell order and its Verlet list (as ``simulate`` rebuilds it)."""
        domain = self.scene.domain
        state = state.permute(cell_order(state.position, cell_size=self.support + self.skin, domain=domain))
        return state, build_verlet_list(state.position, cutoff=self.support, skin=self.skin, domain=domain)

    def run(self, stepper, within: bool = True, steps: int | None = None):
        """Seconds spent in the steps (compaction ``within`` included), the end state, the pair
        counts seen, and the seconds spent in the rebuilds (``steps`` defaults to ``self.steps``).
        ``self.within_seconds`` is then the part of the first spent in ``within``.

        ``within``: as ``simulate``, pass each step only the list's pairs closer than the support plus
        twice the step's largest displacement (``VerletList.within``); else the whole skin list.
        """
        state, seconds, rebuild_seconds, counts, verlet = self.state, 0.0, 0.0, [], None
        self.within_seconds = 0.0
        max_speed = float(state.velocity.norm(dim=1).max())
        with torch.no_grad():
            for k in range(self.steps if steps is None else steps):
                if k % self.rebuild_every == 0:
                    started = time.perf_counter()
                    state, verlet = self.verlet(state)
                    rebuild_seconds += time.perf_counter() - started
                margin = 1.5 * self.dt * max_speed
                started = time.perf_counter()
                pairs = verlet.within(state.position, self.support + 2.0 * margin) if within else verlet.pairs
                self.within_seconds += time.perf_counter() - started
                state = stepper(state, pairs, self.dt).state
                seconds += time.perf_counter() - started
                counts.append(pairs.num_pairs)
                max_speed = float(state.velocity[state.is_fluid].norm(dim=1).max())
        return seconds, state.in_id_order(), counts, rebuild_seconds


def relative_difference(a, b) -> float:
    return max(float((getattr(a, f) - getattr(b, f)).abs().max()) / max(float(getattr(b, f).abs().max()), 1e-300)
               for f in FIELDS)


def measure(resolution: int, dtype: torch.dtype, args) -> dict:
    torch._dynamo.reset()
    work = Workload(DamBreakConfig(resolution=resolution), dtype, args.steps_small if resolution == args.small else args.steps_large,
                    args.rebuild_every, args.integrator)
    n = work.num_particles
    print(f"\n== dam break, resolution {resolution}: N = {n}, {str(dtype).replace('torch.', '')}, "
          f"{work.steps} steps of dt = {work.dt:.3g} s, rebuild every {work.rebuild_every}; "
          f"1-min load {load_average():.2f}", flush=True)
    steppers = {"eager": work.integrator,
                "compiled, dynamic E": CompiledStep(work.integrator, pairs="dynamic"),
                "compiled, padded": CompiledStep(work.integrator, pairs="padded")}
    # One eager step for the baseline of the compile time, then each compiled stepper's first call.
    state, verlet = work.verlet(work.state)
    pairs = verlet.within(state.position, work.support)
    compile_s = {"eager": 0.0}
    with torch.no_grad():
        work.integrator(state, pairs, work.dt)
        started = time.perf_counter()
        work.integrator(state, pairs, work.dt)
        eager_step = time.perf_counter() - started
        for name in ("compiled, dynamic E", "compiled, padded"):
            started = time.perf_counter()
            steppers[name](state, pairs, work.dt)
            compile_s[name] = time.perf_counter() - started - eager_step
            print(f"   {name}: first call {compile_s[name] + eager_step:.1f} s", flush=True)
    keys = [f"{name} [{mode}]" for name, mode in METHODS]
    for name, mode in METHODS:  # warm-up runs: every pair count (and padded capacity) seen once
        work.run(steppers[name], within=mode == "within")
    graphs_after_warmup = _graphs()
    samples: dict[str, list[float]] = {key: [] for key in keys}
    ends, counts = {}, {}
    with ForeignLoad() as foreign:
        for _ in range(args.repeats):
            for key, (name, mode) in zip(keys, METHODS):
                seconds, end, counts[key], _ = work.run(steppers[name], within=mode == "within")
                samples[key].append(seconds / (work.steps * n) * 1e6)
                ends.setdefault(key, end)
    recompiles = _graphs() - graphs_after_warmup
    rows = []
    for key, (name, mode) in zip(keys, METHODS):
        median = statistics.median(samples[key])
        baseline = f"eager [{mode}]"
        stats = getattr(steppers[name], "stats", None)
        rows.append({
            "resolution": resolution, "num_particles": n, "dtype": str(dtype).replace("torch.", ""),
            "method": name, "pairs": mode, "us_per_particle_step": median, "min_us": min(samples[key]),
            "samples_us": samples[key], "speedup": statistics.median(samples[baseline]) / median,
            "speedup_vs_eager_within": statistics.median(samples["eager [within]"]) / median,
            "compile_s": compile_s[name], "recompiles_in_timed_runs": recompiles if name != "eager" else 0,
            "capacity": getattr(stats, "capacity", None), "overflows": getattr(stats, "overflows", None),
            "max_rel_diff_vs_eager": relative_difference(ends[key], ends[baseline]),
            "pairs_min": min(counts[key]), "pairs_max": max(counts[key]), "foreign_load": foreign.value,
        })
        print(f"   {key:30s} {median:8.3f} µs/particle-step (min {min(samples[key]):.3f}) "
              f"x{rows[-1]['speedup']:.2f}  diff {rows[-1]['max_rel_diff_vs_eager']:.1e}  "
              f"E {rows[-1]['pairs_min']}..{rows[-1]['pairs_max']}", flush=True)
    print(f"   graphs compiled during the timed runs: {recompiles}; other processes used {foreign.value:.2f} cores",
          flush=True)
    return {"rows": rows, "dt": work.dt, "steps": work.steps, "rebuild_every": work.rebuild_every}


# ----------------------------------------------------------------------------------------------
# output


def machine_info(threads: int) -> dict:
    cpu = cpu_model()
    return {"date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "cpu": cpu,
            "cpu_count": os.cpu_count(), "threads": threads, "python": platform.python_version(),
            "torch": torch.__version__, "platform": platform.platform()}


def markdown(results: list[dict], info: dict, load_start: float, args) -> str:
    lines = [
        f"{info['date']} · {info['cpu']} · {info['threads']} thread(s) · torch {info['torch']} · "
        f"Python {info['python']}",
        "",
        f"2D dam break from rest, {args.integrator}, fixed dt, Verlet list (skin 0.4 of the support, cell "
        f"order) rebuilt every {args.rebuild_every} steps. Pairs: `within` = what `simulate` passes, the list "
        "compacted every step to the pairs that can reach the support (`VerletList.within`, timed with the step); "
        "`skin` = the whole list. Median of "
        f"{args.repeats} alternating runs; speed-up against eager on the same pairs. Compile = first call less "
        f"one eager step, {'warm' if args.warm_cache else 'fresh'} inductor cache (its one-time start-up, "
        f"{info['inductor_startup_s']:.1f} s, not included). Recompiles = graphs compiled during the timed runs "
        "(E changes every step with `within`). Diff = max |compiled - eager| / max |eager| over x, u, p at "
        "the end.",
        "",
        "| N | dtype | steps | pairs | method | µs/particle-step | speed-up | compile s | recompiles | "
        "pair capacity | diff |",
        "|---:|---|---:|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for res in results:
        for r in res["rows"]:
            head = (f"| {r['num_particles']} | {r['dtype']} | {res['steps']} | {r['pairs']} | {r['method']} | "
                    f"{r['us_per_particle_step']:.3f} | {r['speedup']:.2f}x |")
            if r["method"] == "eager":
                lines.append(head + " – | – | – | – |")
                continue
            capacity = "–" if r["capacity"] is None else f"{r['capacity']} (E ≤ {r['pairs_max']})"
            lines.append(head + f" {r['compile_s']:.1f} | {r['recompiles_in_timed_runs']} | {capacity} | "
                                f"{r['max_rel_diff_vs_eager']:.1e} |")
    foreign = ", ".join(f"N={res['rows'][0]['num_particles']} {res['rows'][0]['dtype']}: "
                        f"{res['rows'][0]['foreign_load']:.2f}" for res in results)
    busy = load_start > 0.5 * (os.cpu_count() or 1) or any(res["rows"][0]["foreign_load"] > 0.5 for res in results)
    lines += ["", f"1-min load average at start: {load_start:.2f} on {info['cpu_count']} cores. Cores used by other "
              f"processes while timing: {foreign}."]
    if busy:
        lines.append("**The machine was shared with other jobs during this run**: the times are upper bounds and "
                     "the speed-ups approximate; compile times suffer most.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="~2k particles, float64, fewer steps")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--rebuild-every", type=int, default=10)
    parser.add_argument("--integrator", default="symplectic-euler", choices=("symplectic-euler", "rk2", "rk4"))
    parser.add_argument("--warm-cache", action="store_true", help="keep the user's inductor cache")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args(argv)
    args.small, args.large = 24, 92  # 1989 and 20084 particles
    args.steps_small, args.steps_large = (40, 20) if args.quick else (100, 30)
    if args.repeats is None:
        args.repeats = 3 if args.quick else 5
    load_start = load_average()
    print(f"1-min load average at start: {load_start:.2f} on {os.cpu_count()} cores", flush=True)
    if load_start > 0.5 * (os.cpu_count() or 1):
        print("WARNING: the machine is busy; timings will be noisy (upper bounds)", flush=True)
    torch.set_num_threads(args.threads)
    cache = None
    if not args.warm_cache:
        cache = tempfile.TemporaryDirectory(prefix="torchsph-inductor-")
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache.name
    cases = [(args.small, torch.float64)] if args.quick else [
        (args.small, torch.float32), (args.small, torch.float64), (args.large, torch.float32),
        (args.large, torch.float64)]
    info = machine_info(args.threads)
    try:
        # Inductor's one-time start-up (imports, compiler checks, worker pool) on a trivial graph, so
        # that the first scene's compile time is its own.
        started = time.perf_counter()
        torch.compile(lambda x: (x * 2.0).sin().sum())(torch.ones(16, dtype=torch.float64))
        startup_s = time.perf_counter() - started
        print(f"inductor start-up (trivial graph): {startup_s:.1f} s", flush=True)
        results = [measure(res, dtype, args) for res, dtype in cases]
    finally:
        if cache is not None:
            cache.cleanup()
    info["inductor_startup_s"] = startup_s
    table = markdown(results, info, load_start, args)
    print("\n" + table)
    args.out.mkdir(parents=True, exist_ok=True)
    name = "compile_quick" if args.quick else "compile"
    payload = {"machine": info, "load_start": load_start, "integrator": args.integrator, "threads": args.threads,
               "repeats": args.repeats, "rebuild_every": args.rebuild_every, "warm_cache": args.warm_cache,
               "results": results}
    atomic_write_text(args.out / f"{name}.json", json.dumps(payload, indent=1))
    atomic_write_text(args.out / f"{name}.md", table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
