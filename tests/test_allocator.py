"""`keep_freed_memory`: large blocks come from the heap instead of fresh mmaps (glibc)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")

# In a fresh interpreter (mallopt settings are per process): how many mmapped blocks a 4 MiB
# malloc adds, read from mallinfo2 (glibc >= 2.33), with and without keep_freed_memory().
PROBE = """
import ctypes, ctypes.util, sys
from poaql_dist.allocator import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "keep" else False
libc = ctypes.CDLL(ctypes.util.find_library("c"))
class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena ordblks smblks hblks hblkhd usmblks "
                                                "fsmblks uordblks fordblks keepcost").split()]
libc.mallinfo2.restype = MallInfo2
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
before = libc.mallinfo2().hblks
block = libc.malloc(4 << 20)
print(applied, libc.mallinfo2().hblks - before)
libc.free(block)
"""


def _probe(mode: str, **env: str) -> tuple[str, int]:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    return out[0], int(out[1])


def test_a_4_mib_block_comes_from_the_heap_once_applied() -> None:
    assert _probe("default") == ("False", 1)  # glibc's default: a fresh mmap
    assert _probe("keep") == ("True", 0)


def test_poaql_malloc_default_leaves_glibc_alone() -> None:
    assert _probe("keep", POAQL_MALLOC="default") == ("False", 1)


def test_it_applies_once_per_process(monkeypatch: pytest.MonkeyPatch) -> None:
    """A later call returns the first answer: the opt-out read afterwards changes nothing."""
    from poaql_dist.allocator import keep_freed_memory

    assert keep_freed_memory() is True  # this process (pytest on glibc) has it applied
    monkeypatch.setenv("POAQL_MALLOC", "default")
    assert keep_freed_memory() is True
