"""What every per-peer runner shares: the spec it is given, frame recording, the wall-time budget
and the npz it writes.

Imported by the runners inside each peer's own venv, so it needs nothing beyond the standard
library and numpy (any version).

Protocol: ``<venv>/bin/python runners/<peer>.py SPEC.json OUT.npz``. SPEC.json (written by
``run.py``) holds the case (``dam-break`` or ``taylor-green``), the scheme, the geometry and
physical parameters in SI units, ``frame_times`` [s], ``t_end`` [s], ``threads`` and ``budget_s``.
OUT.npz holds ``times [F]``, ``positions [F, N_fluid, 2]`` (float32, fluid particles only),
``velocities [F, N_fluid, 2]`` for Taylor–Green, and ``meta`` (a JSON string: steps, loop_s,
setup_s, t_reached, completed, support_radius, versions, notes, error).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import traceback

import numpy as np


def read_spec(argv: list[str] | None = None) -> tuple[dict, str]:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        raise SystemExit("usage: runner.py SPEC.json OUT.npz")
    with open(argv[0]) as fh:
        return json.load(fh), argv[1]


def lattice(lower, upper, spacing: float) -> np.ndarray:
    """Cell-centred lattice ``lower + (k + 1/2) spacing`` filling [lower, upper] (torchsph's
    ``lattice_block``: count per axis ``round((upper - lower) / spacing)``, x fastest)."""
    axes = [lo + (np.arange(int(round((hi - lo) / spacing))) + 0.5) * spacing for lo, hi in zip(lower, upper)]
    grid = np.meshgrid(*axes, indexing="xy")
    return np.stack([g.reshape(-1) for g in grid], axis=1)


def wall_layers(lower, upper, spacing: float, layers: int, open_top: bool = True) -> np.ndarray:
    """``layers`` lattice layers around the box [lower, upper] (torchsph's ``wall_layers_around``)."""
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    thick = layers * spacing
    outer_lo, outer_hi = lo - thick, hi + thick
    if open_top:
        outer_hi[-1] = hi[-1]
    pts = lattice(outer_lo, outer_hi, spacing)
    inside = ((pts > lo) & (pts < hi)).all(axis=1)
    return pts[~inside]


class Recorder:
    """Keeps the frames at the requested times: a frame is taken at the first call whose time is
    at or past the next requested time (codes with adaptive steps land a little after it; the
    actual time is stored). Also enforces the wall-time budget."""

    def __init__(self, spec: dict, *, with_velocity: bool) -> None:
        self.frame_times = sorted(float(t) for t in spec["frame_times"])
        self.t_end = float(spec["t_end"])
        self.budget_s = float(spec.get("budget_s") or math.inf)
        self.with_velocity = with_velocity
        self.times: list[float] = []
        self.positions: list[np.ndarray] = []
        self.velocities: list[np.ndarray] = []
        self.next = 0
        self.steps = 0
        self.t = 0.0
        self.loop_start: float | None = None
        self.loop_s = 0.0
        self.stopped_by_budget = False
        # tolerance for "at" a requested time: codes with fixed dt land within float error of it
        self.eps = 1e-9 * max(1.0, self.t_end)
        # a partial npz every few frames, so a run that dies (segfault) still leaves its frames
        self.partial_path = spec.get("partial_path")
        self.meta: dict = {}

    def wants(self, t: float) -> bool:
        return self.next < len(self.frame_times) and t >= self.frame_times[self.next] - self.eps

    def record(self, t: float, position, velocity=None) -> None:
        """Store one frame (fluid particles only, [N, 2]); skips requested times already passed."""
        self.times.append(float(t))
        self.positions.append(np.asarray(position, dtype=np.float32)[:, :2].copy())
        if self.with_velocity:
            self.velocities.append(np.asarray(velocity, dtype=np.float32)[:, :2].copy())
        while self.wants(t):
            self.next += 1
        if self.partial_path and len(self.times) % 10 == 0:
            write_npz(self.partial_path, self, {**self.meta, "error": "the process died before the end",
                                                "completed": False, "t_reached": float(t)})

    def start(self) -> None:
        self.loop_start = time.perf_counter()

    def elapsed(self) -> float:
        return time.perf_counter() - self.loop_start if self.loop_start is not None else 0.0

    def done(self, t: float) -> bool:
        """True once t_end is reached or the budget is spent (checked by the runner's loop)."""
        self.t = float(t)
        if t >= self.t_end - self.eps:
            return True
        if self.elapsed() > self.budget_s:
            self.stopped_by_budget = True
            return True
        return False

    def stop(self) -> None:
        self.loop_s = self.elapsed()


def write_npz(path: str, rec: Recorder, meta: dict) -> None:
    meta = dict(meta)
    meta.setdefault("steps", rec.steps)
    meta.setdefault("loop_s", rec.loop_s or rec.elapsed())
    meta.setdefault("t_reached", rec.t)
    meta.setdefault("stopped_by_budget", rec.stopped_by_budget)
    meta.setdefault("completed", (not rec.stopped_by_budget) and rec.t >= rec.t_end - rec.eps
                    and not meta.get("error"))
    arrays = {"times": np.asarray(rec.times, dtype=np.float64), "meta": np.asarray(json.dumps(meta))}
    if rec.positions:
        arrays["positions"] = np.stack(rec.positions)
    if rec.with_velocity and rec.velocities:
        arrays["velocities"] = np.stack(rec.velocities)
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def run_guarded(path: str, rec_holder: dict, body) -> int:
    """Run ``body()`` -> meta; on an exception write what was recorded with the error, exit 0 so
    the driver reads the partial result (a crash of the code itself is a result to report)."""
    try:
        meta = body()
        rec = rec_holder["rec"]
        write_npz(path, rec, meta)
        return 0
    except Exception as exc:  # noqa: BLE001
        rec = rec_holder.get("rec")
        err = f"{type(exc).__name__}: {exc}"
        traceback.print_exc()
        if rec is None:
            rec = Recorder({"frame_times": [], "t_end": 1.0}, with_velocity=False)
        rec.stop()
        meta = dict(rec_holder.get("meta", {}))
        meta.update({"error": err, "completed": False})
        write_npz(path, rec, meta)
        return 0


def dam_break_setup(spec: dict) -> dict:
    """Derived dam-break numbers every runner uses the same way."""
    g = spec["geometry"]
    dx = g["dx"]
    fluid = lattice([0.0, 0.0], [g["column_width"], g["column_height"]], dx)
    return {"dx": dx, "fluid": fluid, "a": g["column_width"], "H": g["column_height"],
            "L": g["tank_length"], "Hw": g["wall_height"], "g": spec["physics"]["gravity"],
            "rho0": spec["physics"]["rest_density"], "nu": spec["physics"]["viscosity"]}

