"""Where numba keeps its compiled kernels, so that a changed kernel is never run stale.

numba's on-disk cache (`njit(cache=True)`) checks only the source file of the function it
loads. A kernel that calls a kernel of another module (env/kernels.py's step calls
env/pibt_kernels.py's PIBT) keeps the callee's old machine code after that module changes:
on December 25 an edited swap test in pibt_kernels.py went unseen by the env's cached step
until the caches were deleted. So the package points numba at a folder named by the sizes
and modification times of every module that defines a kernel (`KERNEL_MODULES`): a change to
any of them starts a fresh cache (one compile, tens of seconds), and unchanged sources reuse
theirs. A NUMBA_CACHE_DIR set by the user is left as it is.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

KERNEL_MODULES = (
    "env/distance_cache.py",
    "env/distances.py",
    "env/guidance.py",
    "env/kernels.py",
    "env/pibt_kernels.py",
    "policies/lacam_search.py",
    "policies/pibt.py",
    "policies/selection.py",
)
"""The package's modules that define numba kernels (tests/test_numba_cache.py checks the
list against the sources)."""


def cache_dir(package: Path, modules: tuple[str, ...] = KERNEL_MODULES) -> Path:
    """package/__pycache__/numba/<digest of the modules' paths, sizes and mtimes>."""
    digest = hashlib.sha1()
    for rel in modules:
        st = (package / rel).stat()
        digest.update(f"{rel}:{st.st_size}:{st.st_mtime_ns};".encode())
    return package / "__pycache__" / "numba" / digest.hexdigest()[:16]


def configure() -> None:
    """Point numba (this process and the processes it starts) at `cache_dir`, unless
    NUMBA_CACHE_DIR is set. Runs on the package's import, before any kernel is defined."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    try:
        where = cache_dir(Path(__file__).resolve().parent)
    except OSError:  # a module missing (a zipped or partial install): numba's own default
        return
    os.environ["NUMBA_CACHE_DIR"] = str(where)
    numba = sys.modules.get("numba")
    if numba is not None:  # imported before us: its config has read the environment already
        numba.config.CACHE_DIR = str(where)
