#!/usr/bin/env python
"""Every bad input and fault a hostile user can try, run against the ``torchsph`` command; a table of answers.

    .venv/bin/python benchmarks/reliability.py            # about 10 minutes on 2 cores
    .venv/bin/python benchmarks/reliability.py --only run-flags,scene-files

Each input runs as its own process (``python -m torchsph ...``) in a fresh working directory with a
time limit, so a hang is caught as a hang. For each one the table gives what a user should get and
what came back:

- a bad input: exit status 2, exactly one line on stderr starting ``torchsph``, naming the flag or key
  as written, no traceback, and nothing written (the directory holds the same files afterwards);
- a good input: exit status 0 (short settings: ``--max-steps 2``);
- a fault (``kill -9`` or SIGINT part-way, then the same command with ``--resume`` or again): the
  result bitwise equal to an uninterrupted run, no trajectory lost or duplicated.

The table goes to ``benchmarks/results/reliability.md`` (and ``.json``), which
``benchmarks/docs_tables.py`` copies into ``docs/reliability.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from neighbours import cpu_model  # the script's own folder is on sys.path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
TIME_LIMIT_S = 180.0  # a hang is a run that outlives this; every input here finishes in seconds

SMALL_RUN = ["--resolution", "8", "--max-steps", "2", "--quiet"]
TGV_RECIPE = str(ROOT / "datasets" / "tgv2d" / "recipe.toml")

CUSTOM_BASE = """\
scene = "custom"
dimension = 2
spacing = 0.05
gravity = [0.0, -9.81]
rest_density = 1000.0
viscosity = 1e-6
t_end = 0.05
[domain]
lower = [0.0, 0.0]
upper = [1.0, 1.0]
[[fluid]]
shape = "box"
lower = [0.0, 0.0]
upper = [0.4, 0.4]
[[wall]]
shape = "tank"
lower = [0.0, 0.0]
upper = [1.0, 1.0]
"""

POLYGON_WALL = """
[[wall]]
shape = "polygon"
vertices = {vertices}
"""

TINY_RECIPE = """\
scene = "taylor-green"
resolution = 8
[solver]
integrator = "symplectic-euler"
[dataset]
name = "2D_TGV_64_tiny"
dt = 0.01
write_every = 2
t_end = 0.2
seed = 7
max_extra_seeds = 2
[dataset.splits]
train = 1
valid = 1
test = 1
[dataset.initial]
jitter = 0.1
relax_iterations = 3
"""


def _recipe(**changes: str) -> str:
    """The tiny recipe with ``key = value`` lines of ``[dataset]`` replaced (value ``None``: removed)."""
    lines = []
    for line in TINY_RECIPE.splitlines():
        key = line.split("=")[0].strip()
        if key in changes:
            if changes[key] is not None:
                lines.append(f"{key} = {changes[key]}")
            continue
        lines.append(line)
    return "\n".join(lines) + "\n"


def _custom(replace: dict[str, str] | None = None, append: str = "") -> str:
    text = CUSTOM_BASE
    for old, new in (replace or {}).items():
        assert old in text, old
        text = text.replace(old, new, 1)
    return text + append


@dataclass
class Case:
    """One thing a user tries.

    Attributes:
        group: the table section.
        what: what the user did, as a reader would say it.
        argv: arguments after ``python -m torchsph``.
        expect: ``"error"`` (exit 2, one clear line), ``"runs"`` (exit 0) or ``"blow-up"`` (exit 1,
            one line with the step).
        named: text the error line must contain (the flag or key as the user wrote it).
        files: files written into the working directory first, name to text (bytes for binary).
        before: extra commands (argv lists) run first, e.g. to leave a run file from another config.
    """

    group: str
    what: str
    argv: list[str]
    expect: str = "error"
    named: str = ""
    files: dict[str, str | bytes] = field(default_factory=dict)
    before: list[list[str]] = field(default_factory=list)


def _cases() -> list[Case]:
    c: list[Case] = []
    add = c.append

    g = "run-flags"
    for value in ("inf", "-inf", "nan", "0", "-1", "abc", "1e999"):
        add(Case(g, f"--t-end {value}", ["run", "dam-break", "--t-end", value, *SMALL_RUN], named="--t-end"))
    add(Case(g, "--t-end=-inf", ["run", "dam-break", "--t-end=-inf", *SMALL_RUN], named="--t-end"))
    for value in ("0", "-5", "x", "1.5"):
        add(Case(g, f"--frames {value}", ["run", "dam-break", "--frames", value, *SMALL_RUN], named="--frames"))
    for value in ("-3", "x"):
        add(Case(g, f"--max-steps {value}", ["run", "dam-break", "--resolution", "8", "--max-steps", value,
                                              "--quiet"], named="--max-steps"))
    for value in ("0", "-5", "1.5", "two"):
        add(Case(g, f"--resolution {value}", ["run", "dam-break", "--resolution", value, "--max-steps", "2",
                                              "--quiet"], named="--resolution"))
    add(Case(g, "--resolution 2 (below the case's minimum)", ["run", "dam-break", "--resolution", "2",
                                                              "--max-steps", "2", "--quiet"], named="resolution"))
    add(Case(g, "--resolution 100000 (far more memory than the machine has)",
             ["run", "dam-break", "--resolution", "100000", "--max-steps", "2", "--quiet"], named="memory"))
    add(Case(g, "--integrator leapfrog", ["run", "dam-break", "--integrator", "leapfrog", *SMALL_RUN],
             named="--integrator"))
    add(Case(g, "--kernel gauss", ["run", "dam-break", "--kernel", "gauss", *SMALL_RUN], named="--kernel"))
    add(Case(g, "--dtype float16", ["run", "dam-break", "--dtype", "float16", *SMALL_RUN], named="--dtype"))
    add(Case(g, "--device cuda:0 (no GPU)", ["run", "dam-break", "--device", "cuda:0", *SMALL_RUN],
             named="--device"))
    add(Case(g, "--device tpu", ["run", "dam-break", "--device", "tpu", *SMALL_RUN], named="--device"))
    add(Case(g, "--frame 10 (misspelt flag)", ["run", "dam-break", "--frame", "10", *SMALL_RUN],
             named="--frames"))
    add(Case(g, "--resolutoin 8 (misspelt flag)", ["run", "dam-break", "--resolutoin", "8", "--max-steps", "2"],
             named="--resolution"))
    add(Case(g, "no scene given", ["run"], named="scene"))
    add(Case(g, "rn dam-break (misspelt command)", ["rn", "dam-break"], named="run"))
    add(Case(g, "dam-brake (misspelt scene)", ["run", "dam-brake", *SMALL_RUN], named="dam-break"))
    add(Case(g, "taylorgreen (misspelt scene)", ["run", "taylorgreen", *SMALL_RUN], named="taylor-green"))
    add(Case(g, "a scene name that is nothing like one", ["run", "qqqq", *SMALL_RUN], named="qqqq"))
    add(Case(g, "the default dam break, shortened", ["run", "dam-break", *SMALL_RUN], expect="runs"))
    add(Case(g, "--print-config", ["run", "dam-break", "--print-config"], expect="runs"))

    g = "paths"
    add(Case(g, "run an empty directory", ["run", "empty", *SMALL_RUN], named="empty"))
    add(Case(g, "run a directory holding one scene file", ["run", "scenedir", "--max-steps", "2", "--quiet"],
             expect="runs", files={"scenedir/drop.toml": _custom()}))
    add(Case(g, "run a missing scene file", ["run", "missing.toml", *SMALL_RUN], named="missing.toml"))
    add(Case(g, "--out an existing directory", ["run", "dam-break", "--out", "empty", *SMALL_RUN], named="--out"))
    add(Case(g, "--out under a regular file", ["run", "dam-break", "--out", "junk.h5/run.h5", *SMALL_RUN],
             named="--out"))
    add(Case(g, "--out over a run of another config", ["run", "dam-break", "--out", "r.h5", "--t-end", "0.02",
                                                         *SMALL_RUN], named="--overwrite",
             before=[["run", "dam-break", "--out", "r.h5", *SMALL_RUN]]))
    add(Case(g, "--out over a run of the same config (reruns in place)",
             ["run", "dam-break", "--out", "r.h5", *SMALL_RUN], expect="runs",
             before=[["run", "dam-break", "--out", "r.h5", *SMALL_RUN]]))
    add(Case(g, "--out over a run of another config, with --overwrite",
             ["run", "dam-break", "--out", "r.h5", "--t-end", "0.02", "--overwrite", *SMALL_RUN], expect="runs",
             before=[["run", "dam-break", "--out", "r.h5", *SMALL_RUN]]))
    add(Case(g, "--resume with nothing to resume (starts at t = 0)",
             ["run", "dam-break", "--out", "r.h5", "--resume", *SMALL_RUN], expect="runs"))
    add(Case(g, "dataset on an empty directory", ["dataset", "empty", "--out", "data", "--quiet"], named="empty"))
    add(Case(g, "dataset on a missing recipe", ["dataset", "missing.toml", "--out", "data", "--quiet"],
             named="missing.toml"))
    add(Case(g, "dataset --out a regular file", ["dataset", TGV_RECIPE, "--out", "junk.h5", "--quiet"],
             named="--out"))
    for command in ("plot", "render"):
        add(Case(g, f"{command} a file that is not HDF5", [command, "junk.h5", "--quiet"], named="junk.h5"))
        add(Case(g, f"{command} a truncated HDF5 file", [command, "truncated.h5", "--quiet"], named="truncated.h5"))
        add(Case(g, f"{command} a missing file", [command, "missing.h5", "--quiet"], named="missing.h5"))
        add(Case(g, f"{command} a directory", [command, "empty", "--quiet"], named="empty"))
        add(Case(g, f"{command} an HDF5 file that is not a run file", [command, "whole.h5", "--quiet"],
                 named="whole.h5"))
    add(Case(g, "render --fps 0", ["render", "whole.h5", "--fps", "0", "--quiet"], named="--fps"))
    add(Case(g, "render --fps inf", ["render", "whole.h5", "--fps", "inf", "--quiet"], named="--fps"))
    add(Case(g, "render --out movie.txt", ["render", "whole.h5", "--out", "movie.txt", "--quiet"], named="--out"))
    add(Case(g, "plot --out an existing directory", ["plot", "whole.h5", "--out", "empty", "--quiet"],
             named="--out"))

    g = "scene-files"

    def scene(what: str, text: str | bytes, named: str, expect: str = "error") -> None:
        add(Case(g, what, ["run", "s.toml", "--max-steps", "2", "--quiet", "--out", "s.h5"], expect=expect,
                 named=named, files={"s.toml": text}))

    scene("a valid custom scene", _custom(), "", expect="runs")
    scene("an empty file", "", "scene")
    scene("not TOML", "this is = = not toml [[[\n", "s.toml")
    scene("binary bytes", bytes(range(256)), "s.toml")
    scene("unknown scene name", 'scene = "dam-brak"\n', "dam-break")
    scene("misspelt top-level key", _custom({"spacing = 0.05": "spacnig = 0.05"}), "spacing")
    scene("unknown table", _custom(append="\n[solverr]\ncfl = 0.1\n"), "solver")
    scene("misspelt solver key", _custom(append="\n[solver]\ncfll = 0.1\n"), "cfl")
    scene("spacing as text", _custom({"spacing = 0.05": 'spacing = "fine"'}), "spacing")
    scene("spacing negative", _custom({"spacing = 0.05": "spacing = -0.05"}), "spacing")
    scene("spacing zero", _custom({"spacing = 0.05": "spacing = 0.0"}), "spacing")
    scene("spacing nan", _custom({"spacing = 0.05": "spacing = nan"}), "spacing")
    scene("spacing so small the lattice has 10^12 points", _custom({"spacing = 0.05": "spacing = 1e-6"}),
          "spacing")
    scene("t_end inf", _custom({"t_end = 0.05": "t_end = inf"}), "t_end")
    scene("t_end negative", _custom({"t_end = 0.05": "t_end = -1.0"}), "t_end")
    scene("rest_density negative", _custom({"rest_density = 1000.0": "rest_density = -1.0"}), "rest_density")
    scene("viscosity negative", _custom({"viscosity = 1e-6": "viscosity = -1e-6"}), "viscosity")
    scene("gravity of the wrong dimension", _custom({"gravity = [0.0, -9.81]": "gravity = [0.0, -9.81, 0.0]"}),
          "gravity")
    scene("gravity not finite", _custom({"gravity = [0.0, -9.81]": "gravity = [0.0, inf]"}), "gravity")
    scene("dimension 4", _custom({"dimension = 2": "dimension = 4"}), "dimension")
    scene("domain upper below lower", _custom({"upper = [1.0, 1.0]\n[[fluid]]": "upper = [-1.0, 1.0]\n[[fluid]]"}),
          "upper")
    scene("fluid block outside the domain",
          _custom({'lower = [0.0, 0.0]\nupper = [0.4, 0.4]': 'lower = [2.0, 2.0]\nupper = [2.4, 2.4]'}), "fluid")
    scene("fluid block of zero size",
          _custom({'lower = [0.0, 0.0]\nupper = [0.4, 0.4]': 'lower = [0.2, 0.2]\nupper = [0.2, 0.4]'}), "fluid")
    scene("unknown fluid shape", _custom({'shape = "box"': 'shape = "blob"'}), "shape")
    scene("box fluid without upper", _custom({'upper = [0.4, 0.4]\n': ''}), "upper")
    scene("self-intersecting polygon wall",
          _custom(append=POLYGON_WALL.format(vertices="[[0.6, 0.6], [0.8, 0.6], [0.6, 0.7], [0.7, 0.8]]")),
          "vertices")
    scene("polygon wall with 2 vertices",
          _custom(append=POLYGON_WALL.format(vertices="[[0.6, 0.6], [0.9, 0.9]]")), "vertices")
    scene("polygon wall of zero area",
          _custom(append=POLYGON_WALL.format(vertices="[[0.6, 0.6], [0.7, 0.7], [0.8, 0.8]]")), "vertices")
    scene("polygon wall with a repeated vertex",
          _custom(append=POLYGON_WALL.format(vertices="[[0.6, 0.6], [0.9, 0.6], [0.9, 0.6], [0.6, 0.9]]")),
          "vertices")
    scene("polygon wall with a nan vertex",
          _custom(append=POLYGON_WALL.format(vertices="[[0.6, 0.6], [0.9, nan], [0.6, 0.9]]")), "vertices")
    scene("solver cfl 5", _custom(append="\n[solver]\ncfl = 5.0\n"), "cfl")
    scene("solver kernel unknown", _custom(append='\n[solver]\nkernel = "gauss"\n'), "kernel")
    scene("solver integrator unknown", _custom(append='\n[solver]\nintegrator = "leapfrog"\n'), "integrator")
    scene("solver dtype float16", _custom(append='\n[solver]\ndtype = "float16"\n'), "dtype")
    scene("output frames 0", _custom(append="\n[output]\nframes = 0\n"), "frames")
    scene("output frames as text", _custom(append='\n[output]\nframes = "many"\n'), "frames")
    scene("dam-break resolution as text", 'scene = "dam-break"\nresolution = "ten"\n', "resolution")
    scene("dam-break resolution negative", 'scene = "dam-break"\nresolution = -3\n', "resolution")
    scene("dam-break misspelt key", 'scene = "dam-break"\nresolutoin = 8\n', "resolution")
    scene("taylor-green reynolds zero", 'scene = "taylor-green"\nresolution = 8\nreynolds = 0.0\n', "reynolds")
    add(Case(g, "solver.dt 20x the stability limit (warned, then blows up)",
             ["run", "s.toml", "--t-end", "0.2", "--quiet", "--out", "s.h5"], expect="blow-up", named="step",
             files={"s.toml": 'scene = "dam-break"\nresolution = 8\n[solver]\ndt = 0.01\n'}))

    g = "recipes"

    def recipe(what: str, text: str, named: str, extra: tuple[str, ...] = (), expect: str = "error") -> None:
        add(Case(g, what, ["dataset", "r.toml", "--out", "data", "--quiet", *extra], expect=expect, named=named,
                 files={"r.toml": text}))

    recipe("the tiny recipe", TINY_RECIPE, "", expect="runs")
    recipe("no [dataset] table", TINY_RECIPE.split("[dataset]")[0], "dataset")
    recipe("misspelt [dataset] key", _recipe(write_every=None) + "writeevery = 2\n", "write_every")
    recipe("write_every 0", _recipe(write_every="0"), "write_every")
    recipe("dt negative", _recipe(dt="-0.01"), "dt")
    recipe("t_end shorter than one frame", _recipe(t_end="0.001"), "t_end")
    recipe("split count negative", _recipe(train="-1"), "train")
    recipe("split count as text", _recipe(train='"many"'), "train")
    recipe("seed negative", _recipe(seed="-4"), "seed")
    recipe("unknown case", TINY_RECIPE.replace('"taylor-green"', '"taylor-gren"'), "taylor-green")
    recipe("--trajectories 2 (fewer than the splits)", TINY_RECIPE, "--trajectories", ("--trajectories", "2"))
    recipe("--workers 0", TINY_RECIPE, "--workers", ("--workers", "0"))
    recipe("--seed -1", TINY_RECIPE, "--seed", ("--seed", "-1"))
    recipe("--resolution 0", TINY_RECIPE, "--resolution", ("--resolution", "0"))
    recipe("--t-end -1", TINY_RECIPE, "--t-end", ("--t-end", "-1"))
    recipe("--t-end inf", TINY_RECIPE, "--t-end", ("--t-end", "inf"))
    recipe("--t-end 0.1 (fewer frames than one training window)", TINY_RECIPE, "--t-end", ("--t-end", "0.1"))
    recipe("--trajectories 3 --resolution 8 --t-end 0.16 (a quick small dataset)", TINY_RECIPE, "",
           ("--trajectories", "3", "--resolution", "8", "--t-end", "0.16"), expect="runs")
    return c


def _fixtures(directory: Path) -> None:
    """What every case's working directory starts with."""
    (directory / "empty").mkdir()
    (directory / "junk.h5").write_text("not an HDF5 file\n")
    with h5py.File(directory / "whole.h5", "w") as f:
        f["position"] = np.zeros((1000, 2))
    data = (directory / "whole.h5").read_bytes()
    (directory / "truncated.h5").write_bytes(data[: len(data) // 2])


def _listing(directory: Path) -> set[str]:
    return {p.relative_to(directory).as_posix() for p in directory.rglob("*")}


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("TORCHSPH_DEBUG", None)
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _torchsph(argv: list[str], cwd: Path, timeout: float = TIME_LIMIT_S) -> tuple[int | None, str, float]:
    """``(exit status or None for a hang, stderr, seconds)`` of ``python -m torchsph argv``."""
    start = time.perf_counter()
    try:
        done = subprocess.run([sys.executable, "-m", "torchsph", *argv], cwd=cwd, env=_env(), capture_output=True,
                              text=True, errors="replace", timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        err = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) else (exc.stderr or "")
        return None, err, time.perf_counter() - start
    return done.returncode, done.stderr, time.perf_counter() - start


@dataclass
class Answer:
    case: Case
    status: int | None
    first_line: str
    lines: int
    traceback: bool
    wrote: list[str]
    seconds: float
    lines_seen: list[str] = field(default_factory=list)

    @property
    def verdict(self) -> str:
        if self.status is None:
            return "HANG"
        if self.traceback:
            return "TRACEBACK"
        if self.case.expect == "runs":
            return "ok" if self.status == 0 else "FAILED"
        if self.case.expect == "blow-up":  # one line per warning, then the step's line; nothing written
            warned = all(line.startswith("torchsph: warning: ") for line in self.lines_seen[:-1])
            failed = bool(self.lines_seen) and self.lines_seen[-1].startswith("torchsph: simulation failed at step")
            if self.status != 1 or not (warned and failed):
                return "UNCLEAR"
            return "ok" if not self.wrote else "WROTE"
        if self.status == 0:
            return "ACCEPTED"
        clear = (self.status == 2 and self.lines == 1 and self.first_line.startswith("torchsph")
                 and self.case.named in self.first_line)
        if not clear:
            return "UNCLEAR"
        return "ok" if not self.wrote else "WROTE"


def _answer(case: Case) -> Answer:
    with tempfile.TemporaryDirectory(prefix="torchsph-reliability-") as tmp:
        cwd = Path(tmp)
        _fixtures(cwd)
        for name, text in case.files.items():
            path = cwd / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(text) if isinstance(text, bytes) else path.write_text(text)
        for argv in case.before:
            status, err, _ = _torchsph(argv, cwd)
            if status != 0:
                raise RuntimeError(f"set-up of {case.what!r} failed: {err.strip()[-300:]}")
        before = _listing(cwd)
        status, err, seconds = _torchsph(case.argv, cwd)
        after = _listing(cwd)
    lines = [line for line in err.splitlines() if line.strip()]
    wrote = sorted(after - before) if case.expect != "runs" else []
    first = lines[-1] if case.expect == "blow-up" and lines else (lines[0] if lines else "")
    return Answer(case, status, first, len(lines), "Traceback" in err, wrote, seconds, lines)


# ------------------------------------------------------------------ faults: kill, then resume

def _run_file_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every dataset of an HDF5 file, by path (attributes holding wall times are not compared)."""
    arrays: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: arrays.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return arrays


def _equal(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


def _kill_when(argv: list[str], cwd: Path, ready, sig: int, delay: float) -> tuple[int | None, str]:
    """Start ``argv``, send ``sig`` ``delay`` seconds after ``ready()`` first holds (polled); its exit status
    and stderr, status ``None`` when it finished before the signal (the point was not exercised)."""
    process = subprocess.Popen([sys.executable, "-m", "torchsph", *argv], cwd=cwd, env=_env(),
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + TIME_LIMIT_S
    while process.poll() is None and not ready() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(delay)
    if process.poll() is not None:
        _, err = process.communicate()
        return None, err
    process.send_signal(sig)
    _, err = process.communicate(timeout=TIME_LIMIT_S)
    return process.returncode, err


def _message(err: str) -> str:
    """The line torchsph printed (log warnings left out)."""
    lines = [line for line in err.splitlines() if line.strip()]
    return next((line for line in lines if line.startswith("torchsph")), lines[0] if lines else "")


@dataclass
class FaultResult:
    what: str
    signal: str
    at: str
    status: int | None
    message: str
    equal: bool | None
    lost: str


def _checkpoint_frames(path: Path) -> str:
    from torchsph.io.resume import checkpoint_path
    from torchsph.trajectory import LoopCheckpoint

    ckpt = checkpoint_path(path)
    if not ckpt.exists():
        return "before the first checkpoint"
    checkpoint = LoopCheckpoint.load(ckpt)
    return f"frame {checkpoint.frames}, step {checkpoint.step}"


def _run_faults(points: int) -> list[FaultResult]:
    from torchsph.io.resume import checkpoint_path
    from torchsph.trajectory import LoopCheckpoint

    frames = 24
    # A checkpoint after every frame, so a kill lands after a chosen checkpointed frame.
    argv = ["run", "dam-break", "--resolution", "10", "--t-end", "0.12", "--frames", str(frames), "--quiet",
            "--out", "r.h5", "--checkpoint-interval", "0"]
    results = []
    with tempfile.TemporaryDirectory(prefix="torchsph-faults-") as tmp:
        cwd = Path(tmp)
        status, err, _ = _torchsph(argv, cwd)
        if status != 0:
            raise RuntimeError(f"the uninterrupted run failed: {err.strip()[-300:]}")
        reference = _run_file_arrays(cwd / "r.h5")
        rng = np.random.default_rng(28)
        for sig in (signal.SIGKILL, signal.SIGINT):
            for target in sorted(rng.choice(np.arange(2, frames - 2), points, replace=False)):
                work = cwd / f"{sig.name}-{target}"
                work.mkdir()
                ckpt = checkpoint_path(work / "r.h5")

                def ready(ckpt=ckpt, target=int(target)) -> bool:
                    try:
                        return LoopCheckpoint.load(ckpt).frames >= target
                    except (OSError, ValueError):
                        return False

                code, err = _kill_when(argv, work, ready, sig, delay=float(rng.uniform(0.0, 0.05)))
                at = _checkpoint_frames(work / "r.h5") if code is not None else "finished first"
                status, err2, _ = _torchsph([*argv, "--resume"], work)
                equal = _equal(reference, _run_file_arrays(work / "r.h5")) if status == 0 else None
                leftovers = [p.name for p in work.iterdir() if p.suffix in (".partial", ".pt", ".lock")]
                results.append(FaultResult("run", sig.name, at, code, _message(err), equal,
                                           ", ".join(leftovers) or "nothing left over"))
    return results


def _dataset_arrays(directory: Path) -> dict[str, np.ndarray]:
    arrays = {}
    for split in ("train", "valid", "test"):
        for key, value in _run_file_arrays(directory / f"{split}.h5").items():
            arrays[f"{split}/{key}"] = value
    return arrays


def _dataset_faults(points: int) -> list[FaultResult]:
    argv = ["dataset", "r.toml", "--out", "2D_TGV_64_tiny", "--quiet"]
    results = []
    with tempfile.TemporaryDirectory(prefix="torchsph-faults-") as tmp:
        cwd = Path(tmp)
        (cwd / "r.toml").write_text(TINY_RECIPE)
        status, err, _ = _torchsph(argv, cwd)
        if status != 0:
            raise RuntimeError(f"the uninterrupted generation failed: {err.strip()[-300:]}")
        reference = _dataset_arrays(cwd / "2D_TGV_64_tiny")
        rng = np.random.default_rng(28)
        for sig in (signal.SIGKILL, signal.SIGINT):
            for committed in sorted(rng.choice(3, points, replace=points > 3)):
                work = cwd / f"{sig.name}-{committed}"
                work.mkdir(exist_ok=True)
                shutil.copy(cwd / "r.toml", work / "r.toml")
                trajectories = work / "2D_TGV_64_tiny" / "trajectories"

                def ready(trajectories=trajectories, committed=int(committed)) -> bool:
                    done = list(trajectories.glob("seed-*.h5")) if trajectories.exists() else []
                    return len([p for p in done if not p.name.endswith("-run.h5")]) >= committed and \
                        (committed > 0 or trajectories.exists())

                code, err = _kill_when(argv, work, ready, sig, delay=float(rng.uniform(0.0, 0.1)))
                done = sorted(p.name for p in trajectories.glob("seed-*.h5")) if trajectories.exists() else []
                at = f"{len(done)} of 3 trajectories committed" if code is not None else "finished first"
                if code is not None and (work / "2D_TGV_64_tiny" / "metadata.json").exists():
                    at = "after the merge (the dataset was complete)"
                status, err2, _ = _torchsph(argv, work)
                equal = None
                lost = "rerun failed: " + err2.strip()[-200:] if status != 0 else ""
                if status == 0:
                    again = _dataset_arrays(work / "2D_TGV_64_tiny")
                    equal = _equal(reference, again)
                    keys = [k.rsplit("/", 1)[0] for k in again if k.endswith("/position")]
                    lost = ("none lost or duplicated" if len(keys) == len(set(keys)) == 3
                            else f"trajectories {keys}")
                results.append(FaultResult("dataset", sig.name, at, code, _message(err), equal, lost))
    return results


# ------------------------------------------------------------------ the table

def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _markdown(answers: list[Answer], faults: list[FaultResult], machine: str, seconds: float) -> str:
    counts = {v: sum(a.verdict == v for a in answers) for v in
              ("ok", "TRACEBACK", "HANG", "ACCEPTED", "UNCLEAR", "WROTE", "FAILED")}
    out = [
        "# Reliability: bad inputs and faults",
        "",
        f"`benchmarks/reliability.py` on {machine}, {len(answers)} inputs, {seconds:.0f} s. Each input is its own "
        f"`python -m torchsph` process in a fresh directory, time limit {TIME_LIMIT_S:.0f} s.",
        "",
        "| inputs | ok | traceback | hang | silently accepted | unclear error | wrote files | failed to run |",
        "|---|---|---|---|---|---|---|---|",
        f"| {len(answers)} | {counts['ok']} | {counts['TRACEBACK']} | {counts['HANG']} | {counts['ACCEPTED']} | "
        f"{counts['UNCLEAR']} | {counts['WROTE']} | {counts['FAILED']} |",
        "",
        "Expected: a bad input exits with status 2 and one line on stderr naming the flag or key (the "
        "`named` column), writing nothing; a good one exits 0; a run that blows up exits 1 with one line per "
        "warning and one naming the step, writing nothing.",
    ]
    group = None
    for a in answers:
        if a.case.group != group:
            group = a.case.group
            out += ["", f"## {group}", "", "| input | expected | status | answer (its stderr line; a blow-up's last) | verdict |",
                    "|---|---|---|---|---|"]
        expected = {"runs": "runs", "blow-up": "warnings, then the blow-up's step (exit 1)"}.get(
            a.case.expect, f"error naming `{a.case.named}`")
        line = a.first_line if len(a.first_line) <= 160 else a.first_line[:157] + "..."
        status = "hang" if a.status is None else str(a.status)
        verdict = a.verdict if not a.wrote else f"{a.verdict} ({', '.join(a.wrote[:3])})"
        out.append(f"| {_cell(a.case.what)} | {_cell(expected)} | {status} | {_cell(line)} | {verdict} |")
    if faults:
        out += ["", "## Faults: interrupted, then the same command again (`--resume` for a run)", "",
                "| output | signal | interrupted at | exit status | its message | result bitwise equal to an "
                "uninterrupted one | left over / lost |", "|---|---|---|---|---|---|---|"]
        for f in faults:
            equal = {True: "yes", False: "NO", None: "not compared"}[f.equal]
            status = "-" if f.status is None else str(f.status)
            out.append(f"| {f.what} | {f.signal} | {f.at} | {status} | {_cell(f.message) or '(none)'} | {equal} | "
                       f"{_cell(f.lost)} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", help="comma-separated groups (run-flags, paths, scene-files, recipes, faults)")
    parser.add_argument("--points", type=int, default=3, help="kill points per signal and output (default 3)")
    parser.add_argument("--no-save", action="store_true", help="print only")
    args = parser.parse_args(argv)
    groups = set(args.only.split(",")) if args.only else None
    start = time.perf_counter()
    answers = []
    for case in _cases():
        if groups is not None and case.group not in groups:
            continue
        answer = _answer(case)
        print(f"{answer.verdict:10s} {case.group:12s} {case.what}: {answer.first_line[:120]}", flush=True)
        answers.append(answer)
    faults: list[FaultResult] = []
    if groups is None or "faults" in groups:
        faults = _run_faults(args.points) + _dataset_faults(args.points)
        for f in faults:
            print(f"fault {f.what} {f.signal} at {f.at}: exit {f.status}, equal {f.equal}, {f.lost}", flush=True)
    machine = f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    text = _markdown(answers, faults, machine, time.perf_counter() - start)
    print(text)
    if not args.no_save and groups is None:
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "reliability.md").write_text(text)
        rows = [{"group": a.case.group, "input": a.case.what, "argv": a.case.argv, "expect": a.case.expect,
                 "named": a.case.named, "status": a.status, "first_line": a.first_line, "lines": a.lines,
                 "traceback": a.traceback, "wrote": a.wrote, "seconds": round(a.seconds, 2),
                 "verdict": a.verdict} for a in answers]
        faults_rows = [f.__dict__ for f in faults]
        (RESULTS / "reliability.json").write_text(json.dumps({"machine": machine, "inputs": rows,
                                                              "faults": faults_rows}, indent=1) + "\n")
    bad = [a for a in answers if a.verdict != "ok"] + [f for f in faults if f.equal is not True and
                                                       f.at != "finished first"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
