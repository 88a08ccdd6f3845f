"""Process memory: keep freed memory for reuse, so that a step's large temporaries cost no page faults.

Every SPH step allocates pair-sized temporaries (``[E]`` and ``[E, d]``, 80 MB each at 10⁶ particles
in float32) and frees them before the next step. glibc's ``malloc`` serves blocks that large with
fresh ``mmap`` s and returns them to the kernel on ``free``, so every step faults all of its memory
in again, page by page, and the kernel zeroes each page. ``retain_freed_memory`` makes ``malloc``
keep what it frees and hand it out again.

It changes the whole process (every later allocation, torch's and everyone else's); the process's
resident memory then stays at its peak, and the peak grows as the heap fragments. So torchsph never
calls it on a user's behalf from library code: the ``torchsph`` command line (a process of its own)
and the dataset generator's worker processes (torchsph's own) call it; a script or notebook may call
it once at start-up.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["retain_freed_memory"]

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_MAX = -4
_TOP_PAD_BYTES = 64 << 20


def retain_freed_memory() -> bool:
    """Have glibc's ``malloc`` keep freed memory in the process for reuse; ``True`` where it did.

    Sets ``M_MMAP_MAX = 0`` (large blocks come from the heap, not from fresh mappings),
    ``M_TRIM_THRESHOLD = -1`` (freed memory is never returned to the kernel) and a 64 MiB
    ``M_TOP_PAD`` (the heap grows in big steps). Where the C library is not glibc (macOS, Windows,
    musl) nothing changes and the result is ``False``. Calling it again is harmless.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return False
    if not hasattr(libc, "gnu_get_libc_version"):  # not glibc: musl's mallopt is a no-op stub
        return False
    mallopt = libc.mallopt
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in
               ((_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, -1), (_M_TOP_PAD, _TOP_PAD_BYTES)))
