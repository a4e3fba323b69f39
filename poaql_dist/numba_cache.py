"""Where numba keeps its compiled kernels, so that an edited kernel is not run from a stale
cache.

numba's on-disk cache (`njit(cache=True)`) checks only the source file of the function it
loads. A kernel that calls a kernel of another module (env/kernels.py's step calls
env/pibt_kernels.py's PIBT), or reads a constant of another module (env/rules.py's
statuses, which numba compiles in as values), keeps the old code or value after that
module changes: on December 25 an edited swap test in pibt_kernels.py went unseen by the
env's cached step until the caches were deleted. So the package points numba at a folder
named by the paths, sizes and modification times of every module under `KERNEL_FOLDERS`,
where every kernel and every module a kernel module imports from the package live
(tests/test_numba_cache.py checks both): a change to any of them starts a fresh cache (one
compile, tens of seconds), and unchanged sources reuse theirs. Old folders are not pruned
(`rm -rf poaql_dist/__pycache__/numba` clears them).

A NUMBA_CACHE_DIR of the user's own is left as it is. One this module set is recomputed in
each process (it is marked by OURS), so a process started by an older one after an edit
does not inherit the old folder. Where the folder cannot be written (a read-only install),
numba falls back to its own per-user cache and the check above is lost.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

KERNEL_FOLDERS = ("env", "policies")
"""The package's folders whose modules define numba kernels or the constants they read."""
OURS = "POAQL_DIST_NUMBA_CACHE_DIR"
"""Set beside NUMBA_CACHE_DIR when this module chose it."""


def cache_dir(package: Path, folders: tuple[str, ...] = KERNEL_FOLDERS) -> Path:
    """package/__pycache__/numba/<digest of the folders' modules: paths, sizes, mtimes>."""
    digest = hashlib.sha1()
    for folder in folders:
        for path in sorted((package / folder).rglob("*.py")):
            st = path.stat()
            rel = path.relative_to(package).as_posix()
            digest.update(f"{rel}:{st.st_size}:{st.st_mtime_ns};".encode())
    return package / "__pycache__" / "numba" / digest.hexdigest()[:16]


def configure() -> None:
    """Point numba (this process and the processes it starts) at `cache_dir`, unless the
    user set NUMBA_CACHE_DIR. Runs on the package's import, before any kernel is defined."""
    preset = os.environ.get("NUMBA_CACHE_DIR")
    if preset and os.environ.get(OURS) != preset:
        return
    try:
        where = str(cache_dir(Path(__file__).resolve().parent))
    except OSError:  # a module missing (a zipped or partial install): numba's own default
        return
    os.environ["NUMBA_CACHE_DIR"] = os.environ[OURS] = where
    numba = sys.modules.get("numba")
    if numba is not None:  # imported before us: its config has read the environment already
        numba.config.CACHE_DIR = where
