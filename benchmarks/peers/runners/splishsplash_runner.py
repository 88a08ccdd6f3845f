"""SPlisHSPlasH (pysplishsplash) runner: the 2D dam break with DFSPH or WCSPH.

Run by run.py inside benchmarks/peers/.venvs/splishsplash, with
LD_PRELOAD=/lib/x86_64-linux-gnu/libGLdispatch.so.0 (without it the module segfaults at import).

Set-up, in SPlisHSPlasH's own terms (a scene JSON written next to the output, so its volume-map
cache is reused by repeats):
* particleRadius r = dx / 2; the fluid block gives exactly torchsph's lattice, (k + 1/2) dx over
  [0, a] x [0, 2a] (SPlisHSPlasH puts block particles at start + 2r (k + 1), k < round(size/2r) - 1);
* the tank is SPlisHSPlasH's UnitBox mesh (inverted, a wall) with Bender et al. (2019) volume maps,
  its default boundary handling, cells of 2.7 dx as in its own DamBreakModel_2D scene; the mesh
  sits one dx outside the fluid's edges (x = -dx, y = -dx, x = L + dx), as its own scenes leave
  that gap: a fluid particle closer than 1.5 dx to the mesh starts over-dense (up to 1.8 rho0
  at 0.5 dx here) and blows the column apart. Front distances are measured from x = 0, the
  column's back edge, as for every code; the mesh's lid is at 4a;
* the time-step cap cflMaxTimeStepSize = 0.4 (2r) / U_ref (SPlisHSPlasH's CFL at torchsph's
  reference speed U_ref = 2 sqrt(g 2a)); the default 5 ms of its scenes explodes at small r;
* viscosity: "Standard" (its explicit Laplacian) with nu = 1e-6 m^2/s plus the artificial
  viscosity alpha = 0.1 that the other codes use for this case, as a kinematic viscosity
  alpha h c0 / (2 (d + 2)), h = dx, c0 = 10 sqrt(2 g 2a) (without it WCSPH jets along the bed and
  throws particles above the column within T = 0.5; the 0.01 m^2/s of its example scenes is
  unstable for explicit steps at these spacings); no vorticity model;
* WCSPH: stiffness 50000, exponent 7, set on the time-step object (its default stiffness of 50 lets
  the column collapse like a gas; a "stiffness" key in the scene's Configuration is silently not
  read), and the step cap lowered to the acoustic CFL 0.4 (2r) / (c + U_ref) with
  c = sqrt(stiffness exponent / rho0) = 18.7 m/s: SPlisHSPlasH's CFL uses the flow speed only;
  DFSPH: SPlisHSPlasH's defaults (max density error 0.01 %).
No periodic boundaries in SPlisHSPlasH: no Taylor–Green here.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import numpy as np  # noqa: E402

from common import Recorder, dam_break_setup, read_spec, run_guarded  # noqa: E402

WCSPH_STIFFNESS, WCSPH_EXPONENT = 50000.0, 7.0
METHODS = {"wcsph": 0, "pcisph": 1, "pbf": 2, "iisph": 3, "dfsph": 4}


ALPHA = 0.1


def viscosity(spec: dict) -> float:
    """nu + the artificial viscosity alpha = 0.1 of the other codes' dam breaks as a kinematic viscosity,
    nu_art = alpha h c0 / (2 (d + 2)) (Monaghan), h = dx (its cubic kernel's h: support 2h = 4r),
    c0 = 10 sqrt(2 g 2a) (PySPH's and JAX-SPH's sound speed for this case)."""
    s = dam_break_setup(spec)
    c0 = 10.0 * np.sqrt(2.0 * s["g"] * s["H"])
    return s["nu"] + ALPHA * s["dx"] * c0 / (2 * (2 + 2))


def scene_json(spec: dict, models_dir: str) -> dict:
    s = dam_break_setup(spec)
    dx, a, H, L = s["dx"], s["a"], s["H"], s["L"]
    nx, ny = int(round(a / dx)), int(round(H / dx))
    u_ref = 2.0 * np.sqrt(s["g"] * H)
    dt_max = 0.4 * dx / u_ref
    if spec["scheme"] == "wcsph":
        # its CFL sees only the flow speed: with stiffness 50000 (c = sqrt(k gamma / rho0) = 18.7 m/s)
        # steps of 0.4 dx / U_ref (c dt / dx = 3.5) blow the column up in a few steps
        c = np.sqrt(WCSPH_STIFFNESS * WCSPH_EXPONENT / s["rho0"])
        dt_max = 0.4 * dx / (c + u_ref)
    gap = dx
    lo, hi = [-gap, -gap], [L + gap, max(4.0 * a, s["Hw"])]
    res = [int(np.ceil((hi[i] - lo[i]) / (2.7 * dx))) + 1 for i in range(2)] + [2]
    cfg = {
        "sim2D": True, "particleRadius": dx / 2, "simulationMethod": METHODS[spec["scheme"]],
        "gravitation": [0.0, -s["g"], 0.0], "cflMethod": 1, "cflFactor": 1.0,
        "cflMaxTimeStepSize": dt_max, "timeStepSize": dt_max, "boundaryHandlingMethod": 2,
        "enableZSort": True,
    }
    return {
        "Configuration": cfg,
        "Materials": [{"id": "Fluid", "density0": s["rho0"], "viscosityMethod": 1,
                       "Standard viscosity": {"viscosity": viscosity(spec)}, "vorticityMethod": 0}],
        "RigidBodies": [{
            "geometryFile": os.path.join(models_dir, "UnitBox.obj"),
            "translation": [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0],
            "scale": [hi[0] - lo[0], hi[1] - lo[1], 8 * dx], "rotationAxis": [1, 0, 0], "rotationAngle": 0,
            "isDynamic": False, "isWall": True, "mapInvert": True, "mapThickness": 0.0, "mapResolution": res,
        }],
        "FluidBlocks": [{
            "denseMode": 0, "start": [-0.5 * dx, -0.5 * dx, -2 * dx],
            "end": [-0.5 * dx + (nx + 1) * dx, -0.5 * dx + (ny + 1) * dx, 2 * dx],
            "translation": [0.0, 0.0, 0.0], "scale": [1, 1, 1],
        }],
    }


def main() -> int:
    spec, out = read_spec()
    holder: dict = {"meta": {"code": "SPlisHSPlasH", "scheme": spec["scheme"]}}

    def body() -> dict:
        if spec["case"] != "dam-break":
            raise NotImplementedError("SPlisHSPlasH has no periodic boundaries (Taylor-Green needs them)")
        t_setup = time.perf_counter()
        import pysplishsplash as sph
        from importlib.metadata import version

        models = os.path.join(os.path.dirname(sys.executable), "data", "models")
        work = spec["workdir"]
        os.makedirs(work, exist_ok=True)
        # the scene goes in a folder shared by the schemes and repeats: the volume map is cached in
        # its Cache/ (keyed by mesh, radius, scale and resolution) and built once
        shared = spec.get("shared_dir") or work
        os.makedirs(shared, exist_ok=True)
        scene_path = os.path.join(shared, f"scene_{spec['scheme']}.json")
        with open(scene_path, "w") as fh:
            json.dump(scene_json(spec, models), fh, indent=1)
        # C++ prints its statistics to fd 1: capture them in a file to read the solver iterations
        log_path = os.path.join(work, f"splishsplash_{spec['scheme']}.log")
        log_fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        saved_fd = os.dup(1)
        sys.stdout.flush()
        os.dup2(log_fd, 1)
        try:
            base = sph.Exec.SimulatorBase()
            base.init(useGui=False, sceneFile=scene_path, outputDir=os.path.join(work, "out"), useCache=True,
                      initialPause=False, stopAt=float(spec["t_end"]))
            rec = Recorder(spec, with_velocity=False)
            holder["rec"] = rec
            rec.meta = holder["meta"]
            state = {"fm": None, "n": 0, "first": True, "iters": 0, "iter_key": None}
            sim_ref = [None]

            def fluid_positions():
                fm = state["fm"]
                return np.array(fm.getFieldBuffer("position"), copy=False)[: fm.numActiveParticles(), :2]

            def on_step():
                tm = sph.TimeManager.getCurrent()
                t = tm.getTime()
                if state["first"]:
                    # the volume map is built lazily inside the first step: time from its end on
                    state["first"] = False
                    state["t_first"] = t
                    rec.start()
                else:
                    rec.steps += 1
                    if state["iter_key"] is not None:
                        state["iters"] += sim_ref[0].getTimeStep().getValueInt(state["iter_key"])
                if rec.steps % 200 == 0 and os.environ.get("PEERS_DEBUG"):
                    print(f"step {rec.steps} t {t:.5f} dt {tm.getTimeStepSize():.3e} stop {base.getValueFloat(base.STOP_AT)} tend {rec.t_end}", file=sys.stderr, flush=True)
                if rec.wants(t):
                    rec.record(t, fluid_positions())
                if rec.done(t) or not np.isfinite(t):
                    # STOP_AT is a float32: set to t itself it may round above t and never stop
                    base.setValueFloat(base.STOP_AT, 0.5 * t if np.isfinite(t) and t > 0 else 1e-9)

            base.setTimeStepCB(on_step)
            base.initSimulation()
            sim = sph.Simulation.getCurrent()
            sim_ref[0] = sim
            state["fm"] = sim.getFluidModel(0)
            step_obj = sim.getTimeStep()
            params = {}
            if spec["scheme"] == "wcsph":
                # a "stiffness" key in the scene's Configuration is not read: set it on the method
                step_obj.setValueFloat(sph.TimeStepWCSPH.STIFFNESS, WCSPH_STIFFNESS)
                step_obj.setValueFloat(sph.TimeStepWCSPH.EXPONENT, WCSPH_EXPONENT)
                params["stiffness"] = step_obj.getValueFloat(sph.TimeStepWCSPH.STIFFNESS)
                params["exponent"] = step_obj.getValueFloat(sph.TimeStepWCSPH.EXPONENT)
            elif spec["scheme"] == "dfsph":
                state["iter_key"] = sph.TimeStepDFSPH.SOLVER_ITERATIONS
                params["max_error_percent"] = step_obj.getValueFloat(sph.TimeStepDFSPH.MAX_ERROR)
            rec.record(0.0, fluid_positions())
            support = float(sim.getSupportRadius())
            setup_s = time.perf_counter() - t_setup
            base.runSimulation()
            rec.stop()
            last = fluid_positions()
            if rec.times[-1] < rec.t - 1e-12:
                rec.record(rec.t, last)
            base.cleanup()
        finally:
            sys.stdout.flush()
            os.dup2(saved_fd, 1)
            os.close(log_fd)
        text = open(log_path).read()
        vm = re.search(r"time Volume Map Construction: ([0-9.]+) ms", text)
        meta = dict(holder["meta"])
        meta.update({
            "version": version("pysplishsplash"), "dtype": "float32", "support_radius": support,
            "kernel": "cubic spline (2D), support 4r = 2 dx", "setup_s": setup_s, "viscosity": viscosity(spec),
            "volume_map_s": float(vm.group(1)) / 1000 if vm else 0.0,
            "solver_iterations_per_step": (state["iters"] / max(rec.steps, 1)) if state["iter_key"] is not None
            else None, **params,
            "n_fluid": int(last.shape[0]), "timed_from_t": state.get("t_first", 0.0), "finite": bool(np.isfinite(last).all()),
        })
        if not np.isfinite(last).all():
            meta["error"] = "non-finite positions"
        return meta

    return run_guarded(out, holder, body)


if __name__ == "__main__":
    sys.exit(main())
