"""Peak memory and time of backpropagation through T EISPH steps, with and without checkpointing.

A 2D dam break of about 2 000 particles (``DamBreakConfig(resolution=24)``: 1 152 fluid, 837 wall
particles, float64, pairs rebuilt every step, symplectic Euler at the scene's CFL time step). The
loss is a sum of squares of the final fluid positions and velocities; gradients are taken with
respect to the initial positions, the initial velocities and the viscosity (a ``PhysicalParameters``
tensor). For every T in 1, 10, 100, 1000 it runs

* ``plain``: ``rollout(...)`` with the whole graph kept;
* ``checkpoint``: ``rollout(..., checkpoint_every=round(√T))`` (segments run without a graph and
  recomputed during backward; ``torchsph.learning.rollout``);

each in a fresh subprocess (one thread), and reports the wall time of forward + backward and the
peak resident memory above the resident memory just before the rollout (``VmHWM`` after resetting
it through ``/proc/self/clear_refs``; Linux only). CPU torch has no allocator statistics, so this
is process memory: it includes allocator slack, which is what a user runs out of. The gradients of
both modes are compared (max abs difference; target 1e-10 in float64).

A ``plain`` run whose projected memory (from the T = 10 and T = 100 slopes) exceeds
``--max-memory-gb`` or whose projected time exceeds ``--max-seconds`` is not run; its row is
extrapolated linearly and marked ``extrapolated``.

Writes ``benchmarks/results/gradients.{json,md}`` (``gradients_quick.*`` with ``--quick``, which
uses T = 1, 4, 16 and takes well under a minute).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/gradients.py --quick
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/gradients.py          # several minutes
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from torchsph.integrate.setup import build_step
from torchsph.trajectory.atomic import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
FULL_STEPS = (1, 10, 100, 1000)
QUICK_STEPS = (1, 4, 16)
RESOLUTION = 24


def _memory_kib() -> tuple[int, int]:
    """``(VmHWM, VmRSS)`` of this process [KiB]."""
    status = Path("/proc/self/status").read_text()
    return (int(re.search(r"VmHWM:\s+(\d+)", status).group(1)), int(re.search(r"VmRSS:\s+(\d+)", status).group(1)))


def _reset_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def worker(num_steps: int, checkpoint_every: int | None, out: Path) -> None:
    """One measurement in this process; writes gradients and numbers to ``out``."""
    from torch.utils.checkpoint import checkpoint

    from torchsph.integrate.timestep import time_step_limits
    from torchsph.learning import PhysicalParameters, rollout
    from torchsph.cases.dam_break import DamBreakConfig
    from torchsph.cases import build_scene

    torch.set_num_threads(1)
    scene = build_scene(DamBreakConfig(resolution=RESOLUTION))
    kernel = scene.kernel
    dt = time_step_limits(smoothing_length=kernel.smoothing_length, max_speed=0.0,
                          reference_speed=scene.reference_speed, viscosity=scene.physics.viscosity,
                          max_body_acceleration=scene.max_body_acceleration, cfl=scene.solver.cfl).dt
    viscosity = torch.tensor(scene.physics.viscosity, dtype=torch.float64, requires_grad=True)
    step = build_step(scene).replace(physical_parameters=PhysicalParameters(viscosity=viscosity))
    state = scene.state
    fluid = state.is_fluid

    def run(steps: int, every: int | None):
        position = state.position.clone().requires_grad_()
        velocity = state.velocity.clone().requires_grad_()
        end = rollout(step, state.replace(position=position, velocity=velocity), steps, dt=dt,
                      checkpoint_every=every).state
        loss = (end.position[fluid] / scene.particle_spacing).square().sum() \
            + (end.velocity[fluid] / scene.reference_speed).square().sum()
        return torch.autograd.grad(loss, (position, velocity, viscosity))

    # Warm-up: allocator, first pair search, checkpoint's lazy imports.
    run(1, None)
    checkpoint(lambda x: x * 2.0, torch.ones(2, requires_grad=True), use_reentrant=False).sum().backward()
    reset = _reset_peak()
    _, before = _memory_kib()
    started = time.perf_counter()
    grads = run(num_steps, checkpoint_every)
    seconds = time.perf_counter() - started
    peak, _ = _memory_kib()
    torch.save({"grads": [g.detach() for g in grads], "seconds": seconds,
                "peak_above_start_mib": (peak - before) / 1024, "peak_reset": reset,
                "num_particles": state.num_particles, "num_fluid": int(fluid.sum()), "dt": dt}, out)


def measure(num_steps: int, checkpoint_every: int | None, tmp: Path) -> dict:
    out = tmp / f"T{num_steps}_k{checkpoint_every}.pt"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    subprocess.run([sys.executable, __file__, "--worker", str(num_steps), str(checkpoint_every or 0), str(out)],
                   check=True, env=env)
    return torch.load(out)


def _row(num_steps: int, mode: str, k: int | None, data: dict | None, *, extrapolated: bool = False,
         seconds: float | None = None, memory: float | None = None) -> dict:
    return {"steps": num_steps, "mode": mode, "checkpoint_every": k, "extrapolated": extrapolated,
            "seconds": data["seconds"] if data else seconds,
            "peak_memory_mib": data["peak_above_start_mib"] if data else memory}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="T = 1, 4, 16 (well under a minute)")
    parser.add_argument("--max-memory-gb", type=float, default=10.0, help="skip plain runs projected above this")
    parser.add_argument("--max-seconds", type=float, default=300.0, help="skip plain runs projected above this")
    parser.add_argument("--worker", nargs=3, metavar=("T", "K", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        t, k, out = args.worker
        worker(int(t), int(k) or None, Path(out))
        return 0

    steps = QUICK_STEPS if args.quick else FULL_STEPS
    rows, comparisons = [], []
    plain_history: list[tuple[int, dict]] = []
    info: dict = {}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for num_steps in steps:
            k = max(1, round(math.sqrt(num_steps)))
            ckpt = measure(num_steps, k, tmp)
            info = {key: ckpt[key] for key in ("num_particles", "num_fluid", "dt", "peak_reset")}
            rows.append(_row(num_steps, "checkpoint", k, ckpt))
            plain = None
            if len(plain_history) >= 2:
                (t0, d0), (t1, d1) = plain_history[-2:]
                slope_mem = (d1["peak_above_start_mib"] - d0["peak_above_start_mib"]) / (t1 - t0)
                slope_time = (d1["seconds"] - d0["seconds"]) / (t1 - t0)
                memory = d1["peak_above_start_mib"] + slope_mem * (num_steps - t1)
                seconds = d1["seconds"] + slope_time * (num_steps - t1)
                if memory > 1024 * args.max_memory_gb or seconds > args.max_seconds:
                    rows.append(_row(num_steps, "plain", None, None, extrapolated=True, seconds=seconds,
                                     memory=memory))
                    comparisons.append({"steps": num_steps, "max_abs_grad_difference": None,
                                        "memory_ratio": ckpt["peak_above_start_mib"] / memory})
                    continue
            plain = measure(num_steps, None, tmp)
            plain_history.append((num_steps, plain))
            rows.append(_row(num_steps, "plain", None, plain))
            difference = max(float((a - b).abs().max()) for a, b in zip(plain["grads"], ckpt["grads"]))
            scale = max(float(a.abs().max()) for a in plain["grads"])
            ratio = ckpt["peak_above_start_mib"] / max(plain["peak_above_start_mib"], 1e-9)
            comparisons.append({"steps": num_steps, "max_abs_grad_difference": difference, "max_abs_grad": scale,
                                "memory_ratio": ratio})
    payload = {"quick": args.quick, "machine": platform.platform(), "processor": platform.processor(),
               "torch": torch.__version__, "threads": 1, "scene": f"dam break, resolution {RESOLUTION}", **info,
               "rows": rows, "comparisons": comparisons}
    stem = "gradients_quick" if args.quick else "gradients"
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / f"{stem}.json", json.dumps(payload, indent=2) + "\n")
    text = markdown(payload)
    atomic_write_text(RESULTS / f"{stem}.md", text)
    sys.stdout.write(text)
    return 0


def markdown(payload: dict) -> str:
    lines = [f"# Backprop through T steps ({'quick' if payload['quick'] else 'full'} run)", "",
             f"{payload['scene']}: {payload['num_particles']} particles ({payload['num_fluid']} fluid), float64, "
             f"dt = {payload['dt']:.3g} s, pairs rebuilt every step. Machine: {payload['machine']}, torch "
             f"{payload['torch']}, one thread. Memory: peak resident memory above the start of the rollout "
             f"(process memory, not allocator statistics).", "",
             "| T | mode | checkpoint_every | forward + backward [s] | peak memory [MiB] |",
             "|---:|---|---:|---:|---:|"]
    for row in payload["rows"]:
        mark = " (extrapolated)" if row["extrapolated"] else ""
        k = row["checkpoint_every"] if row["checkpoint_every"] is not None else "-"
        lines.append(f"| {row['steps']} | {row['mode']}{mark} | {k} | {row['seconds']:.2f} | "
                     f"{row['peak_memory_mib']:.1f} |")
    lines += ["", "| T | checkpoint / plain memory | max abs gradient difference | relative to the largest gradient |",
              "|---:|---:|---:|---:|"]
    for c in payload["comparisons"]:
        if c["max_abs_grad_difference"] is None:
            diff, relative = "n/a (plain not run)", "n/a"
        else:
            diff = f"{c['max_abs_grad_difference']:.2e} (of {c['max_abs_grad']:.2e})"
            relative = f"{c['max_abs_grad_difference'] / c['max_abs_grad']:.1e}"
        lines.append(f"| {c['steps']} | {100 * c['memory_ratio']:.1f} % | {diff} | {relative} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
