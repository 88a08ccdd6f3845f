"""torchsph side by side with PySPH, SPlisHSPlasH and JAX-SPH: the same 2D dam break and Taylor–Green.

    python benchmarks/peers/run.py                         # 22k-particle dam break to t = 1 s, TGV 100^2
    python benchmarks/peers/run.py --quick                 # tiny versions: checks every runner works
    python benchmarks/peers/run.py --peers torchsph,splishsplash:dfsph --cases dam-break --repeats 3

Each code runs in its own venv (benchmarks/peers/.venvs/<peer>, made by install.py; torchsph in the
project's .venv) as a subprocess of ``runners/<peer>_runner.py``, which writes the fluid particles'
positions (and, for Taylor–Green, velocities) at the frame times this driver asks for. The error
metrics are then computed here, the same way for every code, with torchsph's own functions:

* dam break (Martin & Moyce 1952, column a x 2a, tank 5.366a, torchsph's DamBreakConfig geometry
  and lattice): front Z = (furthest fluid x within 3 dx of the bed) / a at T = t sqrt(2g/a) on a
  0.05 grid, RMS of Z - Z_MM over the experiment's points for T <= 2.5
  (``torchsph.scene.surge_front`` / ``front_rms_error``, as ``validation.dam_break``);
* Taylor–Green (Re 100, periodic unit box, U = 1): max over 20 frames of
  |E/E0 - e^{2bt}| / e^{2bt}, E = sum |u|^2 over the fluid, b = -8 pi^2 nu (``validation.taylor_green``).

Reported per run: wall time of the stepping loop (set-up, compilation and volume maps excluded),
steps, µs per fluid-particle-step, wall s per simulated s, neighbours per particle (bulk fluid
particles within the code's own kernel support at t = 0, counted here) and the error. Runs are
alternated (A B C ... A B C ...) ``--repeats`` times and medians quoted. Before each timed run the
cores' idleness is measured (/proc/stat over 2 s) and printed with the load average; the run waits
(up to ``--wait-idle-s``) for them to be idle. Peers that are not installed are skipped with a line
saying so. Results: benchmarks/results/peers.{md,json} (``--quick``: peers_quick.{md,json}).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]

try:  # the metrics are torchsph's: run under the project's venv
    import numpy as np
    import torch

    from torchsph.cases.dam_break import front_rms_error, martin_moyce_front, surge_front
    from torchsph.cases.dam_break import DamBreakConfig
    from torchsph.cases.taylor_green import TaylorGreenConfig
except ImportError:  # pragma: no cover - re-exec under .venv
    venv_python = ROOT / ".venv" / "bin" / "python"
    if venv_python.exists() and Path(sys.executable).resolve() != venv_python.resolve():
        os.execv(str(venv_python), [str(venv_python), *sys.argv])
    raise

sys.path.insert(0, str(HERE))
import install  # noqa: E402

CASES = ("dam-break", "taylor-green")
DEFAULT_SKIN_RATIO = DamBreakConfig().solver.skin_ratio
#: schemes run by default per peer and case; ``peer:scheme`` on the command line picks others
DEFAULT_SCHEMES = {
    "torchsph": {"dam-break": ["eisph"], "taylor-green": ["eisph"]},
    "splishsplash": {"dam-break": ["dfsph", "wcsph"], "taylor-green": []},
    "pysph": {"dam-break": ["wcsph", "edac", "iisph"], "taylor-green": ["tvf", "edac"]},
    "jaxsph": {"dam-break": ["sph"], "taylor-green": ["tvf"]},
}
KNOWN_SCHEMES = {
    "torchsph": {"eisph", "eisph-k8", "eisph-map", "eisph-map-c04"},
    "splishsplash": {"dfsph", "wcsph", "iisph", "pcisph", "pbf"},
    "pysph": {"wcsph", "edac", "iisph", "tvf"},
    "jaxsph": {"sph", "tvf"},
}
CASE_SUPPORT = {  # (peer, case) -> why not, for the cases a peer cannot run
    ("splishsplash", "taylor-green"): "SPlisHSPlasH has no periodic boundaries",
}
SCHEME_CASES = {("pysph", "tvf"): {"taylor-green"}, ("jaxsph", "tvf"): {"taylor-green"},
                ("torchsph", "eisph-map"): {"dam-break"}, ("torchsph", "eisph-map-c04"): {"dam-break"}}
TORCHSPH_LABELS = {"eisph": "torchsph EISPH", "eisph-k8": "torchsph EISPH, C = 0.4, 8 pressure sweeps",
                   "eisph-map": "torchsph EISPH, density-map walls, C = 0.3, 4 pressure sweeps",
                   "eisph-map-c04": "torchsph EISPH, density-map walls, C = 0.4, 4 pressure sweeps"}
LABELS = {"torchsph": "torchsph", "splishsplash": "SPlisHSPlasH", "pysph": "PySPH", "jaxsph": "JAX-SPH"}
RUNNERS = {p: HERE / "runners" / f"{p}_runner.py" for p in DEFAULT_SCHEMES}
#: per-peer default wall budget for one run [s] where the code cannot reach t_end in reasonable time
DEFAULT_BUDGET = {("jaxsph", "dam-break"): 600.0}


# ----------------------------------------------------------------------------- machine state


def _cpu_times() -> tuple[int, int]:
    with open("/proc/stat") as fh:
        vals = [int(v) for v in fh.readline().split()[1:]]
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0)
    return idle, sum(vals[:8])


def cpu_busy(window_s: float = 2.0) -> float:
    """Fraction of all cores busy over ``window_s`` (0..1)."""
    i0, t0 = _cpu_times()
    time.sleep(window_s)
    i1, t1 = _cpu_times()
    return 1.0 - (i1 - i0) / max(t1 - t0, 1)


def wait_idle(max_busy: float, wait_s: float) -> dict:
    t0 = time.time()
    said = False
    while True:
        busy = cpu_busy()
        load = os.getloadavg()
        idle = busy <= max_busy
        if not idle and not said and wait_s > 0:
            print(f"    cores {100 * busy:.0f}% busy: waiting up to {wait_s:.0f} s for them to be idle", flush=True)
            said = True
        if idle or time.time() - t0 > wait_s:
            state = {"cpu_busy": round(busy, 3), "loadavg": [round(v, 2) for v in load], "idle": idle,
                     "waited_s": round(time.time() - t0, 1)}
            flag = "idle" if idle else f"NOT idle after waiting {state['waited_s']:.0f} s"
            print(f"    cores: {100 * busy:.0f}% busy, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} ({flag})",
                  flush=True)
            return state
        time.sleep(5)


def machine_info() -> dict:
    model = "?"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = "?"
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemTotal"):
                mem = f"{int(line.split()[1]) / 2**20:.0f} GiB"
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "memory": mem, "platform": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__,
            "date": _dt.datetime.now().isoformat(timespec="seconds")}


# ----------------------------------------------------------------------------- specs


def dam_break_spec(particles: int, t_end: float) -> tuple[dict, DamBreakConfig]:
    resolution = max(4, int(round(math.sqrt(particles / 2.0))))  # the column is a x 2a
    cfg = DamBreakConfig(resolution=resolution, t_end=t_end)
    a, ts = cfg.column_width, cfg.time_scale
    dx = a / resolution
    fine = [k * 0.05 * ts for k in range(int(2.5 / 0.05) + 1) if k * 0.05 * ts <= t_end + 1e-12]
    coarse = [k * 0.25 * ts for k in range(11, int(t_end / (0.25 * ts)) + 1)]
    frames = sorted(set(round(t, 12) for t in fine + coarse + [t_end]))
    spec = {
        "case": "dam-break", "resolution": resolution, "dx": dx, "t_end": t_end, "frame_times": frames,
        "frame_interval": 0.05 * ts,
        "geometry": {"dx": dx, "column_width": a, "column_height": cfg.height, "tank_length": cfg.length,
                     "wall_height": cfg.wall_height},
        "physics": {"gravity": cfg.gravity, "rest_density": cfg.rest_density, "viscosity": cfg.viscosity},
    }
    return spec, cfg


def taylor_green_spec(resolution: int, t_end: float) -> tuple[dict, TaylorGreenConfig]:
    cfg = TaylorGreenConfig(resolution=resolution, t_end=t_end)
    frames = [k * t_end / 20 for k in range(21)]
    spec = {
        "case": "taylor-green", "resolution": resolution, "dx": 1.0 / resolution, "t_end": t_end,
        "frame_times": frames, "frame_interval": t_end / 20,
        "geometry": {"velocity": cfg.velocity, "reynolds": cfg.reynolds, "viscosity": cfg.viscosity,
                     "rest_density": cfg.rest_density, "length": 1.0},
    }
    return spec, cfg


# ----------------------------------------------------------------------------- metrics


def neighbours_per_particle(pos: np.ndarray, radius: float, *, periodic: float | None, bulk: np.ndarray,
                            sample: int = 400) -> float:
    """Mean number of other fluid particles within ``radius`` (inclusive) of a bulk fluid particle."""
    idx = np.flatnonzero(bulk)
    if idx.size == 0:
        idx = np.arange(pos.shape[0])
    if idx.size > sample:
        idx = idx[np.linspace(0, idx.size - 1, sample).astype(int)]
    counts = []
    for i in idx:
        d = pos - pos[i]
        if periodic:
            d -= periodic * np.round(d / periodic)
        # inclusive (with a 1e-4 tolerance): on a lattice whose support is a whole number of dx
        # (SPlisHSPlasH 2 dx, JAX-SPH 3 dx) a ring sits exactly at the support, and float32
        # positions would put it in or out at random; the codes' neighbour searches list it
        counts.append(int((np.einsum("ij,ij->i", d, d) <= (radius * (1 + 1e-4)) ** 2).sum()) - 1)
    return float(np.mean(counts))


def dam_break_metrics(spec: dict, cfg: DamBreakConfig, data: dict, meta: dict) -> dict:
    times = data["times"]
    pos = data["positions"]
    a, dx, ts = cfg.column_width, spec["dx"], cfg.time_scale
    T = times / ts
    Z = np.array([surge_front(torch.from_numpy(p.astype(np.float64)), torch.ones(p.shape[0], dtype=torch.bool),
                                      layer=3.0 * dx) / a for p in pos])
    early = T <= 2.5 + 1e-9
    out = {"T_reached": float(meta.get("t_reached", times[-1]) / ts), "front_final_Z": float(Z[-1]),
           "curve": [[float(t), float(z)] for t, z in zip(T, Z)]}
    if early.sum() >= 2:
        ref = martin_moyce_front(max_time=2.5)
        rms = front_rms_error(T[early], Z[early], ref)
        out["front_rms_T_le_2.5"] = rms if T[early][-1] >= 2.5 - 0.05 else None
        out["front_rms_partial"] = rms
    R = float(meta.get("support_radius") or 0.0)
    if R > 0:
        p0 = pos[0].astype(np.float64)
        bulk = (p0[:, 0] > R) & (p0[:, 0] < a - R) & (p0[:, 1] > R) & (p0[:, 1] < cfg.height - R)
        out["neighbours"] = neighbours_per_particle(p0, R, periodic=None, bulk=bulk)
    return out


def taylor_green_metrics(spec: dict, cfg: TaylorGreenConfig, data: dict, meta: dict) -> dict:
    times = data["times"]
    vel = data["velocities"].astype(np.float64)
    energy = (vel**2).sum(axis=(1, 2))
    ratio = energy / energy[0]
    exact = np.exp(2.0 * cfg.decay_rate * times)
    rel = np.abs(ratio - exact) / exact
    out = {"T_reached": float(meta.get("t_reached", times[-1])),
           "curve": [[float(t), float(r)] for t, r in zip(times, ratio)],
           "energy_ratio_final": float(ratio[-1]), "analytic_ratio_final": float(exact[-1])}
    if len(times) > 1:
        out["ke_error_max"] = float(rel[1:].max())
        umax = np.sqrt((vel**2).sum(axis=2)).max(axis=1)
        out["peak_speed_loss_final"] = float(1.0 - umax[-1] / (umax[0] * math.exp(cfg.decay_rate * times[-1])))
    R = float(meta.get("support_radius") or 0.0)
    if R > 0:
        p0 = data["positions"][0].astype(np.float64)
        out["neighbours"] = neighbours_per_particle(p0, R, periodic=1.0, bulk=np.ones(p0.shape[0], bool))
    return out


# ----------------------------------------------------------------------------- running


def peer_python(peer: str) -> Path | None:
    if peer == "torchsph":
        return Path(sys.executable)
    return install.venv_python(peer) if install.installed_info(peer) is not None else None


def peer_env(peer: str, threads: int) -> dict:
    env = dict(os.environ) if peer == "torchsph" else install.peer_env(peer)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        env[k] = str(threads)
    if peer == "jaxsph":
        env["JAX_PLATFORMS"] = "cpu"
        env.setdefault("XLA_FLAGS", f"--xla_cpu_multi_thread_eigen=true intra_op_parallelism_threads={threads}")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run_one(peer: str, scheme: str, case: str, spec: dict, work: Path, *, threads: int, budget_s: float,
            tag: str) -> tuple[dict | None, dict]:
    """Run one code; returns (arrays or None, meta)."""
    run_dir = work / case / f"{peer}-{scheme}"
    run_dir.mkdir(parents=True, exist_ok=True)
    out = run_dir / f"{tag}.npz"
    partial = run_dir / f"{tag}.partial.npz"
    for p in (out, partial):
        if p.exists():
            p.unlink()
    full = dict(spec, scheme=scheme, threads=threads, budget_s=budget_s, workdir=str(run_dir),
                partial_path=str(partial), shared_dir=str(work / case / f"{peer}-shared"))
    spec_path = run_dir / f"{tag}.json"
    spec_path.write_text(json.dumps(full, indent=1))
    log_path = run_dir / f"{tag}.log"
    cmd = [str(peer_python(peer)), str(RUNNERS[peer]), str(spec_path), str(out)]
    t0 = time.perf_counter()
    rc = None
    with open(log_path, "w") as log:
        try:
            rc = subprocess.run(cmd, env=peer_env(peer, threads), stdout=log, stderr=subprocess.STDOUT,
                                cwd=str(run_dir), timeout=1.25 * budget_s + 3600).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    wall = time.perf_counter() - t0
    path = out if out.exists() else partial if partial.exists() else None
    if path is None:
        tail = log_path.read_text()[-1500:] if log_path.exists() else ""
        return None, {"error": f"runner exited {rc} without output; log {log_path}", "log_tail": tail,
                      "process_s": wall}
    with np.load(path) as z:
        data = {k: z[k] for k in z.files if k != "meta"}
        meta = json.loads(str(z["meta"]))
    if path == partial:
        meta["error"] = f"process died (exit {rc}); frames up to t = {meta.get('t_reached', 0):.4g} s kept"
        meta["completed"] = False
    meta["process_s"] = wall
    meta["exit"] = rc
    meta["log"] = str(log_path)
    return data, meta


def summarise(row_runs: list[dict]) -> dict:
    ok = [r for r in row_runs if r.get("loop_s") is not None and r.get("steps")]

    def med(key):
        vals = [r[key] for r in ok if r.get(key) is not None and math.isfinite(r[key])]
        return statistics.median(vals) if vals else None

    first = row_runs[0]
    return {k: med(k) for k in ("loop_s", "steps", "us_per_particle_step", "wall_per_sim_s", "neighbours", "error",
                                "setup_s")} | {
        "repeats": len(row_runs), "completed": all(r.get("completed") for r in row_runs),
        "T_reached": min(r.get("T_reached", 0.0) for r in row_runs), "errors": [r.get("run_error") for r in row_runs
                                                                                  if r.get("run_error")],
        "dtype": first.get("dtype"), "n_fluid": first.get("n_fluid"), "version": first.get("version"),
        "kernel": first.get("kernel"), "skin_ratio": first.get("skin_ratio"),
        "solver_iterations_per_step": med("solver_iterations_per_step"),
        "budget_hit": any(r.get("stopped_by_budget") for r in row_runs), "mean_dt": med("mean_dt"),
        "spilled": max((r.get("spilled") or 0 for r in row_runs), default=0),
        "busy_runs": sum(1 for r in row_runs if not r.get("cores_before", {}).get("idle", True))}


def fmt(v, spec: str = ".3g", none: str = "—") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return none
    return format(v, spec)


def markdown(results: dict) -> str:
    m = results["machine"]
    lines = ["# torchsph and its peers, side by side", "",
             f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory']}; {results['threads']} threads per code; "
             f"{m['date']}. Command: `{results['command']}`.", "",
             "Wall time is the stepping loop's (set-up, JIT/Cython compilation and SPlisHSPlasH's volume maps "
             "excluded); µs per particle-step counts fluid particles only (each code has its own walls); "
             "neighbours: bulk fluid particles within the code's own kernel support (inclusive) at t = 0. "
             f"Medians of {results['repeats']} alternated runs. Cores before each run: "
             f"{results['load_summary']}.", ""]
    for case in results["cases"]:
        c = results["cases"][case]
        if case == "dam-break":
            lines += [f"## Dam break (Martin & Moyce), {c['n_fluid']} fluid particles, dx = {c['dx']:.4g} m, "
                      f"t_end = {c['t_end']:g} s (T = {c['T_end']:.3g})", "",
                      "Error: RMS of Z - Z_MM over T <= 2.5 (front = furthest fluid particle within 3 dx of the "
                      "bed, / a).", ""]
        else:
            lines += [f"## Taylor–Green, Re 100, {c['n_fluid']} particles ({c['resolution']}²), t_end = {c['t_end']:g} s",
                      "", "Error: max over 20 frames of |E/E0 - e^(2bt)| / e^(2bt).", ""]
        if c["rows"]:
            lines += ["| code, scheme | dtype | steps | wall s | µs per particle-step | wall s per simulated s | "
                      "neighbours | error | reached | note |", "|---|---|---|---|---|---|---|---|---|---|"]
        else:
            lines.append("No code ran.")
        for row in c["rows"]:
            s = row["summary"]
            reached = (f"T = {s['T_reached']:.3g}" if case == "dam-break" else f"t = {s['T_reached']:.3g}")
            notes = []
            if s.get("skin_ratio") is not None and s["skin_ratio"] != DEFAULT_SKIN_RATIO:
                notes.append(f"Verlet skin {s['skin_ratio']:g} x support (default {DEFAULT_SKIN_RATIO:g})")
            if s["solver_iterations_per_step"]:
                notes.append(f"{s['solver_iterations_per_step']:.1f} solver iterations per step")
            if s.get("spilled"):
                notes.append(f"{s['spilled']} fluid particle(s) thrown over the walls (taken out of the run)")
            if s["budget_hit"]:
                notes.append("stopped by the wall-time budget")
            if s["busy_runs"]:
                notes.append(f"{s['busy_runs']} of {s['repeats']} runs started on busy cores")
            if s["errors"]:
                notes.append("; ".join(sorted(set(e[:160] for e in s["errors"]))))
            lines.append(f"| {row['label']} | {s['dtype'] or '—'} | {fmt(s['steps'], '.0f')} | {fmt(s['loop_s'], '.1f')} | "
                         f"{fmt(s['us_per_particle_step'])} | {fmt(s['wall_per_sim_s'])} | {fmt(s['neighbours'], '.1f')} | "
                         f"{fmt(s['error'], '.4f')} | {reached} | {'; '.join(notes)} |")
        if c["skipped"]:
            lines.append("")
        lines += [f"- {line}" for line in c["skipped"]]
        lines.append("")
    lines += ["Versions: " + ", ".join(f"{k} {v}" for k, v in results["versions"].items()), ""]
    return "\n".join(lines)


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def parse_peers(text: str) -> list[tuple[str, str | None]]:
    out = []
    for item in [t.strip() for t in text.split(",") if t.strip()]:
        peer, _, scheme = item.partition(":")
        if peer not in DEFAULT_SCHEMES:
            raise SystemExit(f"unknown peer {peer!r}; peers: {', '.join(DEFAULT_SCHEMES)}")
        if scheme and scheme not in KNOWN_SCHEMES[peer]:
            raise SystemExit(f"unknown scheme {scheme!r} for {peer}; known: {', '.join(sorted(KNOWN_SCHEMES[peer]))}")
        out.append((peer, scheme or None))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=None, help="dam-break fluid particles (default 22000; quick 288)")
    ap.add_argument("--t-end", type=float, default=None, help="dam-break end time [s] (default 1.0; quick T = 2.6)")
    ap.add_argument("--tgv-resolution", type=int, default=None, help="Taylor–Green particles per side (default 100; quick 20)")
    ap.add_argument("--tgv-t-end", type=float, default=None, help="Taylor–Green end time [s] (default 1.0; quick 0.2)")
    ap.add_argument("--peers", default="pysph,splishsplash,jaxsph,torchsph",
                    help="comma list of peer or peer:scheme (schemes: " + "; ".join(
                        f"{p}: {', '.join(sorted(s))}" for p, s in KNOWN_SCHEMES.items()) + ")")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--quick", action="store_true", help="tiny runs (a few hundred particles, short times)")
    ap.add_argument("--repeats", type=int, default=None, help="alternated repeats, medians quoted (default 3; quick 1)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--budget-s", type=float, default=None,
                    help="wall-time budget of one run's loop [s] (default 2400; JAX-SPH dam break 600; quick 300)")
    ap.add_argument("--budget", action="append", default=[], metavar="PEER=S", help="per-peer budget override")
    ap.add_argument("--torchsph-dtype", choices=["float32", "float64"], default=None,
                    help="torchsph's dtype (default: the scene's)")
    ap.add_argument("--torchsph-skin-ratio", type=float, default=None,
                    help="torchsph's Verlet skin / support (default: the scene's). The physics is the same; "
                         "the rebuild times, particle order and rounding differ: on the CPU, where a run is "
                         "deterministic, another skin gives another trajectory of a chaotic splash")
    ap.add_argument("--max-busy", type=float, default=0.15, help="cores count as idle below this busy fraction")
    ap.add_argument("--wait-idle-s", type=float, default=None,
                    help="longest wait for idle cores before a run [s] (default 600; quick 20)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    ap.add_argument("--work", type=Path, default=HERE / ".work")
    args = ap.parse_args(argv)

    q = args.quick
    particles = args.particles or (288 if q else 22000)
    dam_cfg0 = DamBreakConfig()
    t_end = args.t_end or (2.6 * dam_cfg0.time_scale if q else 1.0)
    tgv_res = args.tgv_resolution or (20 if q else 100)
    tgv_t_end = args.tgv_t_end or (0.2 if q else 1.0)
    repeats = args.repeats or (1 if q else 3)
    wait_idle_s = args.wait_idle_s if args.wait_idle_s is not None else (20.0 if q else 600.0)
    base_budget = args.budget_s or (300.0 if q else 2400.0)
    overrides = {}
    for item in args.budget:
        k, _, v = item.partition("=")
        overrides[k] = float(v)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    for c in cases:
        if c not in CASES:
            raise SystemExit(f"unknown case {c!r}; cases: {', '.join(CASES)}")
    requested = parse_peers(args.peers)
    torch.set_num_threads(args.threads)

    specs = {}
    if "dam-break" in cases:
        specs["dam-break"] = dam_break_spec(particles, t_end)
    if "taylor-green" in cases:
        specs["taylor-green"] = taylor_green_spec(tgv_res, tgv_t_end)

    plan: dict[str, list[tuple[str, str]]] = {c: [] for c in cases}
    skipped: dict[str, list[str]] = {c: [] for c in cases}
    installed_versions = {}
    for peer, scheme in requested:
        py = peer_python(peer)
        for case in cases:
            if (peer, case) in CASE_SUPPORT:
                line = f"{LABELS[peer]}: skipped for {case}: {CASE_SUPPORT[(peer, case)]}."
                if line not in skipped[case]:
                    skipped[case].append(line)
                continue
            if py is None:
                line = (f"{LABELS[peer]}: not installed (python benchmarks/peers/install.py --peer {peer}), skipped.")
                if line not in skipped[case]:
                    skipped[case].append(line)
                continue
            schemes = [scheme] if scheme else DEFAULT_SCHEMES[peer][case]
            for s in schemes:
                if (peer, s) in SCHEME_CASES and case not in SCHEME_CASES[(peer, s)]:
                    continue
                if (peer, s) not in plan[case]:
                    plan[case].append((peer, s))
        if py is not None and peer != "torchsph":
            installed_versions[LABELS[peer]] = install.installed_info(peer)["versions"]
    for c in cases:
        for line in skipped[c]:
            print(line)

    print(f"machine: {machine_info()['cpu']}, {os.cpu_count()} cores; {args.threads} threads per code")
    records: dict[str, dict[tuple[str, str], list[dict]]] = {c: {k: [] for k in plan[c]} for c in cases}
    loads = []
    for rep in range(repeats):
        for case in cases:
            spec, cfg = specs[case]
            for peer, scheme in plan[case]:
                budget = overrides.get(f"{peer}:{scheme}", overrides.get(peer))
                if budget is None:
                    budget = base_budget
                    if not q and args.budget_s is None and (peer, case) in DEFAULT_BUDGET:
                        budget = DEFAULT_BUDGET[(peer, case)]
                run_spec = dict(spec)
                if peer == "torchsph" and args.torchsph_dtype:
                    run_spec["dtype"] = args.torchsph_dtype
                if peer == "torchsph" and args.torchsph_skin_ratio:
                    run_spec["skin_ratio"] = args.torchsph_skin_ratio
                print(f"[{rep + 1}/{repeats}] {case}: {LABELS[peer]} {scheme} (budget {budget:.0f} s)", flush=True)
                state = wait_idle(args.max_busy, wait_idle_s)
                loads.append(state)
                data, meta = run_one(peer, scheme, case, run_spec, args.work, threads=args.threads, budget_s=budget,
                                     tag=f"rep{rep}")
                rec = {"peer": peer, "scheme": scheme, "repeat": rep, "cores_before": state,
                       **{k: v for k, v in meta.items() if k not in ("log_tail",)}}
                if meta.get("error"):
                    rec["run_error"] = meta["error"]
                if data is not None and "positions" in data and len(data["times"]) > 0:
                    m = (dam_break_metrics if case == "dam-break" else taylor_green_metrics)(spec, cfg, data, meta)
                    rec.update(m)
                    rec["error"] = m.get("front_rms_T_le_2.5") if case == "dam-break" else m.get("ke_error_max")
                    steps, loop_s = meta.get("steps") or 0, meta.get("loop_s") or 0.0
                    n = meta.get("n_fluid") or data["positions"].shape[1]
                    sim_t = float(meta.get("t_reached", data["times"][-1])) - float(meta.get("timed_from_t", 0.0))
                    rec["us_per_particle_step"] = 1e6 * loop_s / (steps * n) if steps and n else None
                    rec["wall_per_sim_s"] = loop_s / sim_t if sim_t > 0 else None
                    rec["mean_dt"] = sim_t / steps if steps else None
                    rec["n_fluid"] = n
                else:
                    rec["error"] = None
                    if meta.get("log_tail"):
                        rec["log_tail"] = meta["log_tail"]
                records[case][(peer, scheme)].append(rec)
                e = rec.get("error")
                print(f"    steps {rec.get('steps')}, loop {fmt(rec.get('loop_s'), '.1f')} s, "
                      f"{fmt(rec.get('us_per_particle_step'))} µs/particle-step, "
                      f"{fmt(rec.get('wall_per_sim_s'))} wall s per sim s, neighbours {fmt(rec.get('neighbours'), '.1f')}, "
                      f"error {fmt(e, '.4f')}" + (f"  [{rec['run_error'][:200]}]" if rec.get("run_error") else ""),
                      flush=True)

    busy = [s["cpu_busy"] for s in loads]
    load1 = [s["loadavg"][0] for s in loads]
    results = {
        "command": " ".join(["python", "benchmarks/peers/run.py", *(sys.argv[1:] if argv is None else argv)]),
        "machine": machine_info(), "threads": args.threads, "repeats": repeats, "quick": q,
        "load_summary": (f"busy {100 * min(busy):.0f}–{100 * max(busy):.0f} %, 1-min load average "
                         f"{min(load1):.2f}–{max(load1):.2f}" if busy else "n/a"),
        "versions": {"torchsph": getattr(__import__("torchsph"), "__version__", "?"), "torch": torch.__version__,
                     **{k: ", ".join(f"{n} {v}" for n, v in vs.items()) for k, vs in installed_versions.items()}},
        "cases": {},
    }
    for case in cases:
        spec, cfg = specs[case]
        info = {"t_end": spec["t_end"], "dx": spec["dx"], "resolution": spec["resolution"], "skipped": skipped[case],
                "rows": []}
        if case == "dam-break":
            info.update(n_fluid=spec["resolution"] * int(round(cfg.height / spec["dx"])),
                        T_end=spec["t_end"] / cfg.time_scale)
        else:
            info.update(n_fluid=spec["resolution"] ** 2)
        for (peer, scheme), runs in records[case].items():
            info["rows"].append({"peer": peer, "scheme": scheme, "label": f"{LABELS[peer]} {scheme.upper()}"
                                 if peer != "torchsph" else TORCHSPH_LABELS[scheme], "summary": summarise(runs), "runs": runs})
        results["cases"][case] = info
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "peers_quick" if q else "peers"
    md = markdown(results)
    write_atomic(args.out / f"{stem}.json", json.dumps(results, indent=1, default=str))
    write_atomic(args.out / f"{stem}.md", md)
    print()
    print(md)
    print(f"wrote {args.out / (stem + '.md')} and {stem}.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
