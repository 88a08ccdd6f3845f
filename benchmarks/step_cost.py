#!/usr/bin/env python
"""The per-step fixed cost of the default dam break as users run it (issue 27, target 2).

    .venv/bin/python benchmarks/step_cost.py            # resolutions 25, 50 and 100, 2 threads
    .venv/bin/python benchmarks/step_cost.py --quick    # resolution 25 only, fewer steps

Each run is ``torchsph.simulate`` on the default ``DamBreakConfig`` (float64, particle walls,
symplectic Euler, adaptive dt) at the given resolution: the loop with its neighbour-list reuse,
its per-step compaction, its guards and its frames, from the scene's start, for a fixed number of
steps after a warm-up run. Times are wall seconds of the whole loop divided by the steps taken
(ms per step) and by steps x all particles, walls included (µs per particle-step). Methods,
alternated within each repeat (medians over the repeats):

* ``eager``: the default (``simulate(scene)``);
* ``eager, wall-wall pairs kept``: the same loop with a step that declares it reads the pairs
  between two wall particles (``EISPHStep.reads_wall_pairs``), so the list keeps them, as before
  they were left out: the difference is what leaving them out saves;
* ``compiled``: ``simulate(scene, compile=True)`` (``torchsph.compile_step``), its compile paid in
  the warm-up run, not timed.

Load-independent counts beside the times: pairs handed to the step per step, and (resolution 25)
torch operators per step (``torch.profiler``, views excluded) in one extra run of each method.
The compile cost is measured in fresh subprocesses: the seconds to the first step of a
``simulate(compile=True)`` with an empty inductor cache, then again in a second process that finds
the first one's cache (``TORCHINDUCTOR_CACHE_DIR``), as a second run of the same scene does.

Writes ``benchmarks/results/step_cost.{json,md}`` (``step_cost_quick.*`` with ``--quick``), atomically.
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

import torch
from neighbours import ForeignLoad, cpu_model  # the same /proc measurements as the neighbour benchmark

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from torchsph.cases import build_scene  # noqa: E402
from torchsph.cases.dam_break import DamBreakConfig  # noqa: E402
from torchsph.eisph.step import EISPHStep  # noqa: E402
from torchsph.integrate.compile import compile_step  # noqa: E402
from torchsph.integrate.integrators import integrator_from_name  # noqa: E402
from torchsph.integrate.loop import simulate  # noqa: E402
from torchsph.integrate.setup import build_step  # noqa: E402
from torchsph.trajectory import RunStats  # noqa: E402
from torchsph.trajectory.atomic import atomic_write_text  # noqa: E402

METHODS = ("eager", "eager, wall-wall pairs kept", "compiled")
#: the issue's targets: ms per step at resolution 25, µs per particle-step at 100
TARGET_MS_25 = 1.5
TARGET_US_100 = 0.6
#: aten operators that only make views or allocate, left out of the operator count
_VIEWS = {"aten::view", "aten::as_strided", "aten::slice", "aten::select", "aten::unsqueeze", "aten::expand",
          "aten::view_as_complex", "aten::view_as_real", "aten::alias", "aten::empty", "aten::empty_strided",
          "aten::resize_", "aten::reshape", "aten::_reshape_alias", "aten::lift_fresh", "aten::detach",
          "aten::t", "aten::transpose", "aten::squeeze", "aten::unbind", "aten::_unsafe_view",
          "aten::result_type", "aten::empty_like"}


class _StepReadingWallPairs(EISPHStep):
    """The default step, declaring that it reads wall-wall pairs (the loop then keeps them)."""

    @property
    def reads_wall_pairs(self) -> bool:
        return True


def load_average() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


class Method:
    """One way of running the scene: the integrator ``simulate`` gets, and the pairs it handed on."""

    def __init__(self, name: str, scene) -> None:
        self.name = name
        step = build_step(scene)
        if name == "eager, wall-wall pairs kept":
            step = _StepReadingWallPairs(step.config, step.kernel, step.body_force)
        integrator = integrator_from_name(scene.solver.integrator, step)
        self.integrator = compile_step(integrator) if name == "compiled" else integrator
        self.pairs_seen: list[int] = []
        # On the outermost module: a compiled step's hook then runs outside the compiled region.
        self.integrator.register_forward_pre_hook(lambda module, args: self.pairs_seen.append(args[1].num_pairs))

    def run(self, scene, steps: int) -> tuple[float, int]:
        """Wall seconds of ``steps`` steps of the loop, and the steps taken."""
        stats = RunStats()
        started = time.perf_counter()
        for _ in simulate(scene, integrator=self.integrator, max_steps=steps, progress=False, stats=stats):
            pass
        return time.perf_counter() - started, stats.steps


def operators_per_step(method: Method, scene, steps: int) -> float:
    from torch.profiler import profile

    with profile() as prof:
        method.run(scene, steps)
    return sum(k.count for k in prof.key_averages() if k.key.startswith("aten::") and k.key not in _VIEWS) / steps


def measure(resolution: int, args) -> dict:
    scene = build_scene(DamBreakConfig(resolution=resolution))
    n = scene.state.num_particles
    steps = args.steps[resolution]
    print(f"\n== dam break, resolution {resolution}: N = {n} ({int(scene.state.is_fluid.sum())} fluid), "
          f"{scene.state.position.dtype}, {steps} steps per run; 1-min load {load_average():.2f}", flush=True)
    methods = {name: Method(name, scene) for name in METHODS if name != "compiled" or not args.no_compile}
    for method in methods.values():  # warm-up: the compile, the allocator, the caches
        started = time.perf_counter()
        method.run(scene, args.warmup)
        print(f"   warm-up {method.name}: {time.perf_counter() - started:.1f} s", flush=True)
    samples: dict[str, list[float]] = {name: [] for name in methods}
    with ForeignLoad() as foreign:
        for _ in range(args.repeats):
            for name, method in methods.items():
                method.pairs_seen.clear()
                seconds, taken = method.run(scene, steps)
                samples[name].append(seconds / taken)
    rows = []
    for name, method in methods.items():
        pairs = method.pairs_seen
        ops = operators_per_step(method, scene, args.op_steps) if resolution == min(args.resolutions) else None
        median = statistics.median(samples[name])
        rows.append({"resolution": resolution, "num_particles": n, "method": name, "steps": steps,
                     "ms_per_step": median * 1e3, "min_ms_per_step": min(samples[name]) * 1e3,
                     "us_per_particle_step": median / n * 1e6, "samples_s_per_step": samples[name],
                     "pairs_per_step": statistics.mean(pairs) if pairs else None,
                     "operators_per_step": ops, "foreign_load": foreign.value})
        print(f"   {name:30s} {median * 1e3:8.3f} ms/step (min {min(samples[name]) * 1e3:.3f})  "
              f"{median / n * 1e6:.3f} µs/particle-step  pairs/step {rows[-1]['pairs_per_step']:.0f}"
              + (f"  ops/step {ops:.0f}" if ops is not None else ""), flush=True)
    print(f"   other processes used {foreign.value:.2f} cores", flush=True)
    return {"resolution": resolution, "num_particles": n, "rows": rows}


_WARMUP_SCRIPT = """
import sys, time, torch
sys.path.insert(0, {root!r})
torch.set_num_threads({threads})
started = time.perf_counter()
from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.integrate.loop import simulate
scene = build_scene(DamBreakConfig(resolution={resolution}))
for frame in simulate(scene, max_steps=1, compile=True, progress=False):
    pass
print(time.perf_counter() - started)
"""


def compile_warmup(resolution: int, threads: int) -> dict:
    """Seconds from a fresh process's start to its first compiled step: with an empty inductor
    cache, then in a second process with the first one's cache."""
    script = _WARMUP_SCRIPT.format(root=str(ROOT), threads=threads, resolution=resolution)
    out = {}
    with tempfile.TemporaryDirectory(prefix="torchsph-inductor-") as cache:
        env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=cache)
        for key in ("cold_s", "warm_s"):
            done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
            out[key] = float(done.stdout.strip().splitlines()[-1])
            print(f"   compiled, first step in a fresh process ({key[:-2]} cache): {out[key]:.1f} s", flush=True)
    return out


def machine_info(threads: int) -> dict:
    return {"date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "cpu": cpu_model(),
            "cpu_count": os.cpu_count(), "threads": threads, "python": platform.python_version(),
            "torch": torch.__version__, "platform": platform.platform()}


def markdown(results: list[dict], warmup: dict | None, info: dict, load_start: float, args) -> str:
    lines = [
        f"{info['date']} · {info['cpu']} · {info['threads']} thread(s) · torch {info['torch']} · "
        f"Python {info['python']}",
        "",
        "`torchsph.simulate` on the default dam break (`DamBreakConfig`: float64, particle walls, symplectic "
        "Euler, adaptive dt) from its start, the whole loop timed (neighbour-list reuse and per-step "
        f"compaction, guards, frames) after a warm-up run; medians of {args.repeats} alternated runs. "
        "µs per particle-step counts every particle, walls included. \"wall-wall pairs kept\": the same "
        "loop with the pairs between two wall particles left in the list (what leaving them out saves). "
        "Compiled: its compile paid in the warm-up run. Operators: aten operators per step (views "
        "excluded), one profiled run.",
        "",
        f"Targets: ≤ {TARGET_MS_25} ms per step at resolution 25, ≤ {TARGET_US_100} µs per particle-step at 100.",
        "",
        "| resolution | N | method | steps | ms/step | µs/particle-step | pairs/step | operators/step |",
        "|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    for res in results:
        for r in res["rows"]:
            ops = "–" if r["operators_per_step"] is None else f"{r['operators_per_step']:.0f}"
            lines.append(f"| {r['resolution']} | {r['num_particles']} | {r['method']} | {r['steps']} | "
                         f"{r['ms_per_step']:.3f} | {r['us_per_particle_step']:.3f} | {r['pairs_per_step']:.0f} | "
                         f"{ops} |")
    if warmup is not None:
        lines += ["", f"Compiled, from a fresh process's start to its first step at resolution "
                      f"{min(args.resolutions)}: {warmup['cold_s']:.1f} s with an empty inductor cache, "
                      f"{warmup['warm_s']:.1f} s in a second process with the first one's cache."]
    foreign = ", ".join(f"resolution {res['resolution']}: {res['rows'][0]['foreign_load']:.2f}" for res in results)
    busy = load_start > 0.5 * (os.cpu_count() or 1) or any(res["rows"][0]["foreign_load"] > 0.5 for res in results)
    lines += ["", f"1-min load average at start: {load_start:.2f} on {info['cpu_count']} cores. Cores used by other "
              f"processes while timing: {foreign}."]
    if busy:
        lines.append("**The machine was shared with other jobs during this run**: the times are upper bounds; "
                     "the pair and operator counts do not depend on the load.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="resolution 25 only, fewer steps and repeats")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--no-compile", action="store_true", help="leave out the compiled runs")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args(argv)
    args.resolutions = (25,) if args.quick else (25, 50, 100)
    args.steps = {25: 100, 50: 40, 100: 15} if args.quick else {25: 300, 50: 100, 100: 40}
    args.warmup = 10 if args.quick else 20
    args.op_steps = 30 if args.quick else 100
    if args.repeats is None:
        args.repeats = 3 if args.quick else 5
    load_start = load_average()
    print(f"1-min load average at start: {load_start:.2f} on {os.cpu_count()} cores", flush=True)
    torch.set_num_threads(args.threads)
    info = machine_info(args.threads)
    results = [measure(res, args) for res in args.resolutions]
    warmup = None if args.no_compile else compile_warmup(min(args.resolutions), args.threads)
    table = markdown(results, warmup, info, load_start, args)
    print("\n" + table)
    args.out.mkdir(parents=True, exist_ok=True)
    name = "step_cost_quick" if args.quick else "step_cost"
    payload = {"machine": info, "load_start": load_start, "threads": args.threads, "repeats": args.repeats,
               "results": results, "compile_warmup": warmup}
    atomic_write_text(args.out / f"{name}.json", json.dumps(payload, indent=1))
    atomic_write_text(args.out / f"{name}.md", table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
