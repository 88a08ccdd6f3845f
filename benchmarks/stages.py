"""Per-stage time of the EISPH step: a scene pays only for what it uses.

Times each stage submodule of ``EISPHStep`` (walls, non-pressure, learned acceleration, map
boundaries, pressure, pressure gradient) with forward pre/post hooks, and the whole step, over the
same steps of several scenes: the rest of the step (pair geometry at the current positions,
divergences, shifting, the position update) is the difference. The pairs are those ``simulate``
hands the step (the Verlet list's pairs within reach during the step); one row shows the whole skin
list for comparison. A stage a scene does not use is not called
(its cell says "—"): no wall pass without walls, no viscous pass without viscosity (ν = 0 and no
artificial viscosity), no hook without a hook, no map pass without maps, no periodic minimum image
without periodic axes (the pair geometry of the periodic case includes it).

    .venv/bin/python benchmarks/stages.py            # writes benchmarks/results/stages.{md,json}
    .venv/bin/python benchmarks/stages.py --steps 20 --repeats 3
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import nn

from torchsph.cases import build_scene
from torchsph.cases.dam_break import DamBreakConfig
from torchsph.cases.hydrostatic import HydrostaticConfig
from torchsph.cases.taylor_green import TaylorGreenConfig
from torchsph.integrate.integrators import integrator_from_name
from torchsph.integrate.setup import build_step
from torchsph.trajectory.atomic import atomic_write_text
from torchsph.neighbours.verlet import build_verlet_list

STAGES = ("walls", "non_pressure", "learned_acceleration", "map_boundaries", "pressure", "pressure_gradient")


class ZeroCorrection(nn.Module):
    """A learned-acceleration stand-in of typical cost: one linear layer on the velocity."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(dim, dim).double()

    def forward(self, state, pairs):
        return 0.0 * self.linear(state.velocity.to(torch.float64)).to(state.velocity)


def _inviscid(cfg):
    return dataclasses.replace(cfg, viscosity=0.0, solver=dataclasses.replace(cfg.solver, artificial_viscosity=0.0))


def _sweeps(cfg, sweeps: int):
    return dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, pressure_sweeps=sweeps))


def cases() -> list[tuple[str, object, bool, bool]]:
    """(label, config, with a learned hook, pairs compacted to the support as ``simulate`` does)."""
    return [
        ("dam break 25 (walls, viscosity)", DamBreakConfig(), False, True),
        ("dam break 25, whole skin list", DamBreakConfig(), False, False),
        ("dam break 25, nu = 0, alpha = 0", _inviscid(DamBreakConfig()), False, True),
        ("dam break 25, 4 pressure sweeps", _sweeps(DamBreakConfig(), 4), False, True),
        ("dam break 25, 8 pressure sweeps", _sweeps(DamBreakConfig(), 8), False, True),
        ("dam break 25 + learned hook", DamBreakConfig(), True, True),
        ("dam break 25, density map walls", DamBreakConfig(walls="density-map"), False, True),
        ("hydrostatic 40 (walls)", HydrostaticConfig(), False, True),
        ("taylor-green 50 (periodic, no walls, shifting)", TaylorGreenConfig(resolution=50), False, True),
    ]


def time_case(config, hook: bool, steps: int, compact: bool = True) -> dict:
    scene = build_scene(config)
    step = build_step(scene).replace(learned_acceleration=ZeroCorrection(scene.state.dim)) if hook else build_step(scene)
    integrator = integrator_from_name("symplectic-euler", step)
    support = step.support_radius
    verlet = build_verlet_list(scene.state.position, cutoff=support, skin=0.4 * support, domain=scene.domain)
    spent = {name: 0.0 for name in STAGES}
    calls = {name: 0 for name in STAGES}
    handles = []
    for name in STAGES:
        module = getattr(step, name, None)
        if module is None:
            continue
        started: list[float] = []
        handles.append(module.register_forward_pre_hook(lambda m, i, s=started: s.append(time.perf_counter())))

        def done(m, i, o, s=started, n=name):
            spent[n] += time.perf_counter() - s.pop()
            calls[n] += 1

        handles.append(module.register_forward_hook(done))
    dt = 0.1 * scene.particle_spacing * 1.3 / scene.reference_speed
    state = scene.state
    # simulate() hands the step the list's pairs within support + 2 x the step's displacement.
    pairs = verlet.within(state.position, support + 3.0 * dt * scene.reference_speed) if compact else verlet.pairs
    with torch.no_grad():
        integrator(state, pairs, dt)  # warm-up
        for name in STAGES:
            spent[name], calls[name] = 0.0, 0
        total = time.perf_counter()
        for _ in range(steps):
            state = integrator(state, pairs, dt).state
        total = time.perf_counter() - total
    for h in handles:
        h.remove()
    n = scene.state.num_particles
    per = {name: (spent[name] / steps * 1e3 if calls[name] else None) for name in STAGES}
    staged = sum(v for v in per.values() if v is not None)
    return {"particles": n, "pairs_per_particle": pairs.num_pairs / n, "step_ms": total / steps * 1e3,
            "stages_ms": per, "other_ms": total / steps * 1e3 - staged,
            "us_per_particle_step": total / steps / n * 1e6}


def _table(rows: list[dict]) -> str:
    head = "| scene | N | pairs/particle | " + " | ".join(STAGES) + " | other | step ms | µs/particle-step |"
    lines = [head, "|" + "---|" * (len(STAGES) + 6)]
    for r in rows:
        cells = ["—" if r["stages_ms"][s] is None else f"{r['stages_ms'][s]:.2f}" for s in STAGES]
        lines.append(f"| {r['case']} | {r['particles']} | {r['pairs_per_particle']:.1f} | " + " | ".join(cells)
                     + f" | {r['other_ms']:.2f} | {r['step_ms']:.2f} | {r['us_per_particle_step']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3, help="rounds over all scenes; medians are quoted")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    load = os.getloadavg()[0]
    if load > 0.5:
        print(f"warning: load average {load:.2f}: timings are unreliable", file=sys.stderr)
    runs: dict[str, list[dict]] = {}
    for _ in range(args.repeats):  # rounds alternate the scenes, so a busy moment hits all of them
        for label, config, hook, compact in cases():
            runs.setdefault(label, []).append(time_case(config, hook, args.steps, compact))
    rows = []
    for label, results in runs.items():
        median = lambda key: statistics.median(r[key] for r in results)  # noqa: E731
        stages = {s: (None if results[0]["stages_ms"][s] is None
                      else statistics.median(r["stages_ms"][s] for r in results)) for s in STAGES}
        rows.append({"case": label, "particles": results[0]["particles"],
                     "pairs_per_particle": results[0]["pairs_per_particle"], "step_ms": median("step_ms"),
                     "stages_ms": stages, "other_ms": median("other_ms"),
                     "us_per_particle_step": median("us_per_particle_step")})
    header = (f"{time.strftime('%Y-%m-%d')} · {platform.machine()} · {torch.get_num_threads()} thread(s) · torch "
              f"{torch.__version__} · float64 · symplectic Euler, {args.steps} steps × {args.repeats} rounds "
              f"(medians), fixed pair list · 1-min load at start {load:.2f}\n\nms per step; \"—\": the stage is "
              f"not called for this scene.\n")
    text = header + "\n" + _table(rows) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    for suffix, body in ((".md", text), (".json", json.dumps({"rows": rows, "load": load}, indent=1))):
        atomic_write_text(args.out / f"stages{suffix}", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
