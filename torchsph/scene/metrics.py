"""Validation metrics of the built-in scenes, against analytic solutions and experiments."""

from __future__ import annotations

import csv
import math
from importlib import resources

import numpy as np
import torch
from torch import Tensor

from torchsph.eisph.config import EISPHConfig
from torchsph.neighbours.pairs import find_pairs
from torchsph.particles.state import ParticleState
from torchsph.sph.kernels import Kernel
from torchsph.sph.operators import pair_geometry

__all__ = [
    "reference_table", "martin_moyce_front", "surge_front", "front_rms_error", "poiseuille_velocity",
    "hydrostatic_errors", "wall_force", "kinetic_energy", "ghia_centrelines", "shepard_velocity",
    "cavity_centreline_errors",
]


def reference_table(name: str) -> tuple[list[str], list[list[str]]]:
    """Rows of a shipped reference CSV (``#`` lines are the source notes)."""
    text = resources.files("torchsph.data").joinpath(name).read_text()
    rows = [r for r in csv.reader(line for line in text.splitlines() if line and not line.startswith("#"))]
    return rows[0], rows[1:]


def martin_moyce_front(max_time: float | None = None) -> np.ndarray:
    """Martin & Moyce (1952) surge front, n^2 = 2, a = 2.25 in: ``[K, 2]`` of (T, Z), T = t sqrt(2g/a).

    The tabulated data sets of ``ref_martin_moyce1952_front_n2_2.csv`` (Lethe's table and the third-party
    Table 2 copy, both for a = 2.25 in), sorted by T.
    """
    header, rows = reference_table("ref_martin_moyce1952_front_n2_2.csv")
    col = {k: i for i, k in enumerate(header)}
    data = [(float(r[col["T"]]), float(r[col["Z"]])) for r in rows
            if r[col["a_inch"]] == "2.25" and r[col["dataset"]] in ("lethe_table", "thirdparty_table2")]
    out = np.array(sorted(data))
    if max_time is not None:
        out = out[out[:, 0] <= max_time]
    return out


def surge_front(position: Tensor, is_fluid: Tensor, *, layer: float) -> float:
    """Furthest fluid x within ``layer`` of the bed (y < layer) [m]; walls at x = 0, bed at y = 0."""
    x = position[is_fluid]
    near_bed = x[:, 1] < layer
    return float(x[near_bed, 0].max()) if bool(near_bed.any()) else 0.0


def front_rms_error(times_nd: np.ndarray, front_nd: np.ndarray, reference: np.ndarray) -> float:
    """RMS of Z_sim - Z_exp at the experiment's times (linear interpolation of the simulation)."""
    ref = reference[(reference[:, 0] >= times_nd[0]) & (reference[:, 0] <= times_nd[-1])]
    z = np.interp(ref[:, 0], times_nd, front_nd)
    return float(np.sqrt(np.mean((z - ref[:, 1]) ** 2)))


def poiseuille_velocity(y: np.ndarray, t: float, *, width: float, body_force: float, viscosity: float,
                        terms: int = 200) -> np.ndarray:
    """Transient plane Poiseuille velocity u(y, t) [m/s], walls at 0 and ``width`` (Morris et al. 1997).

    ``u = F/(2 nu) y (L - y) - sum_n 4 F L^2 / (nu pi^3 (2n+1)^3) sin((2n+1) pi y / L) exp(-(2n+1)^2 pi^2 nu t / L^2)``.
    """
    y = np.asarray(y, dtype=np.float64)
    u = body_force / (2 * viscosity) * y * (width - y)
    if math.isinf(t):
        return u
    for n in range(terms):
        k = 2 * n + 1
        u -= (4 * body_force * width**2 / (viscosity * math.pi**3 * k**3) * np.sin(k * math.pi * y / width)
              * math.exp(-(k**2) * math.pi**2 * viscosity * t / width**2))
    return u


def kinetic_energy(state: ParticleState) -> float:
    """Total fluid kinetic energy sum m |u|^2 / 2 [J]."""
    f = state.is_fluid
    return float(0.5 * (state.mass[f] * (state.velocity[f] ** 2).sum(dim=1)).sum())


def wall_force(state: ParticleState, kernel: Kernel, config: EISPHConfig, *, wall_mask: Tensor) -> Tensor:
    """Pressure force of the fluid on the wall particles in ``wall_mask`` [N] (2D: per unit depth), ``[d]``.

    The reaction of the wall part of the symmetric pressure-gradient sum:
    ``F = sum_{i fluid} sum_{w} m_i m_w (p_i/rho_i^2 + p_w/rho_w^2) ∇_i W_iw``.
    """
    pairs = find_pairs(state.position, cutoff=kernel.support_radius)
    h = kernel.smoothing_length
    geometry = pair_geometry(pairs, kernel, eta_sq=config.eta_sq_ratio * h * h)
    rho = torch.full_like(state.mass, config.rest_density)
    use = state.is_fluid[pairs.receiver] & wall_mask[pairs.sender]
    p_rho = state.pressure / rho**2
    coeff = (state.mass[pairs.receiver] * state.mass[pairs.sender]
             * (p_rho[pairs.receiver] + p_rho[pairs.sender]))[use]
    return (coeff.unsqueeze(1) * geometry.grad_w_ij[use]).sum(dim=0)


def hydrostatic_errors(state: ParticleState, *, depth: float, gravity: float, rest_density: float) -> dict:
    """L2 pressure error / (rho g H) against rho g (H - y), and max |u| / sqrt(g H), over the fluid."""
    f = state.is_fluid
    exact = rest_density * gravity * (depth - state.position[f, 1])
    scale = rest_density * gravity * depth
    l2 = float(((state.pressure[f] - exact) ** 2).mean().sqrt() / scale)
    umax = float(state.velocity[f].norm(dim=1).max() / math.sqrt(gravity * depth))
    return {"pressure_l2": l2, "max_speed": umax}


def ghia_centrelines() -> dict[str, np.ndarray]:
    """Ghia, Ghia & Shin (1982) cavity centrelines at Re = 100, in units of L and U.

    Returns ``{"u_at_x_0.5": [K, 2] (y, u), "v_at_y_0.5": [K, 2] (x, v)}`` from
    ``ref_ghia1982_re100.csv`` (their Tables I and II), sorted by the coordinate.
    """
    header, rows = reference_table("ref_ghia1982_re100.csv")
    col = {k: i for i, k in enumerate(header)}
    out = {}
    for name in ("u_at_x_0.5", "v_at_y_0.5"):
        data = [(float(r[col["coordinate"]]), float(r[col["velocity"]])) for r in rows if r[col["profile"]] == name]
        out[name] = np.array(sorted(data))
    return out


def shepard_velocity(points: Tensor, position: Tensor, velocity: Tensor, kernel: Kernel) -> Tensor:
    """Kernel-weighted velocity at ``points`` ``[P, d]``: ``sum_j u_j W_pj / sum_j W_pj`` [m/s], ``[P, d]``.

    The Shepard-normalised interpolation (Shepard 1968; Randles & Libersky 1996) over the particles
    ``position`` ``[N, d]`` with ``velocity`` ``[N, d]``; a point with no particle in reach gets NaN.
    """
    p = points.shape[0]
    pairs = find_pairs(torch.cat([points, position]), cutoff=kernel.support_radius)
    use = (pairs.receiver < p) & (pairs.sender >= p)
    receiver, sender = pairs.receiver[use], pairs.sender[use] - p
    w = kernel.w(pairs.dist[use])
    weight = position.new_zeros(p).index_add_(0, receiver, w)
    total = position.new_zeros(p, velocity.shape[1]).index_add_(0, receiver, w.unsqueeze(1) * velocity[sender])
    return total / weight.unsqueeze(1)


def cavity_centreline_errors(frames_position: list[Tensor], frames_velocity: list[Tensor], kernel: Kernel, *,
                             lid_velocity: float) -> dict:
    """Time-averaged centreline velocities of the unit cavity against Ghia et al. (1982), Re = 100.

    Each frame's fluid velocity is interpolated (``shepard_velocity``) at Ghia's interior points
    (the walls' 0 and 1 excluded), averaged over the frames, and compared in units of the lid speed.

    Returns:
        ``rms`` and ``max`` of the deviation over both profiles, ``u_rms`` / ``v_rms`` per profile,
        and the profiles ``{name: (coordinate, sph, ghia)}``.
    """
    reference = ghia_centrelines()
    profiles = (("u_at_x_0.5", 1, 0), ("v_at_y_0.5", 0, 1))  # (name, axis along the line, component)
    dtype = frames_position[0].dtype
    refs, points = [], []
    for name, axis, _ in profiles:
        ref = reference[name]
        refs.append(ref[(ref[:, 0] > 0.0) & (ref[:, 0] < 1.0)])
        line = torch.full((refs[-1].shape[0], 2), 0.5, dtype=dtype)
        line[:, axis] = torch.as_tensor(refs[-1][:, 0], dtype=dtype)
        points.append(line)
    # Both lines in one interpolation per frame.
    mean = sum(shepard_velocity(torch.cat(points), x, u, kernel)
               for x, u in zip(frames_position, frames_velocity)) / len(frames_position)
    out: dict = {"profiles": {}}
    deviations = []
    first = 0
    for (name, _, component), ref in zip(profiles, refs):
        sph = mean[first:first + ref.shape[0], component].numpy() / lid_velocity
        first += ref.shape[0]
        deviations.append(sph - ref[:, 1])
        out[f"{name[0]}_rms"] = float(np.sqrt(np.mean(deviations[-1] ** 2)))
        out["profiles"][name] = (ref[:, 0].tolist(), sph.tolist(), ref[:, 1].tolist())
    both = np.concatenate(deviations)
    out["rms"] = float(np.sqrt(np.mean(both**2)))
    out["max"] = float(np.abs(both).max())
    return out
