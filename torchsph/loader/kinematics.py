"""Frame-unit kinematics on loader windows ``[N, L, d]``: target accelerations and their replay.

LagrangeBench (and DeepMind's GNS) work in "dt = 1 per frame": velocity
``v_t = disp(x_t, x_{t-1})`` [m/frame], target acceleration ``a_t = v_{t+1} - v_t``
[m/frame^2], and the learned step integrates with semi-implicit Euler in the same
units,

.. math::

    v_{t+1} = v_t + a_t, \\qquad x_{t+1} = \\mathrm{shift}(x_t, v_{t+1}),

where ``shift`` wraps into ``[0, L)`` when the dataset is periodic (jax-md's
``space.periodic``).  :func:`rollout_accelerations` is that integrator; fed the
finite-difference accelerations of a stored trajectory it reproduces the stored
positions, which is how a model step is checked against the data without a model.

These functions take the loader's particle-major window layout ``[N, L, d]``
(LagrangeBench's ``(N, L, D)`` samples); :mod:`torchsph.datasets.frames` holds the
time-major ``[T, N, d]`` versions they are built on.  Do the replay in float64
(LagrangeBench's preprocessing default): in float32 the round-off of 124 chained
steps reaches ~5e-6 m on the unit-box test fixture, in float64 ~1e-15 m.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from torchsph.datasets.frames import frame_accelerations, frame_displacement, wrap_into_box

__all__ = ["window_accelerations", "target_acceleration", "semi_implicit_euler_frame_step", "rollout_accelerations"]


def _check_window(position: Tensor, min_frames: int, name: str = "position") -> None:
    if position.ndim != 3 or position.shape[1] < min_frames:
        raise ValueError(f"{name} must have shape [N, L, d] with L >= {min_frames}, got {tuple(position.shape)}")


def window_accelerations(position: Tensor, periodic_box: Sequence[float] | Tensor | None = None) -> Tensor:
    """Finite-difference accelerations of a window, ``[N, L, d] -> [N, L-2, d]`` [m/frame^2].

    Entry ``k`` takes frames ``k`` and ``k + 1`` to frame ``k + 2``.
    """
    _check_window(position, 3)
    return frame_accelerations(position.transpose(0, 1), periodic_box).transpose(0, 1)


def target_acceleration(
    position: Tensor,
    input_seq_length: int,
    *,
    unroll: int = 0,
    periodic_box: Sequence[float] | Tensor | None = None,
) -> Tensor:
    """LagrangeBench's training target after ``unroll`` pushforward steps, [N, d] [m/frame^2].

    Uses frames ``[isl - 2 + unroll, isl - 1 + unroll, isl + unroll]`` of a training
    window of ``isl + 1 + extra_seq_length`` frames (``unroll <= extra_seq_length``).
    """
    if input_seq_length < 2:
        raise ValueError(f"input_seq_length must be >= 2, got {input_seq_length}")
    last = input_seq_length + unroll
    if unroll < 0:
        raise ValueError(f"unroll must be >= 0, got {unroll}")
    _check_window(position, last + 1)
    frames = position[:, last - 2 : last + 1]
    return window_accelerations(frames, periodic_box)[:, 0]


def semi_implicit_euler_frame_step(
    position_history: Tensor,
    acceleration: Tensor,
    periodic_box: Sequence[float] | Tensor | None = None,
) -> Tensor:
    """One frame of semi-implicit Euler in frame units, [N, d] [m].

    Args:
        position_history: Past positions [N, L, d] [m], L >= 2; the last two frames
            give the current velocity.
        acceleration: [N, d] [m/frame^2].
        periodic_box: Box lengths [d] [m] if periodic, else ``None``.

    Returns:
        The next positions ``shift(x_t, v_t + a_t)`` [N, d], wrapped into ``[0, L)`` if periodic.
    """
    _check_window(position_history, 2, "position_history")
    if acceleration.shape != (position_history.shape[0], position_history.shape[2]):
        raise ValueError(
            f"acceleration must have shape [N, d] = {(position_history.shape[0], position_history.shape[2])}, "
            f"got {tuple(acceleration.shape)}"
        )
    current = position_history[:, -1]
    velocity = frame_displacement(current, position_history[:, -2], periodic_box) + acceleration
    return wrap_into_box(current + velocity, periodic_box)


def rollout_accelerations(
    position_history: Tensor,
    acceleration: Tensor,
    periodic_box: Sequence[float] | Tensor | None = None,
) -> Tensor:
    """Integrate a sequence of accelerations from a position history, [N, K, d] [m].

    Args:
        position_history: Seed positions [N, L, d] [m], L >= 2 (only the last two matter).
        acceleration: [N, K, d] [m/frame^2]; step ``k`` produces frame ``L + k``.
        periodic_box: Box lengths [d] [m] if periodic, else ``None``.

    Returns:
        The K integrated frames [N, K, d].
    """
    _check_window(position_history, 2, "position_history")
    if acceleration.ndim != 3 or acceleration.shape[0] != position_history.shape[0]:
        raise ValueError(
            f"acceleration must have shape [N, K, d] with N = {position_history.shape[0]}, "
            f"got {tuple(acceleration.shape)}"
        )
    history = position_history[:, -2:]
    frames = []
    for k in range(acceleration.shape[1]):
        nxt = semi_implicit_euler_frame_step(history, acceleration[:, k], periodic_box)
        frames.append(nxt)
        history = torch.stack([history[:, -1], nxt], dim=1)
    if not frames:
        return position_history.new_zeros((position_history.shape[0], 0, position_history.shape[2]))
    return torch.stack(frames, dim=1)
