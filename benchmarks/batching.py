#!/usr/bin/env python
"""B independent small scenes in one batched call against the same scenes run one after another.

    .venv/bin/python benchmarks/batching.py            # B = 16 Taylor-Green scenes of 16 x 16, 50 steps
    .venv/bin/python benchmarks/batching.py --quick    # 4 scenes, 10 steps

Both paths search pairs every step and run the same integrator with the same fixed dt; repeats
alternate (batched, sequential, batched, ...) and the table quotes medians. Writes
``benchmarks/results/batching.{json,md}`` (``batching_quick.*`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from torchsph.cases import build_scene  # noqa: E402
from torchsph.cases.taylor_green import TaylorGreenConfig  # noqa: E402
from torchsph.integrate.batch import run_batched  # noqa: E402
from torchsph.integrate.integrators import integrator_from_name  # noqa: E402
from torchsph.integrate.setup import build_step  # noqa: E402
from torchsph.trajectory.atomic import atomic_write_text  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    scenes, steps, repeats, resolution = (4, 10, 3, 16) if args.quick else (16, 50, 5, 16)
    scene = build_scene(TaylorGreenConfig(resolution=resolution))
    g = torch.Generator().manual_seed(0)
    states = []
    for _ in range(scenes):  # differently jittered copies
        noise = 0.1 * scene.particle_spacing * (torch.rand(scene.state.position.shape, generator=g,
                                                           dtype=scene.state.position.dtype) - 0.5)
        states.append(scene.state.replace(position=scene.domain.wrap(scene.state.position + noise)))
    integrator = integrator_from_name(scene.solver.integrator, build_step(scene))
    cutoff = scene.kernel.support_radius
    dt = 0.1 * scene.kernel.smoothing_length / scene.reference_speed

    def batched() -> None:
        run_batched(integrator, states, num_steps=steps, dt=dt, cutoff=cutoff, domain=scene.domain)

    def sequential() -> None:
        for s in states:
            run_batched(integrator, [s], num_steps=steps, dt=dt, cutoff=cutoff, domain=scene.domain)

    load = os.getloadavg()[0]
    batched(), sequential()  # warm-up
    times: dict[str, list[float]] = {"batched": [], "sequential": []}
    for _ in range(repeats):
        for name, fn in (("batched", batched), ("sequential", sequential)):
            started = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - started)
    particle_steps = sum(s.num_particles for s in states) * steps
    rows = [{"method": name, "scenes": scenes, "particles_per_scene": states[0].num_particles, "steps": steps,
             "median_s": statistics.median(t), "particle_steps_per_s": particle_steps / statistics.median(t)}
            for name, t in times.items()]
    speedup = rows[1]["median_s"] / rows[0]["median_s"]
    machine = f"{platform.processor() or platform.machine()}, {args.threads} thread(s), torch {torch.__version__}"
    lines = [f"B = {scenes} Taylor–Green scenes of {resolution} x {resolution}, {steps} steps of "
             f"{scene.solver.integrator}, pairs searched every step; {machine}; 1-min load at start {load:.2f}.", "",
             "| method | median s | particle-steps/s |", "|---|---:|---:|"]
    lines += [f"| {r['method']} | {r['median_s']:.3f} | {r['particle_steps_per_s']:.3g} |" for r in rows]
    lines += ["", f"Batched is {speedup:.2f}x faster than sequential."]
    table = "\n".join(lines)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    name = "batching_quick" if args.quick else "batching"
    atomic_write_text(args.out / f"{name}.json", json.dumps({"machine": machine, "load": load, "rows": rows,
                                                        "speedup": speedup}, indent=1))
    atomic_write_text(args.out / f"{name}.md", table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
