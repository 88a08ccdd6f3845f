#!/usr/bin/env python
"""The GPU check and its table: the device tests, the dam break at 2·10⁴ and 10⁶ particles, a dataset
run and a batch of scenes, all on one CUDA device (under 5 minutes on one data-centre GPU).

    .venv/bin/python benchmarks/gpu.py                        # cuda (the current CUDA device)
    .venv/bin/python benchmarks/gpu.py --device cuda:1
    .venv/bin/python benchmarks/gpu.py --device cpu --quick   # the same code paths, small, on the CPU

1. ``pytest tests/test_device.py tests/sph/test_kernels.py`` in a subprocess: on a machine with CUDA
   this includes ``test_cuda_run_agrees_with_cpu`` (the same runs on CUDA and CPU agree to rounding)
   and the kernels' CUDA cases. A failure stops the script (exit 1) before any timing.
2. The dam break (float32, walls as particles) at about 2·10⁴ and 10⁶ particles: scene built on the
   device (timed), a few warm-up steps, then ``simulate`` for a fixed number of steps (timed, the
   device synchronised before and after).
3. A dataset run: ``torchsph.api.generate_dataset(..., device=...)`` of a small Taylor–Green recipe
   (3 trajectories) into a temporary directory.
4. A batch: 16 Taylor–Green scenes stepped as one state by ``run_batched`` on the device.

Writes ``benchmarks/results/gpu.{json,md}`` (``gpu_quick.*`` with ``--quick``, ``gpu_cpu*`` on the
CPU); ``benchmarks/docs_tables.py`` copies ``gpu.md`` into ``docs/performance.md`` §12. Without
CUDA, a CUDA device is refused with one line and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from torchsph.api import check_device, generate_dataset, recipe_from_dict  # noqa: E402
from torchsph.cases import build_scene  # noqa: E402
from torchsph.cases.dam_break import DamBreakConfig  # noqa: E402
from torchsph.cases.taylor_green import TaylorGreenConfig  # noqa: E402
from torchsph.integrate.batch import run_batched  # noqa: E402
from torchsph.integrate.integrators import integrator_from_name  # noqa: E402
from torchsph.integrate.loop import simulate  # noqa: E402
from torchsph.integrate.setup import build_step  # noqa: E402
from torchsph.trajectory import RunStats  # noqa: E402
from torchsph.trajectory.atomic import atomic_write_text  # noqa: E402

#: dam-break resolution r gives about 2.05 r² particles (walls included): 99 -> 2.0·10⁴, 700 -> 1.0·10⁶.
DAM_BREAK = ((99, 200), (700, 50))  # (resolution, timed steps)
QUICK_DAM_BREAK = ((20, 10), (40, 5))
WARM_UP_STEPS = 5
TESTS = ("tests/test_device.py", "tests/sph/test_kernels.py")


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def peak_mib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def run_tests(device: torch.device, quick: bool) -> dict:
    """The device tests in a fresh process (its own CUDA context); exit status and wall time."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:randomly", *TESTS]
    if quick:
        cmd += ["-k", "not cli"]  # the command-line tests start subprocesses: slow on a small CPU
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    started = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    tail = done.stdout.strip().splitlines()[-1:] or [""]
    return {"command": " ".join(cmd[1:]), "returncode": done.returncode, "summary": tail[0],
            "wall_s": time.perf_counter() - started, "output": done.stdout[-4000:] + done.stderr[-2000:]}


def time_dam_break(resolution: int, steps: int, device: torch.device) -> dict:
    reset_peak(device)
    synchronize(device)
    started = time.perf_counter()
    scene = build_scene(DamBreakConfig(resolution=resolution), device=device, dtype=torch.float32)
    synchronize(device)
    build_s = time.perf_counter() - started
    # frame_interval = t_end: frames at t = 0 and at the end only; the steps are what is timed.
    for _ in simulate(scene, max_steps=WARM_UP_STEPS, frame_interval=scene.t_end, progress=False):
        pass
    stats = RunStats()
    synchronize(device)
    started = time.perf_counter()
    frames = list(simulate(scene, max_steps=steps, frame_interval=scene.t_end, progress=False, stats=stats))
    synchronize(device)
    wall = time.perf_counter() - started
    n = scene.state.num_particles
    assert frames[-1].position.device == scene.state.position.device
    assert bool(torch.isfinite(frames[-1].position).all())
    return {"what": "dam break", "resolution": resolution, "n": n, "steps": stats.steps, "build_s": build_s,
            "wall_s": wall, "ms_per_step": 1e3 * wall / stats.steps,
            "particle_steps_per_s": n * stats.steps / wall, "peak_mib": peak_mib(device)}


def time_dataset(device: torch.device, quick: bool) -> dict:
    resolution = 16 if quick else 32
    recipe = recipe_from_dict({
        "scene": "taylor-green", "resolution": resolution, "solver": {"integrator": "symplectic-euler"},
        "dataset": {"name": f"2D_TGV_{resolution * resolution}_gpu", "dt": 0.005, "write_every": 2,
                    "t_end": 0.1 if quick else 0.5, "seed": 1, "splits": {"train": 1, "valid": 1, "test": 1},
                    "initial": {"jitter": 0.1}},
    })
    reset_peak(device)
    with tempfile.TemporaryDirectory() as tmp:
        synchronize(device)
        started = time.perf_counter()
        report = generate_dataset(recipe, Path(tmp) / recipe.name, progress=False, device=device)
        synchronize(device)
        wall = time.perf_counter() - started
    trajectories = sum(len(seeds) for seeds in report.split_seeds.values())
    steps = round(recipe.run_end / recipe.dt)
    n = resolution * resolution
    return {"what": "dataset (Taylor–Green)", "n": n, "trajectories": trajectories, "steps": steps,
            "frames": recipe.num_frames, "wall_s": wall, "ms_per_step": 1e3 * wall / (steps * trajectories),
            "particle_steps_per_s": n * steps * trajectories / wall, "peak_mib": peak_mib(device)}


def time_batch(device: torch.device, quick: bool) -> dict:
    scenes, steps, resolution = (4, 10, 16) if quick else (16, 50, 64)
    scene = build_scene(TaylorGreenConfig(resolution=resolution), device=device)
    g = torch.Generator().manual_seed(0)
    states = []
    for _ in range(scenes):  # differently jittered copies; the noise is drawn on the CPU
        noise = 0.1 * scene.particle_spacing * (torch.rand(scene.state.position.shape, generator=g,
                                                           dtype=scene.state.position.dtype) - 0.5)
        states.append(scene.state.replace(position=scene.domain.wrap(scene.state.position + noise.to(device))))
    integrator = integrator_from_name(scene.solver.integrator, build_step(scene))
    cutoff = scene.kernel.support_radius
    dt = 0.1 * scene.kernel.smoothing_length / scene.reference_speed
    run_batched(integrator, states, num_steps=2, dt=dt, cutoff=cutoff, domain=scene.domain)  # warm-up
    reset_peak(device)
    synchronize(device)
    started = time.perf_counter()
    out = run_batched(integrator, states, num_steps=steps, dt=dt, cutoff=cutoff, domain=scene.domain)
    synchronize(device)
    wall = time.perf_counter() - started
    assert out[0].position.device == scene.state.position.device
    n = sum(s.num_particles for s in states)
    return {"what": f"batch of {scenes} Taylor–Green ({scene.solver.integrator})", "n": n, "steps": steps,
            "wall_s": wall, "ms_per_step": 1e3 * wall / steps, "particle_steps_per_s": n * steps / wall,
            "peak_mib": peak_mib(device)}


def machine(device: torch.device) -> str:
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
        return f"{name} · torch {torch.__version__} · CUDA {torch.version.cuda} · Python {platform.python_version()}"
    return f"{platform.processor() or platform.machine()} (CPU, {torch.get_num_threads()} threads) · " \
           f"torch {torch.__version__} · Python {platform.python_version()}"


def table(device: torch.device, tests: dict, rows: list[dict]) -> str:
    lines = [f"{time.strftime('%Y-%m-%dT%H:%M:%S%z')} · {machine(device)}", "",
             f"Device tests (`{tests['command']}`): {tests['summary']}", "",
             "float32, eager. Dam break: walls as particles, the run loop (`simulate`: Verlet list with a skin, "
             f"cell-order sorting, blow-up checks), after {WARM_UP_STEPS} warm-up steps. Dataset: "
             "`generate_dataset(..., device=)`, 3 trajectories, files included. Batch: `run_batched`, pairs "
             "searched every step. Peak: `torch.cuda.max_memory_allocated`.", "",
             "| run | particles | steps | build s | ms/step | particle-steps/s | peak MiB |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        build = f"{r['build_s']:.2f}" if "build_s" in r else "–"
        peak = f"{r['peak_mib']:.0f}" if r["peak_mib"] is not None else "–"
        steps = f"{r['trajectories']} × {r['steps']}" if "trajectories" in r else str(r["steps"])
        lines.append(f"| {r['what']} | {r['n']} | {steps} | {build} | {r['ms_per_step']:.2f} | "
                     f"{r['particle_steps_per_s']:.3g} | {peak} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda", help="torch device (default cuda)")
    parser.add_argument("--quick", action="store_true", help="small sizes: a smoke run of this script")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args(argv)
    try:
        device = check_device(args.device)
    except ValueError as exc:
        print(f"gpu.py: --device: {exc}", file=sys.stderr)
        return 2
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())

    tests = run_tests(device, args.quick)
    print(f"tests: {tests['summary']} ({tests['wall_s']:.0f} s)", flush=True)
    if tests["returncode"] != 0:
        print(tests["output"], file=sys.stderr)
        return 1
    rows = []
    for resolution, steps in QUICK_DAM_BREAK if args.quick else DAM_BREAK:
        rows.append(time_dam_break(resolution, steps, device))
        print(f"dam break {rows[-1]['n']}: {rows[-1]['ms_per_step']:.2f} ms/step", flush=True)
    rows.append(time_dataset(device, args.quick))
    print(f"dataset: {rows[-1]['wall_s']:.1f} s", flush=True)
    rows.append(time_batch(device, args.quick))
    print(f"batch: {rows[-1]['ms_per_step']:.2f} ms/step", flush=True)

    text = table(device, tests, rows)
    print(text)
    name = "gpu" + ("" if device.type == "cuda" else f"_{device.type}") + ("_quick" if args.quick else "")
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / f"{name}.json", json.dumps(
        {"machine": machine(device), "device": str(device), "tests": {k: v for k, v in tests.items() if k != "output"},
         "rows": rows}, indent=1) + "\n")
    atomic_write_text(args.out / f"{name}.md", text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
