"""Keep freed tensor memory in the process instead of handing it back to the kernel (glibc).

Why (issue 23, docs/scaling.md): torch's CPU tensors come straight from malloc, with no
caching allocator in between. glibc serves a block above its mmap threshold (128 KiB at first,
adjusted upwards as such blocks are freed, to at most 32 MiB) with a fresh mmap, and gives
freed memory at the heap's top back once more than the trim threshold lies there. An update
at batch 256 allocates and frees activations of 1-3 MiB hundreds of times, so many of its
tensors arrive as fresh pages that the kernel must fault in and zero: with a training on the
other core, a 16-channel 3 x 3 convolution over 512 views took 2.6x as long as with the pages
kept, the whole view encoder 3.5x, a learner update at batch 256 1.35x (1.07x on an idle
machine). Both thresholds raised once per process make those pages stay: the process's
resident memory becomes its high-water mark (the learner's is its steady state), in exchange
for time.

Linux with glibc only; elsewhere (macOS, musl) nothing changes. `POAQL_MALLOC=default` in the
environment leaves glibc's defaults in place (to compare, or where memory is tighter than time).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

# mallopt(3) parameter numbers (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 32 << 20
"""Blocks below this come from the heap; 32 MiB is the largest glibc accepts."""
TRIM_THRESHOLD = 512 << 20
"""Free memory at the heap's top that stays in the process before glibc trims it."""

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds in this process (once; later calls return the
    first answer). True when both were set."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if not sys.platform.startswith("linux") or os.environ.get("POAQL_MALLOC") == "default":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _applied = (
        mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
        and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    )
    return _applied
