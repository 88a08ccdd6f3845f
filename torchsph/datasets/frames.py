"""Frame-unit kinematics: velocities and accelerations as finite differences of stored positions.

Learned-simulator datasets store positions only.  LagrangeBench, DeepMind's
"Learning to Simulate" and geoelements/gns rebuild everything else with "dt = 1
per frame":

.. math::

    v_t = \\mathrm{disp}(x_t, x_{t-1}), \\qquad a_t = v_{t+1} - v_t ,

in position units per frame (m/frame and m/frame^2), *not* divided by the frame
interval ``dt * write_every``.  ``disp`` is the minimum-image displacement when the
dataset is periodic.  The dataset statistics (``vel_mean``, ``acc_std``, ...) and
the loader's replay integrator both use these functions, so the two can never
disagree.

Periodicity follows LagrangeBench: if *any* axis is periodic, *all* axes are
treated as periodic with box lengths ``bounds[:, 1] - bounds[:, 0]`` (its
``space.periodic(box)``), and positions live in ``[0, L)``.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

__all__ = ["frame_displacement", "frame_velocities", "frame_accelerations", "wrap_into_box"]


def _box_tensor(periodic_box: Sequence[float] | Tensor, like: Tensor) -> Tensor:
    box = torch.as_tensor(periodic_box, dtype=like.dtype, device=like.device)
    if box.ndim != 1 or box.shape[0] != like.shape[-1]:
        raise ValueError(
            f"periodic_box must have length d = {like.shape[-1]}, got shape {tuple(box.shape)}"
        )
    return box


def frame_displacement(x_a: Tensor, x_b: Tensor, periodic_box: Sequence[float] | Tensor | None = None) -> Tensor:
    """Displacement ``x_a - x_b`` [m], minimum image on every axis if ``periodic_box`` is given.

    Uses jax-md's ``space.periodic`` formula ``mod(dx + L/2, L) - L/2``, which maps into
    ``[-L/2, L/2)``; LagrangeBench computes its statistics and inputs with it. This is the
    dataset's convention, kept so that the statistics match LagrangeBench's to the bit; the
    simulation's pairs use ``torchsph.neighbours.domain.Domain.minimum_image`` (half-to-even
    rounding into ``(-L/2, L/2]``, odd-symmetric), which differs at ``|dx| = L/2`` and in rounding.

    Args:
        x_a: Positions [..., d] [m].
        x_b: Positions [..., d] [m], broadcastable with ``x_a``.
        periodic_box: Box lengths [d] [m] of a periodic dataset, or ``None`` for free space.

    Returns:
        Displacements [..., d] [m].
    """
    dx = x_a - x_b
    if periodic_box is None:
        return dx
    box = _box_tensor(periodic_box, dx)
    return torch.remainder(dx + 0.5 * box, box) - 0.5 * box


def wrap_into_box(position: Tensor, periodic_box: Sequence[float] | Tensor | None = None) -> Tensor:
    """jax-md's periodic ``shift`` target: ``mod(x, L)`` into ``[0, L)`` [m]; identity in free space."""
    if periodic_box is None:
        return position
    return torch.remainder(position, _box_tensor(periodic_box, position))


def frame_velocities(position: Tensor, periodic_box: Sequence[float] | Tensor | None = None) -> Tensor:
    """Per-frame velocities ``v_k = disp(x_{k+1}, x_k)`` [m/frame].

    Args:
        position: Trajectory [T, N, d] [m], T >= 2.
        periodic_box: Box lengths [d] [m] if periodic, else ``None``.

    Returns:
        Velocities [T-1, N, d]; entry ``k`` is the velocity *arriving* at frame ``k + 1``.
    """
    if position.ndim != 3 or position.shape[0] < 2:
        raise ValueError(f"position must have shape [T, N, d] with T >= 2, got {tuple(position.shape)}")
    return frame_displacement(position[1:], position[:-1], periodic_box)


def frame_accelerations(position: Tensor, periodic_box: Sequence[float] | Tensor | None = None) -> Tensor:
    """Per-frame accelerations ``a_k = v_{k+1} - v_k`` [m/frame^2].

    This inverts LagrangeBench's semi-implicit Euler in frame units
    (``v' = v + a``, ``x' = x + v'``), so feeding ``a_k`` back reproduces ``x_{k+2}``.

    Args:
        position: Trajectory [T, N, d] [m], T >= 3.
        periodic_box: Box lengths [d] [m] if periodic, else ``None``.

    Returns:
        Accelerations [T-2, N, d]; entry ``k`` takes frames ``k, k+1`` to frame ``k+2``.
    """
    if position.ndim != 3 or position.shape[0] < 3:
        raise ValueError(f"position must have shape [T, N, d] with T >= 3, got {tuple(position.shape)}")
    velocity = frame_velocities(position, periodic_box)
    return velocity[1:] - velocity[:-1]
