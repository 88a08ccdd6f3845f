"""Whether autograd may differentiate through a tensor: the test that decides the CPU shortcuts
past ``torch.autograd.Function.apply`` and the derivative-free square root."""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd import forward_ad

__all__ = ["tracks_derivatives"]

# torch.func's wrapper test is not public API; without it every tensor counts as possibly wrapped.
_is_functorch_wrapped = getattr(getattr(torch._C, "_functorch", None), "is_functorch_wrapped_tensor",
                                lambda tensor: True)


def tracks_derivatives(tensor: Tensor) -> bool:
    """Whether any autograd mode may differentiate through ``tensor``: reverse mode, a forward-mode
    dual, a ``torch.func`` transform, or a graph being traced by ``torch.compile``."""
    return (tensor.requires_grad or torch.compiler.is_compiling() or _is_functorch_wrapped(tensor)
            or forward_ad.unpack_dual(tensor).tangent is not None)
