"""Pair distances: ``|r_ij|`` and its square, summed the one way the search and the lists compare."""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

from torchsph.backend import safe_sqrt

__all__ = ["rowwise_dot", "squared_pair_distance", "safe_sqrt", "pair_distance", "distance_sq_threshold"]


def rowwise_dot(a: Tensor, b: Tensor) -> Tensor:
    """``sum_k a[..., k] b[..., k]`` for ``[..., d]`` inputs -> ``[...]``, summed column by column
    without fused multiply-adds.

    One product of the whole rows, then its columns summed in order (a reduction over a last axis of
    length 2 or 3, or products of single strided columns, cost more on the CPU). The same sums on
    every device.
    """
    products = a * b
    out = products[..., 0]
    for k in range(1, products.shape[-1]):
        out = out + products[..., k]
    return out


def squared_pair_distance(r_ij: Tensor) -> Tensor:
    """``|r_ij|^2`` over the last axis (``[E, d] -> [E]``), summed axis by axis without fused
    multiply-adds (``rowwise_dot(r_ij, r_ij)``; ``find_pairs`` and ``VerletList.within`` compare
    exactly this sum)."""
    return rowwise_dot(r_ij, r_ij)



def pair_distance(r_ij: Tensor) -> Tensor:
    """``|r_ij|`` over the last axis (``[E, d] -> [E]``) with a finite (zero) gradient at ``r_ij = 0``."""
    return safe_sqrt(squared_pair_distance(r_ij))


@functools.lru_cache(maxsize=64)
def distance_sq_threshold(cutoff: float, dtype: torch.dtype) -> Tensor:
    """The largest ``s`` of ``dtype`` with ``sqrt(s) < cutoff``: ``dist_sq <= s`` is ``dist < cutoff`` exactly
    (a 0-d CPU tensor; do not modify it, it is cached).

    The search uses torch's own ``sqrt`` and relies on it being monotone only: so one comparison of
    squared distances decides the documented ``|r_ij| < cutoff`` without a square root per candidate.
    It need not be correctly rounded, and on this project's CPU build (torch 2.13, AVX2) it is not:
    one ulp off for 17 % of float32 and 1.4 % of float64 values (numpy's ``sqrt`` is exact), yet
    monotone over every float32 in ``[1, 4)``.
    """
    c = torch.tensor(cutoff, dtype=dtype, device="cpu")  # 0-d: it meets tensors of any device
    s = c * c
    down, up = torch.tensor(-math.inf, dtype=dtype, device="cpu"), torch.tensor(math.inf, dtype=dtype, device="cpu")
    while bool(torch.sqrt(s) >= c):
        s = torch.nextafter(s, down)
    while bool(torch.sqrt(torch.nextafter(s, up)) < c):
        s = torch.nextafter(s, up)
    return s

