"""The numba cache folder follows the kernel modules (poaql_dist/numba_cache.py)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import poaql_dist
from poaql_dist import numba_cache

PACKAGE = Path(poaql_dist.__file__).resolve().parent


def test_every_module_that_defines_a_kernel_is_listed():
    defining = sorted(
        str(p.relative_to(PACKAGE))
        for p in PACKAGE.rglob("*.py")
        if re.search(r"^\s*@(numba\.)?njit", p.read_text(), re.MULTILINE)
    )
    assert defining == sorted(numba_cache.KERNEL_MODULES)


def test_a_changed_kernel_module_gets_a_fresh_cache(tmp_path):
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "b.py").write_text("y = 1\n")
    first = numba_cache.cache_dir(tmp_path, ("a.py", "b.py"))
    assert first == numba_cache.cache_dir(tmp_path, ("a.py", "b.py"))
    assert first.parent == tmp_path / "__pycache__" / "numba"
    st = (tmp_path / "b.py").stat()
    os.utime(tmp_path / "b.py", ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert numba_cache.cache_dir(tmp_path, ("a.py", "b.py")) != first


def test_the_package_points_numba_at_it():
    import numba

    if os.environ.get("NUMBA_CACHE_DIR") != str(numba_cache.cache_dir(PACKAGE)):
        # A NUMBA_CACHE_DIR of the user's own is left as it is.
        assert numba.config.CACHE_DIR == os.environ["NUMBA_CACHE_DIR"]
        return
    assert numba.config.CACHE_DIR == str(numba_cache.cache_dir(PACKAGE))
