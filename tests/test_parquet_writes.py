"""Every parquet file of the package is written by `storage.write_parquet`: into a temporary
file in the same folder, fsynced, renamed over the old one. A failure mid-write leaves the
previous file as it was."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from poaql_dist.runtime.metrics import MetricsWriter
from poaql_dist.storage import write_parquet

PACKAGE = Path(__file__).resolve().parents[1] / "poaql_dist"


def _table(k: int) -> pa.Table:
    return pa.Table.from_pylist([{"env_steps": k, "loss": 0.5 * k}])


def _crash_mid_write(table: Any, where: Any, **options: Any) -> None:
    """A pq.write_table that writes half a file, then fails (a full disk)."""
    with open(where, "wb") as f:
        f.write(b"PAR1 half a file")
    raise OSError("disk full")


def test_write_replaces_the_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "episodes.parquet"
    assert write_parquet(_table(1), path) == path
    write_parquet(_table(2), path, compression="zstd")
    assert pq.read_table(path).to_pylist() == [{"env_steps": 2, "loss": 1.0}]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episodes.parquet"]


@pytest.mark.parametrize("fails", ["write", "fsync", "replace"])
def test_a_failure_mid_write_leaves_the_previous_file_intact(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fails: str
) -> None:
    path = tmp_path / "metrics.parquet"
    write_parquet(_table(1), path)
    before = path.read_bytes()

    def fail(*args: Any, **kwargs: Any) -> None:
        raise OSError("disk full")

    if fails == "write":
        monkeypatch.setattr(pq, "write_table", _crash_mid_write)
    elif fails == "fsync":
        monkeypatch.setattr(os, "fsync", fail)
    else:
        monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_parquet(_table(2), path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert pq.read_table(path).to_pylist() == [{"env_steps": 1, "loss": 0.5}]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.parquet"]  # no .tmp left


def test_a_failed_first_write_leaves_no_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(pq, "write_table", _crash_mid_write)
    with pytest.raises(OSError, match="disk full"):
        write_parquet(_table(1), tmp_path / "rss.parquet")
    assert list(tmp_path.iterdir()) == []


def test_a_failed_metrics_flush_keeps_the_rows_of_the_last_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "metrics.parquet"
    metrics = MetricsWriter(path)
    metrics.add({"env_steps": 100, "loss": 1.0})
    metrics.flush()
    metrics.add({"env_steps": 200, "loss": 0.5})
    monkeypatch.setattr(pq, "write_table", _crash_mid_write)
    with pytest.raises(OSError, match="disk full"):
        metrics.flush()
    monkeypatch.undo()
    assert pq.read_table(path).to_pylist() == [{"env_steps": 100, "loss": 1.0}]
    metrics.flush()
    assert [r["env_steps"] for r in pq.read_table(path).to_pylist()] == [100, 200]


def test_no_module_writes_parquet_but_storage() -> None:
    """`pq.write_table` (or a ParquetWriter) appears in storage.py only."""
    writes = re.compile(r"\b(pq|parquet)\.write_table\(|ParquetWriter\b|\.to_parquet\(")
    found = [
        f"{path.relative_to(PACKAGE)}:{n}"
        for path in sorted(PACKAGE.rglob("*.py"))
        if path.name != "storage.py"
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if writes.search(line)
    ]
    assert found == [], "write parquet files with poaql_dist.storage.write_parquet"
