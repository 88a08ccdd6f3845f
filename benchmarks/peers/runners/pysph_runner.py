"""PySPH (pysph 1.0b2) runner: the dam break with its WCSPH, EDAC or IISPH scheme, Taylor–Green
with its TVF or EDAC scheme.

Run by run.py inside benchmarks/peers/.venvs/pysph, OpenMP on (``--openmp``, OMP_NUM_THREADS from
the driver). PySPH generates and compiles Cython for each set of equations the first time
(cached under ~/.pysph): that is set-up, not timed.

* Dam break: PySPH's ``examples/dam_break_2d.py`` numerics (its schemes and their parameters, its
  kernels, time steps and 4 layers of boundary particles) on torchsph's geometry and lattice. Its
  example takes ``--dx`` for the particle positions only and keeps the module-level
  ``h = 1.3 * 0.03`` and ``m = 0.03**2 * rho`` (for dx = 0.03): here h = 1.3 dx and m = rho dx^2
  from the run's own dx. c0 = 10 sqrt(2 g 2a); IISPH shifts the fluid by dx/4 in x as the example
  does (its note: the default position pushes particles off the wall).
* Taylor–Green: ``examples/taylor_green.py`` itself (its particles, h = dx, QuinticSpline, c0 = 10,
  its time step), with ``--nx``, ``--re 100``, cartesian start (no perturbation) and t_end set.
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import numpy as np  # noqa: E402

from common import Recorder, dam_break_setup, read_spec, run_guarded, wall_layers  # noqa: E402


def main() -> int:
    spec, out = read_spec()
    holder: dict = {"meta": {"code": "PySPH", "scheme": spec["scheme"]}}

    def body() -> dict:
        t_setup = time.perf_counter()
        from importlib.metadata import version

        from pysph.solver.application import Application

        case = spec["case"]
        scheme_name = spec["scheme"]
        with_velocity = case == "taylor-green"
        rec = Recorder(spec, with_velocity=with_velocity)
        holder["rec"] = rec
        rec.meta = holder["meta"]
        info: dict = {}

        def record(solver, t):
            fluid = [pa for pa in solver.particles if pa.name == "fluid"][0]
            pos = np.stack([fluid.get("x"), fluid.get("y")], axis=1)
            vel = np.stack([fluid.get("u"), fluid.get("v")], axis=1) if with_velocity else None
            rec.record(t, pos, vel)

        class Hooks:
            def post_step(self, solver):
                t = solver.t + solver.dt  # the solver adds dt after the post-step callbacks
                rec.steps = solver.count + 1
                if rec.wants(t):
                    record(solver, t)
                if rec.done(t):
                    solver.tf = t  # ends solve() after this step

        if case == "dam-break":
            s = dam_break_setup(spec)
            dx, g, rho0 = s["dx"], s["g"], s["rho0"]
            hdx = 1.3
            h = hdx * dx
            m = rho0 * dx * dx
            vref = np.sqrt(2 * g * s["H"])
            co = 10.0 * vref
            gamma, alpha = 7.0, 0.1

            class DamBreak(Hooks, Application):
                def create_scheme(self):
                    from pysph.sph.iisph import IISPHScheme
                    from pysph.sph.scheme import SchemeChooser, WCSPHScheme
                    from pysph.sph.wc.edac import EDACScheme
                    wcsph = WCSPHScheme(["fluid"], ["boundary"], dim=2, rho0=rho0, c0=co, h0=h, hdx=hdx, gy=-g,
                                        alpha=alpha, beta=0.0, gamma=gamma, hg_correction=True, update_h=True)
                    edac = EDACScheme(fluids=["fluid"], solids=["boundary"], dim=2, c0=co, nu=0.0, rho0=rho0, h=h,
                                      pb=0.0, gy=-g, eps=0.0, clamp_p=True)
                    iisph = IISPHScheme(fluids=["fluid"], solids=["boundary"], dim=2, nu=0.0, rho0=rho0, gy=-g)
                    return SchemeChooser(default="wcsph", wcsph=wcsph, edac=edac, iisph=iisph)

                def configure_scheme(self):
                    from pysph.base.kernels import QuinticSpline, WendlandQuintic
                    kw = dict(tf=float(spec["t_end"]), pfreq=10**9)
                    name = self.options.scheme
                    if name == "wcsph":
                        from pysph.sph.integrator import PECIntegrator
                        self.scheme.configure(h0=h, hdx=hdx)
                        kernel = WendlandQuintic(dim=2)
                        kw.update(integrator_cls=PECIntegrator, kernel=kernel, adaptive_timestep=True, n_damp=50,
                                  fixed_h=False, dt=0.125 * h / co)
                    elif name == "edac":
                        self.scheme.configure(h=h)
                        kernel = QuinticSpline(dim=2)
                        kw.update(kernel=kernel, dt=0.125 * h / co)
                    elif name == "iisph":
                        kernel = QuinticSpline(dim=2)
                        kw.update(kernel=kernel, dt=0.125 * 10 * h / co, adaptive_timestep=True)
                    info["kernel"] = kernel
                    self.scheme.configure_solver(**kw)

                def create_particles(self):
                    from pysph.base.utils import get_particle_array
                    f = s["fluid"]
                    w = wall_layers([0.0, 0.0], [s["L"], s["Hw"]], dx, 4, open_top=True)
                    fluid = get_particle_array(name="fluid", x=f[:, 0].copy(), y=f[:, 1].copy(), h=h, m=m, rho=rho0)
                    boundary = get_particle_array(name="boundary", x=w[:, 0].copy(), y=w[:, 1].copy(), h=h, m=m,
                                                  rho=rho0)
                    self.scheme.setup_properties([fluid, boundary])
                    if self.options.scheme == "iisph":
                        fluid.x += dx / 4
                    return [fluid, boundary]

            app = DamBreak(fname=f"db_{scheme_name}", output_dir=os.path.join(spec["workdir"], f"pysph_db_{scheme_name}"))
            argv = ["--scheme", scheme_name]
        else:
            from pysph.examples.taylor_green import TaylorGreen

            class TG(Hooks, TaylorGreen):
                def consume_user_options(self):
                    super().consume_user_options()
                    self.tf = float(spec["t_end"])

                def configure_scheme(self):
                    super().configure_scheme()
                    self.scheme.configure_solver(tf=float(spec["t_end"]), pfreq=10**9)

            app = TG(fname=f"tg_{scheme_name}", output_dir=os.path.join(spec["workdir"], f"pysph_tg_{scheme_name}"))
            argv = ["--scheme", scheme_name, "--nx", str(int(spec["resolution"])), "--re", str(spec["geometry"]["reynolds"]),
                    "--perturb", "0"]
        argv += ["--openmp", "--disable-output", "-q", "--tf", str(float(spec["t_end"]))]
        app.setup(argv)
        solver = app.solver
        record(solver, 0.0)
        fluid = [pa for pa in solver.particles if pa.name == "fluid"][0]
        h_used = float(np.asarray(fluid.get("h"))[0])
        kernel = getattr(solver, "kernel", None) or info.get("kernel")
        radius_scale = float(getattr(kernel, "radius_scale", 3.0 if kernel is None else 2.0))
        setup_s = time.perf_counter() - t_setup
        rec.start()
        solver.solve(False)
        rec.stop()
        t = float(solver.t)
        rec.t = t
        if not rec.times or rec.times[-1] < t - 1e-12:
            record(solver, t)
        pos = rec.positions[-1]
        meta = {**holder["meta"], "version": version("pysph"), "dtype": "float64", "setup_s": setup_s,
                "kernel": f"{type(kernel).__name__}, h = {h_used / (spec.get('dx') or h_used):.3g} dx"
                if kernel is not None else "?",
                "support_radius": radius_scale * h_used, "h": h_used, "n_fluid": int(pos.shape[0]),
                "dt_final": float(solver.dt), "solver_count": int(solver.count),
                "finite": bool(np.isfinite(pos).all())}
        if not meta["finite"]:
            meta["error"] = "non-finite positions"
        return meta

    return run_guarded(out, holder, body)


if __name__ == "__main__":
    sys.exit(main())
