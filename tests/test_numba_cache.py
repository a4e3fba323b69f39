"""The numba cache folder follows the kernel sources (poaql_dist/numba_cache.py)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

import poaql_dist
from poaql_dist import numba_cache

PACKAGE = Path(poaql_dist.__file__).resolve().parent


def _in_folders(module: str) -> bool:
    return module.split(".")[0] in numba_cache.KERNEL_FOLDERS


def test_every_kernel_and_what_its_module_imports_is_in_the_hashed_folders():
    kernels = [
        p for p in PACKAGE.rglob("*.py")
        if re.search(r"^\s*@(numba\.)?njit", p.read_text(), re.MULTILINE)
    ]  # fmt: skip
    assert kernels
    for path in kernels:
        rel = path.relative_to(PACKAGE)
        assert _in_folders(".".join(rel.with_suffix("").parts)), rel
        imported = re.findall(r"^\s*from poaql_dist\.([\w.]+) import", path.read_text(), re.M)
        assert all(map(_in_folders, imported)), (rel, imported)


def test_a_changed_module_gets_a_fresh_cache(tmp_path):
    (tmp_path / "env").mkdir()
    (tmp_path / "env" / "a.py").write_text("x = 1\n")
    (tmp_path / "other.py").write_text("y = 1\n")
    first = numba_cache.cache_dir(tmp_path, ("env",))
    assert first == numba_cache.cache_dir(tmp_path, ("env",))
    assert first.parent == tmp_path / "__pycache__" / "numba"
    (tmp_path / "other.py").write_text("y = 2\n")  # outside the folders: the same cache
    assert numba_cache.cache_dir(tmp_path, ("env",)) == first
    st = (tmp_path / "env" / "a.py").stat()
    os.utime(tmp_path / "env" / "a.py", ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert numba_cache.cache_dir(tmp_path, ("env",)) != first


def test_the_users_folder_is_kept_and_an_inherited_one_of_ours_recomputed(monkeypatch):
    ours = str(numba_cache.cache_dir(PACKAGE))
    monkeypatch.setenv("NUMBA_CACHE_DIR", "/somewhere/of/theirs")
    monkeypatch.delenv(numba_cache.OURS, raising=False)
    numba_cache.configure()
    assert os.environ["NUMBA_CACHE_DIR"] == "/somewhere/of/theirs"
    # Set by an older process of ours (another digest): this process recomputes it.
    monkeypatch.setenv("NUMBA_CACHE_DIR", "/old/digest")
    monkeypatch.setenv(numba_cache.OURS, "/old/digest")
    numba_cache.configure()
    assert os.environ["NUMBA_CACHE_DIR"] == os.environ[numba_cache.OURS] == ours


def test_the_package_points_numba_at_it():
    import numba

    if os.environ.get(numba_cache.OURS) != os.environ.get("NUMBA_CACHE_DIR"):
        pytest.skip("NUMBA_CACHE_DIR is the user's own")
    assert numba.config.CACHE_DIR == str(numba_cache.cache_dir(PACKAGE))
