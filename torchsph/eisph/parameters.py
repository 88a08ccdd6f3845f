"""Tensor-valued physical parameters of an ``EISPHStep``, for gradients and fitting.

``EISPHConfig`` holds Python floats and stays frozen: plain runs and dataset generation use it as
before, bit for bit. A ``PhysicalParameters`` module, handed to ``EISPHStep(...,
physical_parameters=...)``, overrides some of those floats with tensors, so that a loss can be
differentiated with respect to them:

* ``viscosity``: kinematic viscosity nu [m^2/s], a scalar;
* ``gravity``: a constant body force per unit mass [m/s^2], a ``[d]`` vector (replaces the step's
  ``body_force``);
* ``rest_density``: rho_0 [kg/m^3], a scalar (particle masses stay as they are, so the volumes
  ``m / rho_0`` follow it);
* ``smoothing_length``: the kernel's h [m], a scalar; the step then evaluates its kernel through
  ``ScaledKernel``, ``W(r; h) = h^-d W_1(r / h)``.

An entry left ``None`` keeps the step's float. Floats (and sequences) passed in become
``nn.Parameter`` (float64 unless ``dtype`` says otherwise), so the module is what an optimiser
sees; a tensor passed in is used as it is: an ``nn.Parameter`` is registered, any other tensor is
kept with its autograd history (``torch.autograd.gradcheck`` passes its inputs this way, and a
parameter can be the output of another model). Values are cast to the dtype of the positions at
use, so float64 parameters drive a float32 state. No range is enforced while learning (a step with
a negative viscosity runs); clamp or reparametrise in the model if that matters.

The neighbour list is data: with a learnable ``smoothing_length``, build pairs with a cutoff no
smaller than the current ``support_radius`` (plus a skin if h is expected to grow).
"""

from __future__ import annotations

from typing import Iterable, Sequence, Union

import torch
from torch import Tensor, nn

from torchsph.sph.kernels import Kernel

__all__ = ["PhysicalParameters", "ScaledKernel", "PARAMETER_NAMES"]

#: the physical parameters a ``PhysicalParameters`` module can carry
PARAMETER_NAMES = ("viscosity", "gravity", "rest_density", "smoothing_length")

Value = Union[float, Sequence[float], Tensor, None]


def _as_tensor_parameter(name: str, value: Value, dtype: torch.dtype) -> Tensor | None:
    if value is None or isinstance(value, Tensor):
        if isinstance(value, Tensor) and not value.is_floating_point():
            raise ValueError(f"PhysicalParameters.{name} must be a floating-point tensor, got {value.dtype}")
        return value
    try:
        tensor = torch.tensor(value, dtype=dtype)
    except (TypeError, ValueError):
        raise ValueError(f"PhysicalParameters.{name} must be a float, a sequence of floats or a tensor, "
                         f"got {value!r}") from None
    return nn.Parameter(tensor)


class PhysicalParameters(nn.Module):
    """Tensor overrides of an ``EISPHStep``'s physical parameters (see the module docstring).

    Args:
        viscosity: nu [m^2/s], scalar.
        gravity: ``[d]`` constant body acceleration [m/s^2].
        rest_density: rho_0 [kg/m^3], scalar.
        smoothing_length: h [m], scalar.
        dtype: dtype of the parameters made from floats.

    Example::

        step = torchsph.build_step(scene)
        params = PhysicalParameters.from_step(step, ["viscosity"])
        step = step.replace(physical_parameters=params)
        optimiser = torch.optim.Adam(step.parameters(), lr=1e-3)
    """

    viscosity: Tensor | None
    gravity: Tensor | None
    rest_density: Tensor | None
    smoothing_length: Tensor | None

    def __init__(
        self,
        *,
        viscosity: Value = None,
        gravity: Value = None,
        rest_density: Value = None,
        smoothing_length: Value = None,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        values = {"viscosity": viscosity, "gravity": gravity, "rest_density": rest_density,
                  "smoothing_length": smoothing_length}
        for name, value in values.items():
            tensor = _as_tensor_parameter(name, value, dtype)
            expected_dim = 1 if name == "gravity" else 0
            if tensor is not None and tensor.dim() != expected_dim:
                shape = "a [d] vector" if expected_dim else "a scalar"
                raise ValueError(f"PhysicalParameters.{name} must be {shape}, got shape {list(tensor.shape)}")
            setattr(self, name, tensor)

    @classmethod
    def from_step(cls, step: nn.Module, names: Iterable[str] = PARAMETER_NAMES, *,
                  dtype: torch.dtype = torch.float64) -> "PhysicalParameters":
        """Learnable copies of ``step``'s current values for ``names`` (a subset of ``PARAMETER_NAMES``).

        ``gravity`` needs a constant body force (``ConstantAcceleration``) or none (zeros).
        """
        from torchsph.eisph.forces import ConstantAcceleration

        names = tuple(names)
        unknown = [n for n in names if n not in PARAMETER_NAMES]
        if unknown:
            raise ValueError(f"unknown physical parameter(s) {unknown}; valid: {', '.join(PARAMETER_NAMES)}")
        current = getattr(step, "physical_parameters", None)
        values: dict[str, Value] = {}
        for name in names:
            existing = getattr(current, name, None) if current is not None else None
            if existing is not None:
                values[name] = float(existing) if existing.dim() == 0 else existing.detach().tolist()
            elif name == "viscosity":
                values[name] = step.config.viscosity
            elif name == "rest_density":
                values[name] = step.config.rest_density
            elif name == "smoothing_length":
                values[name] = step.kernel.smoothing_length
            else:
                force = step.body_force
                if force is None:
                    values[name] = [0.0] * step.kernel.dim
                elif isinstance(force, ConstantAcceleration):
                    values[name] = list(force.acceleration)
                else:
                    raise ValueError("PhysicalParameters.gravity needs a constant body force; the step has "
                                     f"{force!r}")
        return cls(**values, dtype=dtype)

    def extra_repr(self) -> str:
        parts = []
        for name in PARAMETER_NAMES:
            value = getattr(self, name)
            if value is not None:
                shown = value.item() if value.dim() == 0 else value.detach().tolist()
                parts.append(f"{name}={shown!r}")
        return ", ".join(parts)


def _like(value: Tensor, like: Tensor) -> Tensor:
    return value.to(dtype=like.dtype, device=like.device)


class ScaledKernel:
    """A kernel with a tensor smoothing length: ``W(r; h) = h^-d W_1(r / h)``, differentiable in h.

    ``W_1`` is the same kernel built with h = 1 m, so values equal the float kernel's to rounding.
    Quacks like ``Kernel`` for the step (``w``, ``dw_dr``, ``grad_w``, ``w_zero``,
    ``smoothing_length``, ``support_radius``, ``dim``); ``smoothing_length`` and ``w_zero`` are
    tensors, ``support_radius`` is a float (for the neighbour search, no gradient).

    Args:
        base: the kernel whose shape is used (its own h is ignored).
        smoothing_length: scalar tensor h [m].

    References:
        Monaghan (2005), Rep. Prog. Phys. 68:1703, doi:10.1088/0034-4885/68/8/R01, eq. (2.2)
        (the scaling ``W(r, h) = h^-d f(r / h)``).
    """

    def __init__(self, base: Kernel, smoothing_length: Tensor) -> None:
        unit_type = type(base.unit) if isinstance(base, ScaledKernel) else type(base)
        self.unit: Kernel = unit_type(1.0, base.dim)
        self.dim = base.dim
        self.name = self.unit.name
        self.smoothing_length = smoothing_length

    @property
    def support_radius(self) -> float:
        """Support radius at the current h [m] (a float: the neighbour search does not differentiate)."""
        return self.unit.support_radius * float(self.smoothing_length.detach())

    @property
    def w_zero(self) -> Tensor:
        """``W(0) = h^-d W_1(0)`` [m^-d]."""
        return self.unit.w_zero / self.smoothing_length**self.dim

    def w(self, dist: Tensor) -> Tensor:
        """``W(r)`` [m^-d], ``[E] -> [E]``."""
        h = _like(self.smoothing_length, dist)
        return self.unit.w(dist / h) / h**self.dim

    def dw_dr(self, dist: Tensor) -> Tensor:
        """``dW/dr`` [m^-(d+1)], ``[E] -> [E]``."""
        h = _like(self.smoothing_length, dist)
        return self.unit.dw_dr(dist / h) / h ** (self.dim + 1)

    def dw_dr_over_r(self, dist: Tensor) -> Tensor:
        """``(dW/dr) / r`` [m^-(d+2)], ``[E] -> [E]``, finite at ``r = 0``."""
        h = _like(self.smoothing_length, dist)
        return self.unit.dw_dr_over_r(dist / h) / h ** (self.dim + 2)

    def w_and_dw_dr_over_r(self, dist: Tensor) -> tuple[Tensor, Tensor]:
        """``(W(r), (dW/dr) / r)``, as ``Kernel.w_and_dw_dr_over_r``."""
        return self.w(dist), self.dw_dr_over_r(dist)

    def grad_w(self, r_ij: Tensor, dist: Tensor) -> Tensor:
        """``∇_i W_ij`` [m^-(d+1)], ``[E, d]``; zero (with a finite gradient) at ``r = 0``."""
        h = _like(self.smoothing_length, dist)
        return self.unit.grad_w(r_ij / h, dist / h) / h ** (self.dim + 1)

    def __repr__(self) -> str:
        return f"ScaledKernel({type(self.unit).__name__}, smoothing_length={float(self.smoothing_length)!r})"
