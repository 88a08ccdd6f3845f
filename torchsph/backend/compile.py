"""``torch.compile`` internals the compiled step needs, behind one public-looking name."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["mark_dynamic"]


def mark_dynamic(tensor: Tensor, dim: int) -> None:
    """Tell ``torch.compile`` that ``tensor``'s size along ``dim`` varies between calls (one graph
    for every size): ``torch._dynamo.mark_dynamic``, the documented way, though under a private module."""
    torch._dynamo.mark_dynamic(tensor, dim)
