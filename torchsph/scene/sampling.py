"""Lattice samplers: blocks of fluid and layers of wall particles, as positions ``[N, d]`` [m]."""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor

__all__ = ["lattice_block", "wall_layers_around", "jitter", "MAX_LATTICE_POINTS"]

#: the most points one lattice block may hold (1.2 GB of float64 positions in 3D): a scene asking for
#: more is an input error, refused before memory is allocated
MAX_LATTICE_POINTS = 50_000_000


def lattice_block(lower: Sequence[float], upper: Sequence[float], spacing: float, *,
                  dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> Tensor:
    """Cell-centred lattice filling ``[lower, upper]``: points ``lower + (k + 1/2) spacing`` [m].

    The number of points per axis is ``round((upper - lower) / spacing)``; the first axis varies fastest.
    """
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"the particle spacing must be a finite number > 0 [m], got {spacing!r}")
    cells = [(hi - lo) / spacing for lo, hi in zip(lower, upper)]
    total = math.prod(max(c, 0.0) for c in cells) if all(math.isfinite(c) for c in cells) else math.inf
    if not total <= MAX_LATTICE_POINTS:  # a spacing far below the scene's size, or sizes beyond float range
        raise ValueError(f"the particle spacing must be larger: {spacing!r} m over the box {list(lower)} to "
                         f"{list(upper)} [m] gives {total:.3g} lattice points (at most {MAX_LATTICE_POINTS})")
    axes = []
    for lo, hi in zip(lower, upper):
        count = int(round((hi - lo) / spacing))
        axes.append(lo + (torch.arange(count, dtype=dtype, device=device) + 0.5) * spacing)
    grids = torch.meshgrid(*axes[::-1], indexing="ij")
    return torch.stack([g.reshape(-1) for g in grids[::-1]], dim=1)


def wall_layers_around(lower: Sequence[float], upper: Sequence[float], spacing: float, layers: int, *,
                       open_top: bool = True, dtype: torch.dtype = torch.float64,
                       device: torch.device | str | None = None) -> Tensor:
    """``layers`` lattice layers of wall particles around the box ``[lower, upper]`` [m].

    The walls cover every face of the box except, with ``open_top``, the top face of the last axis
    (a tank open to the air). The lattice continues the one of ``lattice_block`` on the same box.
    """
    thick = layers * spacing
    outer_lo = [lo - thick for lo in lower]
    outer_hi = [hi + thick for hi in upper]
    if open_top:
        outer_hi[-1] = upper[-1]
    points = lattice_block(outer_lo, outer_hi, spacing, dtype=dtype, device=device)
    lo = torch.tensor(lower, dtype=dtype, device=device)
    hi = torch.tensor(upper, dtype=dtype, device=device)
    inside = ((points > lo) & (points < hi)).all(dim=1)
    return points[~inside]


def jitter(position: Tensor, amplitude: float, generator: torch.Generator) -> Tensor:
    """Uniform random displacement in ``[-amplitude, amplitude]`` per axis [m]; explicit RNG."""
    noise = torch.rand(position.shape, generator=generator, dtype=position.dtype, device="cpu")
    return position + (2.0 * noise.to(position.device) - 1.0) * amplitude
