"""retain_freed_memory: freed large blocks are reused instead of faulted in again (torchsph.backend.memory)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from torchsph.backend import retain_freed_memory

# Fill a 64 MiB tensor five times; print the page faults of fills 2-5. glibc serves a block that
# large with a fresh mmap each time (above its 32 MiB ceiling for the dynamic threshold), so by
# default every fill faults in all 16 384 of its 4 KiB pages again (measured here: 16 384 each).
# Retained, the heap keeps freed blocks. One later fill may still land on fresh heap: torch
# allocates with posix_memalign, whose padded request sometimes does not fit the freed chunk. The
# heap then holds two blocks, and every later fill reuses one of them.
_SCRIPT = """
import resource, sys, torch
from torchsph.backend import retain_freed_memory
if sys.argv[1] == "retain":
    assert retain_freed_memory()
later = 0
for fill in range(5):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    block = torch.empty(64 << 20, dtype=torch.uint8)
    block.fill_(1)
    del block
    if fill:
        later += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(later)
"""


def _later_fill_faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc only")
def test_retained_memory_is_reused_without_page_faults():
    if not retain_freed_memory():
        pytest.skip("not glibc")
    pages = (64 << 20) // 4096
    # four later fills: 4 x 16 384 faults by default; retained, at most one block's worth of fresh pages
    assert _later_fill_faults("retain") < pages + pages // 20


def test_it_is_harmless_to_call_again():
    assert retain_freed_memory() == retain_freed_memory()
