"""Helpers of the fault-injection tests (tests/io/test_faults.py, tests/datasets/test_dataset_faults.py):
interrupting a ``python -m torchsph`` subprocess at a polled point, running one under a file size
limit, making a function fail on its k-th call, and comparing HDF5 files dataset by dataset."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def cli_env() -> dict[str, str]:
    """This worktree's package, and the thread count of this process: reductions add up in the same order."""
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": str(torch.get_num_threads()),
            "TORCHSPH_DEBUG": ""}


class Interrupted:
    """What one interrupted process did: ``landed`` is False when it ended before the signal was sent."""

    def __init__(self, landed: bool, returncode: int, stderr: str) -> None:
        self.landed, self.returncode, self.stderr = landed, returncode, stderr


def interrupt_when(argv: list[str], ready: Callable[[], bool], sig: int, *, delay: float = 0.0,
                   timeout: float = 120.0) -> Interrupted:
    """Start ``python -m torchsph ARGV``, send ``sig`` ``delay`` seconds after ``ready()`` (polled), wait
    for the end."""
    proc = subprocess.Popen([sys.executable, "-m", "torchsph", *argv], env=cli_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + timeout
        while proc.poll() is None and not ready():
            assert time.monotonic() < deadline, f"the kill point was not reached in {timeout} s"
            time.sleep(0.005)
        time.sleep(delay)
        landed = proc.poll() is None
        if landed:
            os.kill(proc.pid, sig)
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return Interrupted(landed, proc.returncode, err)


#: ``python LIMITED.py BYTES ARGV...``: torchsph's command line with files limited to BYTES and SIGXFSZ
#: ignored, so that a write past the limit fails with EFBIG as on a full disk (no root needed).
LIMITED = """
import resource, runpy, signal, sys
limit = int(sys.argv[1])
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
sys.argv = ["torchsph"] + sys.argv[2:]
runpy.run_module("torchsph", run_name="__main__", alter_sys=True)
"""


def run_limited(limit: int, argv: list[str], scratch: Path) -> subprocess.CompletedProcess:
    """``python -m torchsph ARGV`` with every file it writes limited to ``limit`` bytes."""
    script = scratch / "limited.py"
    script.write_text(LIMITED)
    return subprocess.run([sys.executable, str(script), str(limit), *argv], env=cli_env(), capture_output=True,
                          text=True, timeout=300)


def fail_at(monkeypatch, target, name: str, call: int, error: BaseException,
            when: Callable[..., bool] | None = None) -> list[int]:
    """Make ``target.name`` raise ``error`` on its call number ``call`` (0-based), counting only the calls
    whose arguments satisfy ``when`` (default all); the calls counted."""
    original = getattr(target, name)
    calls = [0]

    def failing(*args, **kwargs):
        if when is None or when(*args, **kwargs):
            calls[0] += 1
            if calls[0] - 1 == call:
                raise error
        return original(*args, **kwargs)

    monkeypatch.setattr(target, name, failing)
    return calls


def assert_same_h5(a: Path, b: Path, *, unequal: dict[str, tuple[str, ...]] | None = None) -> None:
    """Every dataset of ``a`` and ``b`` equal (``np.array_equal``, same dtype and shape) and every attribute
    equal; an attribute named in ``unequal`` is JSON whose listed keys are left out (wall times), or,
    mapped to ``()``, left out itself when it is not JSON."""
    unequal = unequal or {}

    def attrs(obj) -> dict:
        out = {}
        for key, value in obj.attrs.items():
            if key in unequal:
                try:
                    value = {k: v for k, v in json.loads(value).items() if k not in unequal[key]}
                except (TypeError, ValueError):
                    continue
            out[key] = value.tolist() if isinstance(value, np.ndarray) else value
        return out

    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        names_a, names_b = [], []
        fa.visit(names_a.append)
        fb.visit(names_b.append)
        assert sorted(names_a) == sorted(names_b), (a, b)
        assert attrs(fa) == attrs(fb), (a, b)
        for name in names_a:
            x, y = fa[name], fb[name]
            assert isinstance(x, h5py.Dataset) == isinstance(y, h5py.Dataset), name
            assert attrs(x) == attrs(y), name
            if isinstance(x, h5py.Dataset):
                assert x.dtype == y.dtype and x.shape == y.shape, name
                assert np.array_equal(x[()], y[()]), name


def leftovers(directory: Path) -> list[str]:
    """Partial files, checkpoints and temporaries under ``directory`` (recursively)."""
    return sorted(str(p.relative_to(directory)) for p in directory.rglob("*")
                  if p.name.endswith((".partial", ".resume.pt")) or ".tmp-" in p.name)
