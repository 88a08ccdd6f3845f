"""The one choice between the CPU fast paths and the plain-torch reference path.

The fast paths (``torchsph.backend.cpu``, ``torchsph.backend.csr``) are on by default for CPU tensors;
tensors on any other device always take the reference path (``torchsph.backend.reference``). Two ways
to force the reference path everywhere:

* the environment variable ``TORCHSPH_REFERENCE=1`` (read once, when ``torchsph`` is imported), e.g.
  ``TORCHSPH_REFERENCE=1 python -m pytest`` runs the whole test suite on the reference path;
* ``with torchsph.backend.reference_path(): ...`` (or ``use_fast_paths(False)``) for a block of code
  (process-wide while the block runs; ``torch.compile`` guards on the choice, so a compiled step
  traced on one path is traced again on the other).

This module owns the choice (one attribute of one object, which ``torch.compile`` can read where a
``ContextVar`` would break its graph); nothing else keeps a flag.
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

from torch import Tensor

__all__ = ["REFERENCE_VARIABLE", "fast_paths", "fast_paths_enabled", "reference_path", "use_fast_paths"]

#: Environment variable that forces the reference path when set to ``1`` (also ``true``, ``yes``, ``on``).
REFERENCE_VARIABLE = "TORCHSPH_REFERENCE"

_FORCED_BY_ENVIRONMENT = os.environ.get(REFERENCE_VARIABLE, "").strip().lower() in ("1", "true", "yes", "on")


class _Choice:
    """The one record of the choice: ``fast`` is whether the fast paths may be taken."""

    def __init__(self, fast: bool) -> None:
        self.fast = fast


_CHOICE = _Choice(not _FORCED_BY_ENVIRONMENT)


def fast_paths_enabled() -> bool:
    """Whether the fast paths may be taken here (not forced off by the environment or a context)."""
    return _CHOICE.fast


def fast_paths(tensor: Tensor) -> bool:
    """Whether an operation on ``tensor`` takes its fast path: enabled, and ``tensor`` on the CPU."""
    return _CHOICE.fast and tensor.is_cpu


@contextlib.contextmanager
def use_fast_paths(enabled: bool) -> Iterator[None]:
    """Within the block, take the fast paths (``True``, on CPU tensors) or the reference path (``False``)."""
    before, _CHOICE.fast = _CHOICE.fast, bool(enabled)
    try:
        yield
    finally:
        _CHOICE.fast = before


def reference_path() -> contextlib.AbstractContextManager[None]:
    """Within the block, every operation takes the plain-torch reference path: ``use_fast_paths(False)``."""
    return use_fast_paths(False)
