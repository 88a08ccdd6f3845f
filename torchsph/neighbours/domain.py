"""The simulation box: bounds, periodic axes, and the one place where ``r_ij`` is formed."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

__all__ = ["Domain"]


def _as_float_tuple(name: str, values: Sequence[float]) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except TypeError as exc:  # a scalar, say
        raise ValueError(f"Domain.{name} must be a sequence of d floats, got {values!r}") from exc
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"Domain.{name} must be finite, got {out}")
    return out


@dataclass(frozen=True)
class Domain:
    """An axis-aligned box ``[lower, upper]`` with a periodic flag per axis.

    Args:
        lower: ``[d]`` lower corner [m].
        upper: ``[d]`` upper corner [m]; ``upper > lower`` on every axis.
        periodic: ``[d]`` per-axis flag; on a periodic axis positions wrap and distances use the
            minimum image. A single bool applies to every axis.

    Non-periodic axes are closed walls of the neighbour search: a particle outside them is an error.
    """

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    periodic: tuple[bool, ...] = ()

    def __init__(
        self,
        lower: Sequence[float],
        upper: Sequence[float],
        periodic: bool | Sequence[bool] = False,
    ) -> None:
        lo = _as_float_tuple("lower", lower)
        hi = _as_float_tuple("upper", upper)
        if len(lo) != len(hi) or len(lo) not in (1, 2, 3):
            raise ValueError(
                f"Domain.lower and Domain.upper must both have length d in {{1, 2, 3}}, "
                f"got {len(lo)} and {len(hi)}"
            )
        if isinstance(periodic, bool):
            per = (periodic,) * len(lo)
        else:
            per = tuple(bool(p) for p in periodic)
        if len(per) != len(lo):
            raise ValueError(f"Domain.periodic must have length d = {len(lo)}, got {len(per)}")
        for axis, (a, b) in enumerate(zip(lo, hi)):
            if not b > a:
                raise ValueError(f"Domain.upper must exceed Domain.lower on every axis; axis {axis}: {a} >= {b}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        object.__setattr__(self, "periodic", per)

    @classmethod
    def unit_box(cls, dim: int, periodic: bool | Sequence[bool] = False) -> "Domain":
        """The box ``[0, 1]^dim``."""
        return cls((0.0,) * dim, (1.0,) * dim, periodic)

    @property
    def dim(self) -> int:
        return len(self.lower)

    @property
    def size(self) -> tuple[float, ...]:
        """Edge lengths ``upper - lower`` [m]."""
        return tuple(b - a for a, b in zip(self.lower, self.upper))

    @property
    def any_periodic(self) -> bool:
        return any(self.periodic)

    def _tensor(self, values: Sequence[float], like: Tensor) -> Tensor:
        return torch.tensor(values, dtype=like.dtype, device=like.device)

    def displacement(self, x_i: Tensor, x_j: Tensor) -> Tensor:
        """``r_ij = x_i - x_j`` [m], wrapped to the minimum image on periodic axes. Shapes ``[E, d]``."""
        r_ij = x_i - x_j
        return self.minimum_image(r_ij)

    def minimum_image(self, r_ij: Tensor, *, axis: int | None = None) -> Tensor:
        """Wrap displacements ``[E, d]`` into ``(-L/2, L/2]`` on periodic axes (no-op elsewhere); with
        ``axis``, ``r_ij`` ``[E]`` holds the components along that axis alone.

        The one minimum image of the package: the neighbour search, the pair lists and the Verlet
        lists all call it, so a pair's ``r_ij`` is the same number wherever it is formed.
        """
        if axis is not None:
            if not self.periodic[axis]:
                return r_ij
            length = self.size[axis]
            return r_ij - length * torch.round(r_ij * (1.0 / length))
        if not self.any_periodic:
            return r_ij
        length = self._tensor([s if p else 0.0 for s, p in zip(self.size, self.periodic)], r_ij)
        inv = self._tensor([1.0 / s if p else 0.0 for s, p in zip(self.size, self.periodic)], r_ij)
        # round() is half-to-even, hence odd-symmetric: minimum_image(-r) == -minimum_image(r) exactly.
        return r_ij - length * torch.round(r_ij * inv)

    def wrap(self, position: Tensor) -> Tensor:
        """Map positions ``[N, d]`` back into the box on periodic axes [m]."""
        if not self.any_periodic:
            return position
        lower = self._tensor(self.lower, position)
        length = self._tensor(self.size, position)
        wrapped = lower + torch.remainder(position - lower, length)
        mask = torch.tensor(self.periodic, device=position.device)
        return torch.where(mask, wrapped, position)

    def outside(self, position: Tensor) -> Tensor:
        """``[N]`` bool: particles outside the box on a non-periodic axis."""
        if all(self.periodic):
            return position.new_zeros(position.shape[0], dtype=torch.bool)
        lower = self._tensor(self.lower, position)
        upper = self._tensor(self.upper, position)
        bad = (position < lower) | (position > upper)
        closed = torch.tensor([not p for p in self.periodic], device=position.device)
        return (bad & closed).any(dim=1)
