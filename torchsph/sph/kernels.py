"""SPH smoothing kernels.

Every kernel has the form ``W(r, h) = sigma_d * f(q)`` with ``q = r / h``,
where ``r`` is the inter-particle distance [m] and ``h`` is the
**smoothing length** [m] -- not the support radius.  The kernel is
compactly supported on ``r < support_radius`` with

* ``support_radius = 2 h`` for the cubic spline and the Wendland kernels,
* ``support_radius = 3 h`` for the quintic spline.

``sigma_d`` (attribute :attr:`Kernel.sigma`) is the full normalisation
constant including the ``1 / h**d`` factor, chosen so that the integral of
``W`` over ``R^d`` is one; ``W`` therefore has units of ``m**-d``.  The
constants match ``tests/data/ref_kernels.csv``.

Kernels provided:

* :class:`CubicSpline` -- M4 B-spline, Monaghan & Lattanzio (1985),
  *A refined particle method for astrophysical problems*, A&A 149, 135.
* :class:`QuinticSpline` -- M6 B-spline as used by Morris, Fox & Zhu (1997),
  *Modeling low Reynolds number incompressible flows using SPH*,
  J. Comput. Phys. 136, 214.
* :class:`WendlandC2`, :class:`WendlandC4` -- Wendland (1995),
  *Piecewise polynomial, positive definite and compactly supported radial
  functions of minimal degree*, Adv. Comput. Math. 4, 389; written in the
  support-``2h`` form of Dehnen & Aly (2012), *Improving convergence in
  smoothed particle hydrodynamics simulations without pairing instability*,
  MNRAS 425, 1068.  In 1D the 1D Wendland functions ``psi_{1,1}`` and
  ``psi_{1,2}`` are used (the 2D/3D polynomials are not positive definite
  in 1D).

All evaluation methods take torch tensors and return tensors with the same
dtype and device.  They are branch-free (``clamp``/polynomial pieces only)
so they vectorise over millions of particle pairs and are differentiable
with autograd.
"""

from __future__ import annotations

import math
import operator
from typing import ClassVar

import torch

from torchsph.backend import scaled_rows

__all__ = [
    "Kernel",
    "CubicSpline",
    "QuinticSpline",
    "WendlandC2",
    "WendlandC4",
    "KERNELS",
    "kernel_from_name",
]


class Kernel:
    """Abstract base class of a radially symmetric, compactly supported SPH kernel.

    Subclasses define the dimensionless shape ``f(q)`` (:meth:`_f`) and its
    derivative ``f'(q)`` (:meth:`_df`), both evaluated from the distance
    ``r``, plus ``f(0)``, the support in units of ``h`` and the
    dimensionless constants ``sigma_d * h**d``.  Instances are immutable by
    convention: build a new kernel to change ``h``.

    Args:
        smoothing_length: Smoothing length ``h`` [m] (not the support
            radius). Must be finite and > 0.
        dim: Spatial dimension, one of 1, 2, 3.

    Raises:
        ValueError: If ``smoothing_length`` is not a finite number > 0 or
            ``dim`` is not 1, 2 or 3.

    Attributes:
        name: Short lowercase identifier (key in :data:`KERNELS`).
        smoothing_length: Smoothing length ``h`` [m].
        dim: Spatial dimension.
        support_radius: ``2h`` or ``3h`` [m] (property).
        sigma: Normalisation ``sigma_d`` [m^-d] (property).
        w_zero: ``W(0)`` [m^-d] (property).
    """

    name: ClassVar[str] = ""
    #: Support radius in units of ``h``.
    _support_over_h: ClassVar[float] = 0.0
    #: ``sigma_d * h**d`` for ``d = 1, 2, 3`` (dimensionless).
    _sigma_h_pow_d: ClassVar[dict[int, float]] = {}
    #: ``f(0)``, per dimension (the 1D Wendland forms differ from 2D/3D).
    _f_zero: ClassVar[dict[int, float]] = {}

    def __init__(self, smoothing_length: float, dim: int) -> None:
        if type(self) is Kernel:
            raise TypeError("Kernel is abstract; use a subclass such as CubicSpline")
        if isinstance(smoothing_length, bool):
            raise ValueError(
                f"smoothing_length must be a finite number > 0, got {smoothing_length!r}"
            )
        try:
            h = float(smoothing_length)
        except (TypeError, ValueError):
            raise ValueError(
                f"smoothing_length must be a finite number > 0, got {smoothing_length!r}"
            ) from None
        if not (math.isfinite(h) and h > 0.0):
            raise ValueError(
                f"smoothing_length must be a finite number > 0, got {smoothing_length!r}"
            )
        if isinstance(dim, bool):
            raise ValueError(f"dim must be one of 1, 2, 3, got {dim!r}")
        try:
            d = operator.index(dim)
        except TypeError:
            raise ValueError(f"dim must be one of 1, 2, 3, got {dim!r}") from None
        if d not in (1, 2, 3):
            raise ValueError(f"dim must be one of 1, 2, 3, got {dim!r}")

        self.smoothing_length: float = h
        self.dim: int = d
        self._inv_h = 1.0 / h
        self._support = self._support_over_h * h
        self._sigma = self._sigma_h_pow_d[d] / h**d
        # dW/dr = sigma * f'(q) / h
        self._sigma_over_h = self._sigma / h
        self._setup()

    def _setup(self) -> None:
        """Hook for subclasses to pick dimension-specific forms."""

    # ------------------------------------------------------------------
    # Scalar properties
    # ------------------------------------------------------------------
    @property
    def support_radius(self) -> float:
        """Radius [m] beyond which ``W`` is exactly zero (2h or 3h)."""
        return self._support

    @property
    def sigma(self) -> float:
        """Normalisation constant ``sigma_d`` [m^-d], including ``1/h**d``."""
        return self._sigma

    @property
    def w_zero(self) -> float:
        """Kernel value at the origin, ``W(0) = sigma_d f(0)`` [m^-d]."""
        return self._sigma * self._f_zero[self.dim]

    # ------------------------------------------------------------------
    # Shape function (dimensionless), implemented by subclasses
    # ------------------------------------------------------------------
    # Subclasses receive the distance r, not q, and must make W and dW/dr
    # exactly 0 for r >= support_radius.  Forming q = r * (1/h) and clamping
    # (3 - q)_+ alone is not enough: q can round to 3 - 1 ulp at
    # r == support_radius and leave W ~ 1e-79 there.
    def _f(self, dist: torch.Tensor) -> torch.Tensor:
        """Dimensionless shape ``f(r/h)``; exactly 0 for ``r >= support_radius``."""
        raise NotImplementedError

    def _df(self, dist: torch.Tensor) -> torch.Tensor:
        """Derivative ``f'(r/h)``; exactly 0 for ``r >= support_radius``."""
        raise NotImplementedError

    def dw_dr_over_r(self, dist: torch.Tensor) -> torch.Tensor:
        """``(dW/dr) / r`` [m^-(d+2)], finite and zero-safe at ``r = 0``: ``∇_i W_ij`` is this times ``r_ij``.

        The default divides by a safe denominator; at ``r = 0`` the result
        is ``dW/dr(0) / 1 = 0`` for all kernels here (``f'(0) = 0``), and
        ``torch.where`` keeps the backward pass finite. The Wendland kernels
        evaluate it in closed form (its limit at ``r = 0``, no division).

        Args:
            dist: Distances ``r >= 0`` [m], shape ``[E]``.
        """
        dw = self.dw_dr(dist)
        safe = torch.where(dist > 0, dist, 1.0)
        return dw / safe

    def w_and_dw_dr_over_r(self, dist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(W(r), (dW/dr) / r)`` together (the pair geometry needs both), sharing what they share.

        Each elementwise pass over the pairs costs about as much as moving its operands through
        memory; kernels with common terms (the Wendland ``(1 - q/2)_+`` powers) compute them once.
        """
        return self.w(dist), self.dw_dr_over_r(dist)

    # ------------------------------------------------------------------
    # Public tensor API
    # ------------------------------------------------------------------
    def w(self, dist: torch.Tensor) -> torch.Tensor:
        """Kernel value ``W(r)``.

        Args:
            dist: Distances ``r >= 0`` [m], shape ``[E]`` (any shape works).

        Returns:
            ``W(r)`` [m^-d], same shape, dtype and device as ``dist``;
            exactly 0 for ``r >= support_radius``.
        """
        return self._sigma * self._f(dist)

    def dw_dr(self, dist: torch.Tensor) -> torch.Tensor:
        """Radial derivative ``dW/dr`` (``<= 0``).

        Args:
            dist: Distances ``r >= 0`` [m], shape ``[E]``.

        Returns:
            ``dW/dr`` [m^-(d+1)], same shape, dtype and device as ``dist``;
            exactly 0 for ``r >= support_radius`` and at ``r = 0``.
        """
        return self._sigma_over_h * self._df(dist)

    def grad_w(self, r_ij: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
        """Kernel gradient with respect to ``x_i``.

        ``grad_i W_ij = dW/dr(r_ij) * r_ij / |r_ij|`` with
        ``r_ij = x_i - x_j``.  Safe at ``dist == 0``: the gradient is 0
        there (for ``r_ij == 0``) and autograd through it stays finite.

        Args:
            r_ij: Separation vectors ``x_i - x_j`` [m], shape ``[E, d]``.
            dist: Their norms ``|r_ij|`` [m], shape ``[E]``.

        Returns:
            Gradient [m^-(d+1)], shape ``[E, d]``, dtype/device of ``r_ij``.
        """
        return scaled_rows(self.dw_dr_over_r(dist), r_ij)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(smoothing_length={self.smoothing_length!r}, "
            f"dim={self.dim})"
        )


def _outer_piece(dist: torch.Tensor, q: torch.Tensor, support: float, c: float) -> torch.Tensor:
    """Outermost B-spline piece ``(c - q)_+``, forced to 0 for ``r >= support``.

    The inner pieces are taken from ``q`` so that at ``r = 0`` every piece
    is an exact integer and ``f'(0) = 0`` holds exactly (the B-spline sums
    cancel: ``-5*81 + 30*16 - 75 = 0``); the mask makes the support exact.
    """
    return torch.where(dist < support, torch.clamp(c - q, min=0.0), 0.0)


class CubicSpline(Kernel):
    """Cubic B-spline (M4) kernel, Monaghan & Lattanzio (1985); support 2h.

    ``f(q) = 1 - 3/2 q^2 + 3/4 q^3`` for ``q < 1``, ``1/4 (2-q)^3`` for
    ``1 <= q < 2``, else 0; ``sigma_d = 2/(3h), 10/(7 pi h^2), 1/(pi h^3)``.
    Evaluated branch-free as ``f = a^3/4 - b^3`` with ``a = (2-q)_+``,
    ``b = (1-q)_+``.

    Args:
        smoothing_length: Smoothing length ``h`` [m].
        dim: Spatial dimension (1, 2 or 3).
    """

    name = "cubic_spline"
    _support_over_h = 2.0
    _sigma_h_pow_d = {1: 2.0 / 3.0, 2: 10.0 / (7.0 * math.pi), 3: 1.0 / math.pi}
    _f_zero = {1: 1.0, 2: 1.0, 3: 1.0}

    def _pieces(self, dist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = dist * self._inv_h
        a = _outer_piece(dist, q, self._support, 2.0)  # (2 - q)_+
        b = torch.clamp(1.0 - q, min=0.0)  # (1 - q)_+
        return a, b

    def _f(self, dist: torch.Tensor) -> torch.Tensor:
        a, b = self._pieces(dist)
        return 0.25 * (a * a * a) - b * b * b

    def _df(self, dist: torch.Tensor) -> torch.Tensor:
        a, b = self._pieces(dist)
        return 3.0 * (b * b) - 0.75 * (a * a)


class QuinticSpline(Kernel):
    """Quintic B-spline (M6) kernel, Morris, Fox & Zhu (1997); support 3h.

    ``f(q) = (3-q)_+^5 - 6 (2-q)_+^5 + 15 (1-q)_+^5``;
    ``sigma_d = 1/(120 h), 7/(478 pi h^2), 1/(120 pi h^3)``.

    Args:
        smoothing_length: Smoothing length ``h`` [m].
        dim: Spatial dimension (1, 2 or 3).
    """

    name = "quintic_spline"
    _support_over_h = 3.0
    _sigma_h_pow_d = {
        1: 1.0 / 120.0,
        2: 7.0 / (478.0 * math.pi),
        3: 1.0 / (120.0 * math.pi),
    }
    # 3^5 - 6 * 2^5 + 15 = 66
    _f_zero = {1: 66.0, 2: 66.0, 3: 66.0}

    def _pieces(self, dist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q = dist * self._inv_h
        a = _outer_piece(dist, q, self._support, 3.0)  # (3 - q)_+
        b = torch.clamp(2.0 - q, min=0.0)  # (2 - q)_+
        c = torch.clamp(1.0 - q, min=0.0)  # (1 - q)_+
        return a, b, c

    def _f(self, dist: torch.Tensor) -> torch.Tensor:
        a, b, c = self._pieces(dist)
        a2 = a * a
        b2 = b * b
        c2 = c * c
        return a2 * a2 * a - 6.0 * (b2 * b2 * b) + 15.0 * (c2 * c2 * c)

    def _df(self, dist: torch.Tensor) -> torch.Tensor:
        a, b, c = self._pieces(dist)
        a2 = a * a
        b2 = b * b
        c2 = c * c
        return 30.0 * (b2 * b2) - 5.0 * (a2 * a2) - 75.0 * (c2 * c2)


class _Wendland(Kernel):
    """Shared machinery of the Wendland kernels (support 2h).

    With ``t = (1 - q/2)_+`` each kernel has ``f'(q) = q * g(q)`` for a
    polynomial ``g`` times a power of ``t``, so ``(dW/dr)/r`` is evaluated
    in closed form without any division (zero-safe, no ``where``).
    """

    _support_over_h = 2.0

    def _setup(self) -> None:
        self._one_d = self.dim == 1
        self._two_h = 2.0 * self.smoothing_length
        self._inv_two_h = 0.5 * self._inv_h

    def _t(self, dist: torch.Tensor) -> torch.Tensor:
        """``t = (1 - q/2)_+``, exactly 0 for ``r >= 2h``."""
        return torch.clamp(self._two_h - dist, min=0.0) * self._inv_two_h

    def _g(self, dist: torch.Tensor) -> torch.Tensor:
        """``f'(q) / q``, finite at ``q = 0`` and 0 beyond the support."""
        raise NotImplementedError

    def _df(self, dist: torch.Tensor) -> torch.Tensor:
        return (dist * self._inv_h) * self._g(dist)

    def dw_dr_over_r(self, dist: torch.Tensor) -> torch.Tensor:
        # (dW/dr)/r = sigma f'(q) / (h r) = sigma g(q) / h^2
        return (self._sigma_over_h * self._inv_h) * self._g(dist)


class WendlandC2(_Wendland):
    """Wendland C2 kernel (Wendland 1995; Dehnen & Aly 2012 form); support 2h.

    2D/3D: ``f(q) = (1-q/2)_+^4 (1 + 2q)``, ``f'(q) = -5 q (1-q/2)_+^3``,
    ``sigma_d = 7/(4 pi h^2), 21/(16 pi h^3)``.
    1D (``psi_{1,1}``): ``f(q) = (1-q/2)_+^3 (1 + 3q/2)``,
    ``f'(q) = -3 q (1-q/2)_+^2``, ``sigma_1 = 5/(8h)``.

    Args:
        smoothing_length: Smoothing length ``h`` [m].
        dim: Spatial dimension (1, 2 or 3).
    """

    name = "wendland_c2"
    _sigma_h_pow_d = {1: 5.0 / 8.0, 2: 7.0 / (4.0 * math.pi), 3: 21.0 / (16.0 * math.pi)}
    _f_zero = {1: 1.0, 2: 1.0, 3: 1.0}

    def _setup(self) -> None:
        super()._setup()
        # W = t^4 (sigma + (2 sigma / h) r) and (dW/dr)/r = (-5 sigma / h^2) t^3, t = (1 - q/2)_+:
        # the constants folded, one t for both.
        self._w_slope = 2.0 * self._sigma * self._inv_h
        self._g_scale = -5.0 * self._sigma_over_h * self._inv_h

    def w_and_dw_dr_over_r(self, dist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self._one_d:
            return super().w_and_dw_dr_over_r(dist)
        t = self._t(dist)
        t2 = t * t
        return (t2 * t2) * (dist * self._w_slope + self._sigma), (t2 * t) * self._g_scale

    def _f(self, dist: torch.Tensor) -> torch.Tensor:
        t = self._t(dist)
        q = dist * self._inv_h
        t2 = t * t
        if self._one_d:
            return t2 * t * (1.0 + 1.5 * q)
        return t2 * t2 * (1.0 + 2.0 * q)

    def _g(self, dist: torch.Tensor) -> torch.Tensor:
        t = self._t(dist)
        if self._one_d:
            return -3.0 * (t * t)
        return -5.0 * (t * t * t)


class WendlandC4(_Wendland):
    """Wendland C4 kernel (Wendland 1995; Dehnen & Aly 2012 form); support 2h.

    2D/3D: ``f(q) = (1-q/2)_+^6 (1 + 3q + 35/12 q^2)``,
    ``f'(q) = -14/3 q (1 + 5q/2) (1-q/2)_+^5``,
    ``sigma_d = 9/(4 pi h^2), 495/(256 pi h^3)``.
    1D (``psi_{1,2}``): ``f(q) = (1-q/2)_+^5 (1 + 5q/2 + 2q^2)``,
    ``f'(q) = -7/2 q (1 + 2q) (1-q/2)_+^4``, ``sigma_1 = 3/(4h)``.

    Args:
        smoothing_length: Smoothing length ``h`` [m].
        dim: Spatial dimension (1, 2 or 3).
    """

    name = "wendland_c4"
    _sigma_h_pow_d = {
        1: 3.0 / 4.0,
        2: 9.0 / (4.0 * math.pi),
        3: 495.0 / (256.0 * math.pi),
    }
    _f_zero = {1: 1.0, 2: 1.0, 3: 1.0}

    def _f(self, dist: torch.Tensor) -> torch.Tensor:
        t = self._t(dist)
        q = dist * self._inv_h
        t2 = t * t
        t4 = t2 * t2
        if self._one_d:
            return t4 * t * (1.0 + q * (2.5 + 2.0 * q))
        return t4 * t2 * (1.0 + q * (3.0 + (35.0 / 12.0) * q))

    def _g(self, dist: torch.Tensor) -> torch.Tensor:
        t = self._t(dist)
        q = dist * self._inv_h
        t2 = t * t
        t4 = t2 * t2
        if self._one_d:
            return -3.5 * t4 * (1.0 + 2.0 * q)
        return (-14.0 / 3.0) * t4 * t * (1.0 + 2.5 * q)


#: Kernel classes by their :attr:`Kernel.name`.
KERNELS: dict[str, type[Kernel]] = {
    cls.name: cls for cls in (CubicSpline, QuinticSpline, WendlandC2, WendlandC4)
}


def kernel_from_name(name: str, smoothing_length: float, dim: int) -> Kernel:
    """Construct a kernel from its short name.

    Args:
        name: One of the keys of :data:`KERNELS` (``"cubic_spline"``,
            ``"quintic_spline"``, ``"wendland_c2"``, ``"wendland_c4"``).
        smoothing_length: Smoothing length ``h`` [m] (not the support radius).
        dim: Spatial dimension (1, 2 or 3).

    Returns:
        The kernel instance.

    Raises:
        ValueError: If ``name`` is unknown (the message lists valid names),
            or the constructor arguments are invalid.
    """
    try:
        cls = KERNELS[name]
    except (KeyError, TypeError):
        valid = ", ".join(sorted(KERNELS))
        raise ValueError(f"unknown kernel name {name!r}; valid names: {valid}") from None
    return cls(smoothing_length, dim)
