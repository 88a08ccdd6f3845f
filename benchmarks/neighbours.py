#!/usr/bin/env python
"""Neighbour-search benchmark: ``torchsph.neighbours.find_pairs`` against scipy's cKDTree and vesin.

Workload: a jittered lattice (spacing ``dx = 1``, every coordinate jittered by a uniform
``[-0.1, 0.1] dx``, fixed ``torch.Generator`` seed), particles generated in lattice row-major order,
free space (no domain, no periodicity), float64, cutoff ``2.6 dx``.

Measured for each (dimension, N):

* ``find_pairs`` build, on positions in lattice order and on positions permuted into torchsph's own
  search order (``torchsph.neighbours.cell_order(x, cell_size=cutoff)``): when the input
  already is in the search order, ``find_pairs`` skips its final sort back to the caller's indices.
  The solver keeps particles in that order (it re-sorts them at every neighbour-list rebuild), so
  the "search order" row is the cost the solver pays; the "lattice order" row is a cold call.
* ``pairs.at(x)``: re-evaluating ``r_ij`` and ``dist`` on existing lists (a Verlet step).
* scipy ``cKDTree(x).query_pairs(cutoff, output_type="ndarray")``: tree build + query, half list
  (each pair once; single-threaded).
* vesin ``NeighborList(cutoff, full_list=True).compute(points, box, periodic=False, quantities="ij")``:
  full list (both directions, like torchsph); vesin needs ``[N, 3]`` points, so 2D points get a zero
  third coordinate (prepared outside the timed region).

Times are the median over repeats after one warm-up call, methods alternating ``A B C ... A B C``
inside each repeat so that drifts in machine load hit all methods alike; the repeats of every size
go on for at least 30 s (``span_for``: the speed of torch's passes can change in phases of seconds).
Reported per particle [µs], with the share of repeats in which the search-order build beat the
cKDTree call of the same repeat.
The previous output is freed by reference counting before the clock starts (none of the outputs
holds a reference cycle). No ``gc.collect()`` runs between the timed calls: a full collection walks
every Python object of the process (hundreds of thousands after importing torch and scipy) and
leaves the caches and TLB cold for the next call, which slows that call (docs/performance.md §3);
no solver or data loader forces one before each build. Every call still runs after the other
methods' calls, not after its own.

Peak memory: every (method, N) is run once more in a fresh subprocess. The subprocess imports,
builds the points, warms up on a small lattice, then records its current RSS (``VmRSS``) as the
baseline, resets the kernel's RSS high-water mark (``/proc/self/clear_refs``) and runs one build.
The reported number is ``VmHWM - baseline``: the extra resident memory at the peak of one build,
output included. (``ru_maxrss`` is not used: after ``vfork`` + ``exec`` Linux seeds it with the
parent's high-water mark, which here holds the largest lattice.) If the reset is not permitted the
column is marked ``~`` (an upper bound that includes the set-up transients).

Allocator: by default the benchmark process (and every memory subprocess) first calls
``torchsph.retain_freed_memory()``, as the ``torchsph`` command line and dataset workers do, so a
build reuses the memory the previous one freed instead of faulting in fresh pages (the build's
outputs are 40 bytes per directed pair, above glibc's largest mmap threshold from N ~ 10^5 on).
``--allocator default`` measures glibc's default and writes ``neighbours_default_allocator.*``.
Both apply to every method of the run alike.

Before timing, all methods must agree on the pair set (as full directed lists) for ``N <= 1e5``;
otherwise the script aborts with a non-zero exit status.

Usage::

    python benchmarks/neighbours.py                # full run, a few minutes
    python benchmarks/neighbours.py --quick        # smoke run, well under 30 s
    python benchmarks/neighbours.py --threads 4 --out benchmarks/results
    python benchmarks/neighbours.py --wait-quiet 120   # on a shared machine
    python benchmarks/neighbours.py --allocator default  # without retain_freed_memory()

Writes ``<out>/neighbours.{json,md}`` (``neighbours_quick.{json,md}`` with ``--quick``;
``neighbours_default_allocator.*`` with ``--allocator default``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import gc
import json
import os
import platform
import re
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from torchsph.trajectory.atomic import atomic_write_text  # noqa: E402

DX = 1.0
CUTOFF = 2.6 * DX
JITTER = 0.1 * DX
SEED = 20240611

FULL_SIZES = {2: [1_000, 10_000, 100_000, 1_000_000], 3: [1_000, 10_000, 100_000, 300_000]}
QUICK_SIZES = {2: [1_000, 10_000], 3: [1_000]}
CHECK_MAX_N = 100_000  # cross-check pair sets up to this size
LOAD_WARN = 0.5
ALLOCATORS = {"retain": "`torchsph.retain_freed_memory()` (as the `torchsph` command line)",
              "default": "glibc's default (no `retain_freed_memory()`)"}

METHODS = ["torchsph", "torchsph_sorted", "scipy", "vesin"]
LABELS = {
    "torchsph": "torchsph find_pairs (lattice order)",
    "torchsph_sorted": "torchsph find_pairs (search order)",
    "scipy": "scipy cKDTree query_pairs (half list, 1 thread)",
    "vesin": "vesin NeighborList (full list)",
}


def span_for(quick: bool) -> float:
    """Seconds the alternated repeats of every (dim, N) span at least.

    A machine may run torch's passes in phases of seconds that differ in speed, while cKDTree's
    stays steady (docs/performance.md §3). A median over a fraction of a second reports whichever
    phase the repeats fell into; every size is repeated over half a minute instead, so every
    method's median covers the same mix of phases.
    """
    return 0.0 if quick else 30.0


def repeats_for(n: int, quick: bool) -> int:
    if quick:
        return 3
    if n <= 10_000:
        return 15  # short builds: more repeats for a steadier median
    if n <= 100_000:
        return 5
    return 3  # the largest lattices: long builds, fewer repeats


# ----------------------------------------------------------------------------------------------
# workload


def lattice(dim: int, n_target: int):
    """Jittered lattice of ``round(n_target ** (1/dim)) ** dim`` points, row-major, float64 ``[N, dim]``."""
    import torch

    side = max(2, round(n_target ** (1.0 / dim)))
    axes = [torch.arange(side, dtype=torch.float64) * DX] * dim
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, dim)
    gen = torch.Generator().manual_seed(SEED + 1000 * dim + side)
    jitter = (2.0 * torch.rand(grid.shape, generator=gen, dtype=torch.float64) - 1.0) * JITTER
    return (grid + jitter).contiguous()


def search_order(x):
    from torchsph.neighbours import cell_order

    return cell_order(x, cell_size=CUTOFF)


class Workload:
    """The points of one (dim, N) in every layout the methods need (prepared outside timing)."""

    def __init__(self, dim: int, n_target: int, threads: int, need: set[str] | None = None):
        import numpy as np

        need = set(METHODS) if need is None else need
        self.dim = dim
        self.x = lattice(dim, n_target)
        self.n = int(self.x.shape[0])
        self.order = self.xs = None
        if "torchsph_sorted" in need:
            self.order = search_order(self.x)
            self.xs = self.x.index_select(0, self.order).contiguous()
        self.x_np = self.x.numpy()
        self.x3_np = None
        if "vesin" in need:
            x3 = np.zeros((self.n, 3), dtype=np.float64)
            x3[:, :dim] = self.x_np
            self.x3_np = x3
            self.box = np.zeros((3, 3), dtype=np.float64)
            import vesin

            self.vesin = vesin.NeighborList(cutoff=CUTOFF, full_list=True, n_threads=threads)

    # the builds -------------------------------------------------------------------------------
    def run(self, method: str):
        if method == "torchsph":
            from torchsph.neighbours import find_pairs

            return find_pairs(self.x, cutoff=CUTOFF)
        if method == "torchsph_sorted":
            from torchsph.neighbours import find_pairs

            return find_pairs(self.xs, cutoff=CUTOFF)
        if method == "scipy":
            from scipy.spatial import cKDTree

            return cKDTree(self.x_np).query_pairs(CUTOFF, output_type="ndarray")
        if method == "vesin":
            return self.vesin.compute(self.x3_np, self.box, periodic=False, quantities="ij")
        raise ValueError(method)


# ----------------------------------------------------------------------------------------------
# correctness


def full_keys(method: str, result, work: Workload):
    """Sorted int64 ``i * N + j`` of every directed pair, in the lattice's particle numbering."""
    import numpy as np

    n = work.n
    if method == "torchsph":
        keys = (result.receiver * n + result.sender).numpy()
    elif method == "torchsph_sorted":
        order = work.order
        keys = (order.index_select(0, result.receiver) * n + order.index_select(0, result.sender)).numpy()
    elif method == "scipy":
        i, j = result[:, 0].astype(np.int64), result[:, 1].astype(np.int64)
        keys = np.concatenate([i * n + j, j * n + i])
    elif method == "vesin":
        i, j = (a.astype(np.int64) for a in result)
        keys = i * n + j
    else:
        raise ValueError(method)
    return np.sort(keys, kind="stable")


def check_agreement(work: Workload, methods: list[str]) -> int:
    import numpy as np

    reference = None
    for method in methods:
        keys = full_keys(method, work.run(method), work)
        if method in ("torchsph", "vesin") and keys.size and bool((keys[1:] == keys[:-1]).any()):
            abort(f"{method}: duplicate pairs for d={work.dim}, N={work.n}")
        if reference is None:
            reference = keys
            continue
        if keys.shape != reference.shape or not np.array_equal(keys, reference):
            a, b = set(reference.tolist()), set(keys.tolist())
            missing, extra = sorted(a - b)[:5], sorted(b - a)[:5]
            abort(
                f"pair sets disagree for d={work.dim}, N={work.n}: {METHODS[0]} has {reference.size} pairs, "
                f"{method} has {keys.size}; e.g. missing from {method}: "
                f"{[divmod(k, work.n) for k in missing]}, extra: {[divmod(k, work.n) for k in extra]}"
            )
    return int(reference.size)


def abort(message: str) -> None:
    print(f"\n*** ABORT: {message}", file=sys.stderr, flush=True)
    sys.exit(2)


# ----------------------------------------------------------------------------------------------
# timing


def load_average() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def warn_if_loaded(where: str) -> float:
    load = load_average()
    if load > LOAD_WARN:
        print(f"WARNING: 1-min load average {load:.2f} > {LOAD_WARN} ({where}); timings may be noisy",
              flush=True)
    return load


def busy_cores(interval: float = 0.5) -> float:
    """Cores kept busy by *other* processes: ``/proc/stat`` sampled while this process sleeps.

    The 1-min load average is no use between sizes: it counts this benchmark's own work.
    """
    def read() -> tuple[int, int]:
        with open("/proc/stat") as fh:
            fields = [int(v) for v in fh.readline().split()[1:]]
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
        return sum(fields[:8]) - idle, sum(fields[:8])

    try:
        busy0, total0 = read()
        time.sleep(interval)
        busy1, total1 = read()
    except (OSError, ValueError, IndexError):
        return float("nan")
    ncpu = os.cpu_count() or 1
    return ncpu * (busy1 - busy0) / max(total1 - total0, 1)


class ForeignLoad:
    """Cores used by other processes over a stretch of this process's work (``/proc/stat`` minus own CPU)."""

    def __enter__(self) -> "ForeignLoad":
        self.value = float("nan")
        self._start = self._sample()
        return self

    def __exit__(self, *exc) -> None:
        end = self._sample()
        if self._start is None or end is None:
            return
        (busy0, total0, own0, t0), (busy1, total1, own1, t1) = self._start, end
        ncpu = os.cpu_count() or 1
        all_busy = ncpu * (busy1 - busy0) / max(total1 - total0, 1)
        self.value = max(all_busy - (own1 - own0) / max(t1 - t0, 1e-9), 0.0)

    @staticmethod
    def _sample():
        import resource

        try:
            with open("/proc/stat") as fh:
                fields = [int(v) for v in fh.readline().split()[1:]]
        except (OSError, ValueError):
            return None
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
        me = resource.getrusage(resource.RUSAGE_SELF)
        return sum(fields[:8]) - idle, sum(fields[:8]), me.ru_utime + me.ru_stime, time.perf_counter()


def time_methods(work: Workload, repeats: int, methods: list[str],
                 min_seconds: float = 0.0) -> tuple[dict[str, list[float]], int]:
    """Seconds per call of each build and re-evaluation, alternating methods within each repeat:
    ``repeats`` rounds, and more until the rounds span ``min_seconds``.

    Returns the samples and the number of (directed) pairs torchsph found.
    """
    # Warm-up; the torchsph warm-up builds are also the lists that ``at`` re-evaluates.
    pairs = work.run("torchsph")
    pairs_sorted = work.run("torchsph_sorted")
    num_pairs = pairs_sorted.num_pairs
    tasks = {m: (lambda m=m: work.run(m)) for m in methods}
    # Copies: at() given the very tensor a list was built from reuses its geometry (nothing to time).
    x, xs = work.x.clone(), work.xs.clone()
    tasks["at"] = lambda: pairs.at(x)
    tasks["at_sorted"] = lambda: pairs_sorted.at(xs)
    for name, task in tasks.items():
        if name not in ("torchsph", "torchsph_sorted"):
            task()

    samples = {name: [] for name in tasks}
    result = None
    start = time.perf_counter()
    done = 0
    while done < repeats or time.perf_counter() - start < min_seconds:
        done += 1
        for name, task in tasks.items():
            result = None  # free the previous output before the clock starts (refcounting; see above)
            t0 = time.perf_counter()
            result = task()
            samples[name].append(time.perf_counter() - t0)
    del result
    return samples, num_pairs


# ----------------------------------------------------------------------------------------------
# peak memory, one fresh subprocess per (method, N)


def _status_kib(field: str) -> int | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def use_allocator(allocator: str) -> None:
    """Set this process's allocator up as ``--allocator`` says (before any large allocation)."""
    import torchsph

    if allocator == "retain" and not torchsph.retain_freed_memory():
        abort("retain_freed_memory() is not available here (not glibc); use --allocator default")


def memory_worker(method: str, dim: int, n_target: int, threads: int, allocator: str) -> None:
    import resource

    import torch

    use_allocator(allocator)
    torch.set_num_threads(threads)
    Workload(dim, 500, threads, {method}).run(method)  # lazy initialisation off the books
    work = Workload(dim, n_target, threads, {method})
    gc.collect()
    baseline = _status_kib("VmRSS")
    exact = _reset_peak() and baseline is not None
    result = work.run(method)
    peak = _status_kib("VmHWM")
    if peak is None:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if baseline is None:
        baseline = 0
    del result
    print(json.dumps({"method": method, "dim": dim, "n": work.n, "baseline_mib": baseline / 1024,
                      "peak_mib": peak / 1024, "extra_mib": (peak - baseline) / 1024, "exact": exact}))


def measure_memory(method: str, dim: int, n_target: int, threads: int, allocator: str) -> dict:
    """Run one build of ``method`` in a fresh process; ``{"crashed": why}`` if that process died."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", method, "--dim", str(dim),
           "--n", str(n_target), "--threads", str(threads), "--allocator", allocator]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(ROOT))
    if proc.returncode != 0:
        if proc.returncode < 0:
            try:
                why = f"killed by {signal.Signals(-proc.returncode).name}"
            except ValueError:
                why = f"killed by signal {-proc.returncode}"
        else:
            why = f"exit status {proc.returncode}"
        return {"crashed": why, "stderr": proc.stderr[-2000:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------------------------
# report


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (Linux) with its family and model numbers (a VM
    may show only "AMD EPYC": family 23 is Zen 1/2, 25 is Zen 3/4), else what ``platform`` knows."""
    fields = {}
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "cpu family", "model") and key not in fields:
                    fields[key] = value.strip()
                if not line.strip() and fields:
                    break  # the first processor's block is enough
    except OSError:
        pass
    if "model name" not in fields:
        return platform.processor() or platform.machine() or "unknown"
    if "cpu family" in fields and "model" in fields:
        return f"{fields['model name']} (family {fields['cpu family']}, model {fields['model']})"
    return fields["model name"]


def machine_info(threads: int) -> dict:
    import numpy as np
    import scipy
    import torch
    import vesin

    cpu = cpu_model()
    return {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "threads": threads,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "vesin": getattr(vesin, "__version__", "unknown"),
    }


def compact_json(payload) -> str:
    """``payload`` as indented JSON with every list of numbers on one line (thousands of samples)."""
    text = json.dumps(payload, indent=2)
    return re.sub(r"\[\s+([-+0-9.eE,\s]+?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text)


def us_per_particle(seconds: list[float], n: int) -> float:
    return statistics.median(seconds) / n * 1e6


def markdown(results: list[dict], info: dict, quick: bool) -> str:
    lines = [
        f"# Neighbour search benchmark{' (quick)' if quick else ''}",
        "",
        f"{info['date']} · {info['cpu']} · {info['threads']} thread(s) · torch {info['torch']} · "
        f"scipy {info['scipy']} · vesin {info['vesin']} · Python {info['python']}",
        "",
        f"Jittered lattice (dx = {DX:g}, jitter ±{JITTER / DX:g} dx), cutoff = {CUTOFF / DX:g} dx, float64, "
        "free space. Times: median µs per particle after a warm-up; `at` = `pairs.at(x)` re-evaluation. "
        "Peak = extra resident memory of one build in a fresh process (output included). "
        f"Allocator: {ALLOCATORS[info['allocator']]}.",
        "",
        "| d | N | pairs/particle | method | build µs/particle | at µs/particle | peak MiB | repeats |",
        "|---|---:|---:|---|---:|---:|---:|---:|",
    ]
    for r in results:
        for method in METHODS:
            m = r["methods"][method]
            at = f"{m['at_us_per_particle']:.3f}" if "at_us_per_particle" in m else "–"
            mem = m.get("peak_extra_mib")  # None: not measured
            mem_s = "–" if mem is None else (f"{mem:.0f}" if m.get("peak_exact", True) else f"~{mem:.0f}")
            build = f"{m['build_us_per_particle']:.3f}" if "build_us_per_particle" in m else f"crashed ({m['crashed']})"
            lines.append(
                f"| {r['dim']} | {r['n']} | {r['pairs_per_particle']:.2f} | {LABELS[method]} | "
                f"{build} | {at} | {mem_s} | {r['repeats']} |"
            )
    lines.append("")
    paired = [r for r in results if "paired_win_fraction" in r]
    if paired:
        lines.append("Repeats in which the search-order build was faster than the cKDTree call of the same repeat: "
                     + ", ".join(f"{r['dim']}D N={r['n']}: {100 * r['paired_win_fraction']:.0f} %" for r in paired)
                     + ".")
        lines.append("")
    if any("crashed" in r["methods"][m] for r in results for m in METHODS):
        lines.append("vesin 0.6.2 crashes (SIGFPE) on large flat systems: with more than 1e5 cells its cell list "
                     "rescales the cell counts, and a 2D system (one cell in z) gets 0 cells in z, then divides "
                     "by zero.")
        lines.append("")
    lines.append(f"1-min load average at start: {info['load_at_start']:.2f}.")
    busy = ", ".join(f"{r['dim']}D N={r['n']}: {r['busy_cores_other']:.2f} / {r['busy_cores_other_during']:.2f}"
                     for r in results)
    lines.append(f"Cores used by other processes just before / while timing each size: {busy} "
                 f"(above {LOAD_WARN} the times of that size are suspect; torch's thread pool suffers most).")
    lines.append("")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run (seconds)")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="output folder")
    parser.add_argument("--threads", type=int, default=2, help="threads for torch and vesin (default 2)")
    parser.add_argument("--wait-quiet", type=float, default=0.0, metavar="SECONDS",
                        help="before timing each size, wait up to SECONDS for other processes to go idle")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    parser.add_argument("--allocator", choices=sorted(ALLOCATORS), default="retain",
                        help="retain: call torchsph.retain_freed_memory() first, as the torchsph command line "
                             "(default); default: glibc's default allocator")
    parser.add_argument("--worker", choices=METHODS, help=argparse.SUPPRESS)
    parser.add_argument("--dim", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    if args.worker:
        memory_worker(args.worker, args.dim, args.n, args.threads, args.allocator)
        return 0

    import torch

    use_allocator(args.allocator)
    torch.set_num_threads(args.threads)
    info = machine_info(args.threads)
    info["allocator"] = args.allocator
    print(f"{info['cpu']}, {info['cpu_count']} CPUs, {args.threads} thread(s), torch {info['torch']}", flush=True)
    info["load_at_start"] = warn_if_loaded("start")

    sizes = QUICK_SIZES if args.quick else FULL_SIZES
    results = []
    t_start = time.perf_counter()
    for dim in (2, 3):
        for n_target in sizes[dim]:
            # Peak memory first, each build in a fresh process. The vesin run doubles as a crash
            # probe: vesin 0.6.2 dies with SIGFPE on large flat (2D) systems, see docs/performance.md §3
            # in the output; such a size then has no vesin numbers.
            memory = {}
            measure = not args.no_memory and (not args.quick or n_target == sizes[dim][-1])
            for method in METHODS:
                if measure or method == "vesin":
                    memory[method] = measure_memory(method, dim, n_target, args.threads, args.allocator)
                    if "crashed" in memory[method]:
                        print(f"NOTE: {method} crashed for {dim}D N~{n_target} ({memory[method]['crashed']})",
                              flush=True)
                        if method != "vesin":
                            abort(f"{method} crashed:\n{memory[method]['stderr']}")
            methods = [m for m in METHODS if "crashed" not in memory.get(m, {})]

            work = Workload(dim, n_target, args.threads)
            n = work.n
            checked = n <= CHECK_MAX_N
            if checked:
                check_agreement(work, methods)
            repeats = repeats_for(n, args.quick)
            load = load_average()
            others = busy_cores()
            waited = time.perf_counter()
            while others > LOAD_WARN and time.perf_counter() - waited < args.wait_quiet:
                print(f"  waiting for a quiet machine ({others:.2f} cores busy elsewhere)", flush=True)
                others = busy_cores(2.0)
            if others > LOAD_WARN:
                print(f"WARNING: other processes keep {others:.2f} cores busy before timing {dim}D N={n}; "
                      "timings may be noisy", flush=True)
            with ForeignLoad() as foreign:
                samples, num_pairs = time_methods(work, repeats, methods, span_for(args.quick))
            repeats = len(samples["at"])
            if foreign.value > LOAD_WARN:
                print(f"WARNING: other processes used {foreign.value:.2f} cores while {dim}D N={n} was timed",
                      flush=True)
            entry = {"dim": dim, "n_target": n_target, "n": n, "num_pairs": num_pairs,
                     "pairs_per_particle": num_pairs / n, "checked": checked, "repeats": repeats,
                     "span_s": span_for(args.quick),
                     "load_before": load, "busy_cores_other": others,
                     "busy_cores_other_during": foreign.value, "methods": {}}
            if "torchsph_sorted" in samples and "scipy" in samples:
                wins = [a < b for a, b in zip(samples["torchsph_sorted"], samples["scipy"])]
                entry["paired_win_fraction"] = sum(wins) / len(wins)
            for method in METHODS:
                m = entry["methods"][method] = {"label": LABELS[method]}
                if method in samples:
                    m["build_s"] = [round(t, 7) for t in samples[method]]  # 0.1 µs
                    m["build_us_per_particle"] = us_per_particle(samples[method], n)
                else:
                    m["crashed"] = memory[method]["crashed"]
                if measure and "extra_mib" in memory.get(method, {}):
                    m["peak_extra_mib"] = memory[method]["extra_mib"]
                    m["peak_exact"] = memory[method]["exact"]
            for method, at_name in (("torchsph", "at"), ("torchsph_sorted", "at_sorted")):
                entry["methods"][method]["at_s"] = [round(t, 7) for t in samples[at_name]]
                entry["methods"][method]["at_us_per_particle"] = us_per_particle(samples[at_name], n)
            del work, samples
            gc.collect()
            results.append(entry)
            ms = entry["methods"]
            print(f"{dim}D N={n:>8d}  pairs/particle {entry['pairs_per_particle']:6.2f}  "
                  + "  ".join(f"{m} {ms[m].get('build_us_per_particle', float('nan')):.3f}" for m in METHODS)
                  + f"  at {ms['torchsph']['at_us_per_particle']:.3f}/{ms['torchsph_sorted']['at_us_per_particle']:.3f}"
                  + f"  µs/particle  ({time.perf_counter() - t_start:.0f} s)", flush=True)

    info["load_at_end"] = load_average()
    info["wall_s"] = time.perf_counter() - t_start
    table = markdown(results, info, args.quick)
    print()
    print(table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = "neighbours" + ("_default_allocator" if args.allocator == "default" else "") + (
        "_quick" if args.quick else "")
    from torchsph.neighbours import default_rows_per_cutoff

    payload = {"machine": info, "workload": {"dx": DX, "cutoff": CUTOFF, "jitter": JITTER, "seed": SEED,
                                             "dtype": "float64", "domain": None,
                                             "rows_per_cutoff": {d: default_rows_per_cutoff(d) for d in (2, 3)}},
               "results": results}
    atomic_write_text(out / f"{stem}.json", compact_json(payload) + "\n")
    atomic_write_text(out / f"{stem}.md", table)
    print(f"wrote {out / (stem + '.json')} and {out / (stem + '.md')}  ({info['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
