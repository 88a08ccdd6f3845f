"""The one choice between the CPU fast paths and the plain-torch reference path.

The fast paths (``torchsph.backend.cpu``, ``torchsph.backend.csr``) are on by default for CPU tensors;
tensors on any other device always take the reference path (``torchsph.backend.reference``). Two ways
to force the reference path everywhere:

* the environment variable ``TORCHSPH_REFERENCE=1`` (read once, when ``torchsph`` is imported), e.g.
  ``TORCHSPH_REFERENCE=1 python -m pytest`` runs the whole test suite on the reference path;
* ``with torchsph.backend.reference_path(): ...`` (or ``use_fast_paths(False)``) for a block of code,
  in this thread or task only (a ``contextvars.ContextVar``).

This module owns the choice; nothing else keeps a flag.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
from typing import Iterator

from torch import Tensor

__all__ = ["REFERENCE_VARIABLE", "fast_paths", "fast_paths_enabled", "reference_path", "use_fast_paths"]

#: Environment variable that forces the reference path when set to ``1`` (also ``true``, ``yes``, ``on``).
REFERENCE_VARIABLE = "TORCHSPH_REFERENCE"

_FORCED_BY_ENVIRONMENT = os.environ.get(REFERENCE_VARIABLE, "").strip().lower() in ("1", "true", "yes", "on")
_ENABLED: contextvars.ContextVar[bool] = contextvars.ContextVar("torchsph_fast_paths",
                                                                default=not _FORCED_BY_ENVIRONMENT)


def fast_paths_enabled() -> bool:
    """Whether the fast paths may be taken here (not forced off by the environment or a context)."""
    return _ENABLED.get()


def fast_paths(tensor: Tensor) -> bool:
    """Whether an operation on ``tensor`` takes its fast path: enabled, and ``tensor`` on the CPU."""
    return tensor.device.type == "cpu" and _ENABLED.get()


@contextlib.contextmanager
def use_fast_paths(enabled: bool) -> Iterator[None]:
    """Within the block, take the fast paths (``True``, on CPU tensors) or the reference path (``False``)."""
    token = _ENABLED.set(bool(enabled))
    try:
        yield
    finally:
        _ENABLED.reset(token)


def reference_path() -> contextlib.AbstractContextManager[None]:
    """Within the block, every operation takes the plain-torch reference path: ``use_fast_paths(False)``."""
    return use_fast_paths(False)
