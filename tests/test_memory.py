"""retain_freed_memory: freed large blocks are reused instead of faulted in again (torchsph.memory)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from torchsph.memory import retain_freed_memory

# Fill a 64 MiB tensor twice; print the page faults of the second fill. glibc serves a block that
# large with a fresh mmap each time (above its 32 MiB ceiling for the dynamic threshold), so by
# default every fill faults in all 16 384 of its 4 KiB pages again (measured here: 16 384).
_SCRIPT = """
import resource, sys, torch
from torchsph.memory import retain_freed_memory
if sys.argv[1] == "retain":
    assert retain_freed_memory()
for _ in range(2):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    block = torch.empty(64 << 20, dtype=torch.uint8)
    block.fill_(1)
    del block
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(faults)
"""


def _second_fill_faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc only")
def test_retained_memory_is_reused_without_page_faults():
    if not retain_freed_memory():
        pytest.skip("not glibc")
    pages = (64 << 20) // 4096
    assert _second_fill_faults("retain") < pages // 20  # reused: at most a few stray pages


def test_it_is_harmless_to_call_again():
    assert retain_freed_memory() == retain_freed_memory()
