"""torchsph runner: the built-in dam-break and taylor-green scenes, as ``torchsph run`` builds them.

Run by run.py with the project's own venv (.venv). The scene is torchsph's default config with
only the resolution, t_end and (optionally) the dtype changed, so the numerics are the shipped
defaults (kernel, h/dx, integrator, CFL, artificial viscosity, shifting). Scheme ``eisph`` is
those defaults; ``eisph-k8`` changes two solver settings, ``SOLVER_CHANGES`` below: a Courant
number of 0.4 instead of 0.1, with 8 Jacobi sweeps of the pressure equation per step instead of 1.
``eisph-map`` has density-map walls (``SCENE_CHANGES``: the same tank as an analytic boundary, with
its no-penetration projection) at a Courant number of 0.3 with 4 sweeps: particle walls let fluid
through at that step. ``eisph-map-c04`` is the same at a Courant number of 0.4.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import numpy as np  # noqa: E402

from common import Recorder, read_spec, run_guarded  # noqa: E402

#: the solver settings each torchsph scheme changes from the scene's defaults (the older schemes keep
#: the artificial viscosity they were run with, alpha = 0.1)
SOLVER_CHANGES = {"eisph": {}, "eisph-k8": {"cfl": 0.4, "pressure_sweeps": 8, "artificial_viscosity": 0.1},
                  "eisph-map": {"cfl": 0.3, "pressure_sweeps": 4, "artificial_viscosity": 0.1},
                  "eisph-map-c04": {"cfl": 0.4, "pressure_sweeps": 4, "artificial_viscosity": 0.1}}
#: the scene settings they change (dam break only)
SCENE_CHANGES = {scheme: {"walls": "density-map"} for scheme in ("eisph-map", "eisph-map-c04")}


def main() -> int:
    spec, out = read_spec()
    holder: dict = {"meta": {"code": "torchsph", "scheme": spec.get("scheme", "eisph")}}

    def body() -> dict:
        t0 = time.perf_counter()
        import torch

        import torchsph
        from torchsph.integrate.loop import RunStats, SimulationError, simulate
        from torchsph.cases.dam_break import DamBreakConfig
        from torchsph.cases.taylor_green import TaylorGreenConfig
        from torchsph.cases import build_scene

        torch.set_num_threads(int(spec["threads"]))
        if spec["case"] == "dam-break":
            cfg = DamBreakConfig(resolution=int(spec["resolution"]), t_end=float(spec["t_end"]),
                                 **SCENE_CHANGES.get(spec.get("scheme", "eisph"), {}))
        else:
            cfg = TaylorGreenConfig(resolution=int(spec["resolution"]), t_end=float(spec["t_end"]))
        changes = dict(SOLVER_CHANGES[spec.get("scheme", "eisph")])
        if spec.get("dtype"):
            changes["dtype"] = spec["dtype"]
        if spec.get("skin_ratio"):  # another Verlet skin: same physics, another rounding, another trajectory
            changes["skin_ratio"] = float(spec["skin_ratio"])
        cfg = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, **changes))
        scene = build_scene(cfg)
        fluid = (scene.state.kind.index_select(0, torch.argsort(scene.state.particle_id)) == 0).numpy()
        with_velocity = spec["case"] == "taylor-green"
        rec = Recorder(spec, with_velocity=with_velocity)
        holder["rec"] = rec
        rec.meta = holder["meta"]
        meta = holder["meta"]
        meta.update({
            "version": getattr(torchsph, "__version__", "?"), "dtype": cfg.solver.dtype,
            "support_radius": float(scene.kernel.support_radius),
            "kernel": f"{cfg.solver.kernel}, h = {cfg.solver.smoothing_length_ratio} dx",
            "integrator": cfg.solver.integrator, "cfl": cfg.solver.cfl,
            "pressure_sweeps": cfg.solver.pressure_sweeps, "skin_ratio": cfg.solver.skin_ratio,
            "walls": getattr(cfg, "walls", "none"), "n_fluid": int(fluid.sum()),
            "n_total": int(scene.state.position.shape[0]), "torch": torch.__version__,
        })
        stats = RunStats()
        meta["setup_s"] = time.perf_counter() - t0
        rec.start()
        try:
            for frame in simulate(scene, t_end=float(spec["t_end"]), frame_interval=float(spec["frame_interval"]),
                                  progress=False, stats=stats):
                t = float(frame.time)
                if rec.wants(t) or t >= rec.t_end - rec.eps:
                    pos = frame.position.numpy()[fluid]
                    vel = frame.velocity.numpy()[fluid] if with_velocity else None
                    rec.record(t, pos, vel)
                rec.steps = stats.steps
                if rec.done(t):
                    break
        except SimulationError as exc:
            meta["error"] = str(exc)
            rec.t = float(exc.time)
        rec.stop()
        rec.steps = stats.steps
        meta["rebuilds"] = stats.rebuilds
        meta["spilled"] = stats.spilled
        meta["min_dt"], meta["max_dt"] = stats.min_dt, stats.max_dt
        meta["finite"] = bool(np.isfinite(rec.positions[-1]).all()) if rec.positions else False
        return meta

    return run_guarded(out, holder, body)


if __name__ == "__main__":
    sys.exit(main())
