"""Atomic file replacement, as :mod:`torchsph.trajectory.atomic` (the same module).

The helper lives in ``torchsph.trajectory`` so that the loop checkpoint below ``io`` commits its
file the same way; this name stays for the writers and tools that import it from ``io``.
"""

import sys

from torchsph.trajectory import atomic as _atomic

sys.modules[__name__] = _atomic
