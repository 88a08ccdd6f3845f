"""JAX-SPH (jax-sph 0.1.0) runner: the dam break and Taylor–Green through its public API.

Run by run.py inside benchmarks/peers/.venvs/jaxsph (JAX_PLATFORMS=cpu). The wheel ships neither
its ``cases/`` nor ``main.py``, so the cases are set up here as ``SimulationSetup`` subclasses and
the loop is the one of ``jax_sph.simulate.simulate`` (semi-implicit Euler ``si_euler``, jitted;
the neighbour list reallocated when its buffer overflows), without its file output.

Numerics are JAX-SPH's own case files': its weakly compressible ``SPH`` solver, quintic spline
with h = dx (support 3 dx), Tait EoS with gamma = 1, c_ref = 10 u_ref, dt = 0.25 h / (c_ref + u_ref)
(its CFL, fixed), float64 (its default dtype).
* Dam break (as its ``db.yaml``): density evolution, Adami wall "bc trick", artificial alpha 0.1,
  3 layers of wall particles (torchsph's lattice, open top at 3a), u_ref = sqrt(2 g 2a), dynamic
  viscosity rho nu with nu = 1e-6. Its domain is always periodic: the tank sits in a box with a gap
  of 3 dx beyond the walls, so no particle sees an image across the box.
* Taylor–Green (as its ``tgv.yaml``): density summation, eta = rho nu = 0.01, u_ref = 1; scheme
  ``sph`` = tvf 0 (README's "standard SPH"), ``tvf`` = transport velocity 1.0.
Positions are written with the tank's offset removed (x from the column's back edge).
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import numpy as np  # noqa: E402

from common import Recorder, dam_break_setup, lattice, read_spec, run_guarded, wall_layers  # noqa: E402

N_WALLS = 3


def main() -> int:
    spec, out = read_spec()
    holder: dict = {"meta": {"code": "JAX-SPH", "scheme": spec["scheme"]}}

    def body() -> dict:
        t_setup = time.perf_counter()
        dtype = spec.get("dtype") or "float64"
        import jax

        jax.config.update("jax_platforms", "cpu")
        if dtype == "float64":
            jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp
        from importlib.metadata import version

        from jax_sph import partition
        from jax_sph.case_setup import SimulationSetup
        from jax_sph.defaults import set_defaults
        from jax_sph.integrator import si_euler
        from jax_sph.jax_md.partition import Sparse
        from jax_sph.solver import WCSPH
        from jax_sph.utils import Tag

        cfg = set_defaults()
        cfg.dtype = dtype
        cfg.case.dim = 2
        cfg.solver.t_end = float(spec["t_end"])
        cfg.io.write_type = []
        case = spec["case"]
        if case == "dam-break":
            s = dam_break_setup(spec)
            dx = s["dx"]
            cfg.config = "peer_db.yaml"
            cfg.case.dx = dx
            cfg.case.rho_ref = s["rho0"]
            cfg.case.g_ext_magnitude = s["g"]
            cfg.case.u_ref = float(np.sqrt(2.0 * s["g"] * s["H"]))
            cfg.case.viscosity = s["rho0"] * s["nu"]  # JAX-SPH's viscosity is dynamic
            cfg.solver.is_bc_trick = True
            cfg.solver.density_evolution = True
            cfg.solver.artificial_alpha = 0.1
            cfg.solver.n_walls = N_WALLS
            offset = (N_WALLS + 3) * dx
            box = np.array([s["L"] + 2 * offset, 2 * s["Hw"] + 2 * offset])
            fluid_r = s["fluid"] + offset
            walls_r = wall_layers([0.0, 0.0], [s["L"], s["Hw"]], dx, N_WALLS, open_top=True) + offset
        else:
            g = spec["geometry"]
            dx = 1.0 / int(spec["resolution"])
            cfg.config = "peer_tgv.yaml"
            cfg.case.dx = dx
            cfg.case.rho_ref = g["rest_density"]
            cfg.case.u_ref = g["velocity"]
            cfg.case.viscosity = g["rest_density"] * g["viscosity"]
            cfg.solver.tvf = 1.0 if spec["scheme"] == "tvf" else 0.0
            offset = 0.0
            box = np.array([1.0, 1.0])
            fluid_r = lattice([0.0, 0.0], [1.0, 1.0], dx)
            walls_r = np.zeros((0, 2))
        n_fluid = fluid_r.shape[0]

        class PeerCase(SimulationSetup):
            def _box_size2D(self, n_walls=None):
                return box

            def _box_size3D(self, n_walls=None):
                raise NotImplementedError

            def _init_pos2D(self, box_size, dx, n_walls=None):
                r = jnp.asarray(np.concatenate([fluid_r, walls_r]))
                tag = jnp.asarray(np.concatenate([np.full(n_fluid, int(Tag.FLUID)),
                                                  np.full(walls_r.shape[0], int(Tag.SOLID_WALL))]))
                return r, tag

            def _init_pos3D(self, box_size, dx, n_walls=None):
                raise NotImplementedError

            def _init_walls_2d(self, *a, **k):
                raise NotImplementedError

            def _init_walls_3d(self, *a, **k):
                raise NotImplementedError

            def _init_velocity2D(self, r):
                if case == "dam-break":
                    return jnp.zeros_like(r)
                x, y = r
                U = spec["geometry"]["velocity"]
                return jnp.array([-U * jnp.cos(2 * jnp.pi * x) * jnp.sin(2 * jnp.pi * y),
                                  U * jnp.sin(2 * jnp.pi * x) * jnp.cos(2 * jnp.pi * y)])

            def _init_velocity3D(self, r):
                raise NotImplementedError

            def _external_acceleration_fn(self, r):
                res = jnp.zeros_like(r)
                if case == "dam-break":
                    res = res.at[:, 1].set(-self.case.g_ext_magnitude)
                return res

            def _boundary_conditions_fn(self, state):
                if case != "dam-break":
                    return state
                wall = state["tag"] == Tag.SOLID_WALL
                for k in ("u", "v", "dudt", "dvdt"):
                    state[k] = jnp.where(wall[:, None], 0.0, state[k])
                state["p"] = jnp.where(wall, 0.0, state["p"])
                return state

        setup = PeerCase(cfg)
        (cfg, box_size, state, g_ext_fn, bc_fn, nw_fn, eos_fn, key, displacement_fn, shift_fn) = setup.initialize()
        solver = WCSPH(displacement_fn, eos_fn, g_ext_fn, cfg.case.dx, cfg.case.dim, cfg.solver.dt, cfg.case.c_ref,
                       cfg.solver.eta_limiter, cfg.solver.name, cfg.kernel.name, cfg.solver.is_bc_trick,
                       cfg.solver.density_evolution, cfg.solver.artificial_alpha, cfg.solver.free_slip,
                       cfg.solver.density_renormalize, cfg.solver.heat_conduction)
        forward = solver.forward_wrapper()
        neighbor_fn = partition.neighbor_list(
            displacement_fn, box_size, r_cutoff=solver._kernel_fn.cutoff, backend=cfg.nl.backend,
            capacity_multiplier=1.25, mask_self=False, format=Sparse, num_particles_max=state["r"].shape[0],
            num_partitions=cfg.nl.num_partitions, pbc=np.array(cfg.case.pbc))
        num_particles = (state["tag"] != Tag.PAD_VALUE).sum()
        neighbors = neighbor_fn.allocate(state["r"], num_particles=num_particles)
        advance = jax.jit(si_euler(cfg.solver.tvf, forward, shift_fn, bc_fn, nw_fn))
        dt = float(cfg.solver.dt)
        fluid = np.asarray(state["tag"]) == int(Tag.FLUID)
        with_velocity = case == "taylor-green"
        rec = Recorder(spec, with_velocity=with_velocity)
        holder["rec"] = rec
        rec.meta = holder["meta"]

        def take(t, st):
            r = np.asarray(st["r"])[fluid] - offset
            u = np.asarray(st["u"])[fluid] if with_velocity else None
            rec.record(t, r, u)

        take(0.0, state)
        # compile and initialise the accelerations, as jax_sph.simulate does (not timed)
        t_c = time.perf_counter()
        state, neighbors = advance(0.0, state, neighbors)
        state["v"].block_until_ready()
        compile_s = time.perf_counter() - t_c
        setup_s = time.perf_counter() - t_setup
        reallocations = 0
        rec.start()
        step = 0
        t = 0.0
        while not rec.done(t):
            state_, neighbors_ = advance(dt, state, neighbors)
            if neighbors_.did_buffer_overflow:
                reallocations += 1
                neighbors = neighbor_fn.allocate(state["r"], num_particles=num_particles)
                state, neighbors = advance(dt, state, neighbors)
            else:
                state, neighbors = state_, neighbors_
            step += 1
            t = step * dt
            rec.steps = step
            if rec.wants(t) or t >= rec.t_end - rec.eps:
                take(t, state)
                if not np.isfinite(rec.positions[-1]).all():
                    raise FloatingPointError(f"non-finite positions at step {step} (t = {t:.6g} s)")
        state["r"].block_until_ready()
        rec.stop()
        if rec.times[-1] < t - 1e-12:
            take(t, state)
        return {**holder["meta"], "version": version("jax-sph"), "jax": jax.__version__, "dtype": dtype,
                "support_radius": float(solver._kernel_fn.cutoff), "kernel": "quintic spline, h = dx (support 3 dx)",
                "dt": dt, "setup_s": setup_s, "compile_s": compile_s, "n_fluid": int(n_fluid),
                "n_total": int(state["r"].shape[0]), "neighbour_reallocations": reallocations,
                "finite": bool(np.isfinite(rec.positions[-1]).all())}

    return run_guarded(out, holder, body)


if __name__ == "__main__":
    sys.exit(main())
