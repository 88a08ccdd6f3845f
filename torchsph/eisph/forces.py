"""Non-pressure accelerations: viscosity and body forces."""

from __future__ import annotations

import math
from typing import Callable, Sequence, Union

import torch
from torch import Tensor

from torchsph.backend import gather_rows, scaled_rows
from torchsph.checks import require
from torchsph.eisph.config import ViscosityForm
from torchsph.sph.operators import PairGeometry, rowwise_dot
from torchsph.sph.scatter import sum_over_neighbours

__all__ = ["BodyForce", "ConstantAcceleration", "ReversePoiseuilleAcceleration", "as_body_force",
           "viscous_acceleration"]

BodyForce = Callable[[Tensor], Tensor]
"""A body force per unit mass: ``position [N, d] -> acceleration [N, d]`` [m/s^2].

``ConstantAcceleration`` and ``ReversePoiseuilleAcceleration`` are the described ones: the step
evaluates them, and a LagrangeBench dataset exports them as its ``force.py`` through
``force_fn_source`` (``torchsph.datasets.lagrangebench.force_py_source``). Any other callable (an
``nn.Module``, say) drives the step but has no ``force.py``.
"""


def _jnp_array(values: Sequence[float]) -> str:
    return "jnp.array([" + ", ".join(repr(float(v)) for v in values) + "])"


class ConstantAcceleration:
    """The same acceleration everywhere (gravity) [m/s^2]."""

    def __init__(self, acceleration: Sequence[float]) -> None:
        self.acceleration = tuple(float(a) for a in acceleration)
        self._vectors: dict[tuple[torch.dtype, torch.device], Tensor] = {}

    def __call__(self, position: Tensor) -> Tensor:
        if len(self.acceleration) != position.shape[1]:
            raise ValueError(f"body force has {len(self.acceleration)} components, positions have d = "
                             f"{position.shape[1]}")
        if torch.compiler.is_compiling():
            a = torch.tensor(self.acceleration, dtype=position.dtype, device=position.device)
        else:
            # Made once per dtype and device: a tensor from a Python tuple costs more than the step's
            # small ops. The expanded view is read-only by convention, as before.
            key = (position.dtype, position.device)
            a = self._vectors.get(key)
            if a is None:
                a = self._vectors[key] = torch.tensor(self.acceleration, dtype=position.dtype, device=position.device)
        return a.expand_as(position)

    @property
    def dim(self) -> int:
        return len(self.acceleration)

    @property
    def magnitude(self) -> float:
        return sum(a * a for a in self.acceleration) ** 0.5

    def force_fn_source(self) -> str:
        """LagrangeBench's ``force_fn(r: (d,)) -> (d,)`` as JAX source; ``zeros_like(r)`` makes the
        output follow ``r``'s dtype."""
        require(self.dim in (2, 3) and all(math.isfinite(a) for a in self.acceleration),
                "ConstantAcceleration.acceleration", "2 or 3 finite numbers for a force.py", self.acceleration)
        return f"def force_fn(r):\n    return jnp.zeros_like(r) + {_jnp_array(self.acceleration)}\n"

    def __repr__(self) -> str:
        return f"ConstantAcceleration({self.acceleration})"


class ReversePoiseuilleAcceleration:
    """``+magnitude`` along x where ``y <= interface_y``, ``-magnitude`` above it [m/s^2]:
    ``position [N, d] -> [N, d]``.

    LagrangeBench's RPF ``force.py`` is this rule with ``magnitude = 1``, ``interface_y = 1`` [m]
    (``jnp.where(r[1] > 1, -1, 1)`` on x).

    Args:
        dim: 2 or 3.
        magnitude: [m/s^2].
        interface_y: [m]; the comparison ``y > interface_y`` is strict.
    """

    def __init__(self, dim: int, magnitude: float = 1.0, interface_y: float = 1.0) -> None:
        require(dim in (2, 3), "ReversePoiseuilleAcceleration.dim", "2 or 3", dim)
        self.dim = int(dim)
        self.magnitude = float(magnitude)
        self.interface_y = float(interface_y)
        for name in ("magnitude", "interface_y"):
            require(math.isfinite(getattr(self, name)), f"ReversePoiseuilleAcceleration.{name}", "finite",
                    getattr(self, name))

    def __call__(self, position: Tensor) -> Tensor:
        out = torch.zeros_like(position)
        # As a tensor of the positions' dtype: a magnitude beyond float32 becomes inf (the run's guard
        # reports it) instead of failing the scalar conversion.
        magnitude = position.new_tensor(self.magnitude)
        out[:, 0] = torch.where(position[:, 1] > self.interface_y, -magnitude, magnitude)
        return out

    def force_fn_source(self) -> str:
        """LagrangeBench's ``force_fn(r: (d,)) -> (d,)`` as JAX source: ``jnp.where``, not ``if``, so
        that it traces under ``vmap``."""
        above = [-self.magnitude] + [0.0] * (self.dim - 1)
        below = [self.magnitude] + [0.0] * (self.dim - 1)
        return ("def force_fn(r):\n"
                f"    return jnp.where(r[1] > {self.interface_y!r}, {_jnp_array(above)}, {_jnp_array(below)})\n")

    def __repr__(self) -> str:
        return (f"ReversePoiseuilleAcceleration(dim={self.dim}, magnitude={self.magnitude}, "
                f"interface_y={self.interface_y})")


def as_body_force(value: Union[BodyForce, Sequence[float], None]) -> BodyForce | None:
    """A callable body force from a vector, a callable, or ``None`` (no body force)."""
    if value is None or callable(value):
        return value
    vector = tuple(float(v) for v in value)
    return None if all(v == 0.0 for v in vector) else ConstantAcceleration(vector)


def viscous_acceleration(
    velocity: Tensor,
    sender_velocity: Tensor,
    volume: Tensor,
    geometry: PairGeometry,
    *,
    viscosity: float | Tensor,
    form: ViscosityForm,
    sender_weight: Tensor | None = None,
) -> Tensor:
    """Laminar viscous acceleration ``nu ∇²u`` [m/s^2] of every receiver. Shapes ``[N, d] -> [N, d]``.

    Args:
        velocity: ``[N, d]`` receiver velocities u_i [m/s].
        sender_velocity: ``[N, d]`` velocities used for senders (wall ghost velocities for no-slip).
        volume: ``[N]`` particle volumes m_j / rho_j [m^d].
        geometry: pair geometry at the current positions.
        viscosity: kinematic viscosity nu [m^2/s]: a float, a scalar tensor to differentiate, or an
            ``[N]`` tensor per receiver (a batch whose scenes differ in it).
        form: ``ViscosityForm.CLEARY`` (factor 2(d+2), ``docs/scheme.md`` §9), ``MORRIS`` or ``NORMALISED``.
        sender_weight: optional ``[N]`` 0/1 weights of senders (free-slip walls drop out).

    References:
        Cleary & Monaghan (1999), J. Comput. Phys. 148:227, doi:10.1006/jcph.1998.6118 (factor 2(d+2):
        Español & Revenga 2003, Phys. Rev. E 67:026705); Morris, Fox & Zhu (1997), J. Comput. Phys.
        136:214, doi:10.1006/jcph.1997.5776; Fatehi & Manzari (2011), Comput. Math. Appl. 61:482,
        doi:10.1016/j.camwa.2010.11.028 (the normalised form).
    """
    pairs = geometry.pairs
    n, d = velocity.shape
    per_receiver = isinstance(viscosity, Tensor) and viscosity.dim() == 1
    if per_receiver:
        viscosity = gather_rows(viscosity, pairs.receiver)
    u_ij = gather_rows(velocity, pairs.receiver) - gather_rows(sender_velocity, pairs.sender)
    sender_volume = volume if sender_weight is None else volume * sender_weight
    if form is ViscosityForm.CLEARY:
        # sum_j V_j 2(d+2) nu (u_ij . r_ij) / (r^2 + eta^2) ∇W_ij; a shared nu scales the [N] volumes
        # before the gather (the same values, one product per particle).
        coefficient = 2.0 * (d + 2) * viscosity
        scaled_v_j = (coefficient * gather_rows(sender_volume, pairs.sender) if per_receiver
                      else gather_rows(coefficient * sender_volume, pairs.sender))
        scale = scaled_v_j * geometry.clipped_ij * rowwise_dot(u_ij, pairs.r_ij)
        values = scaled_rows(scale, pairs.r_ij)
    elif form is ViscosityForm.MORRIS:
        # sum_j V_j 2 nu (r_ij . ∇W_ij) / (r^2 + eta^2) u_ij
        v_j = gather_rows(sender_volume, pairs.sender)
        values = scaled_rows((2.0 * viscosity) * v_j * geometry.laplacian_ij, u_ij)
    else:
        # Morris weights times (c_i + c_j) / 2, c_i = -d / sum_j V_j F_ij r_ij^2 (all senders, walls
        # included, so a free-slip wall does not look like a truncated support).
        v_j = gather_rows(sender_volume, pairs.sender)
        all_v_j = gather_rows(volume, pairs.sender)
        moment = sum_over_neighbours(all_v_j * geometry.laplacian_ij * pairs.dist**2, pairs, n)
        scale = torch.where(moment < 0, -d / torch.where(moment < 0, moment, -1.0), 1.0)
        c_ij = 0.5 * (gather_rows(scale, pairs.receiver) + gather_rows(scale, pairs.sender))
        values = scaled_rows((2.0 * viscosity) * v_j * geometry.laplacian_ij * c_ij, u_ij)
    return sum_over_neighbours(values, pairs, n)
