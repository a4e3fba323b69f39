"""Training metrics as rows in `metrics.parquet` (pyarrow), rewritten atomically on every
flush (`storage.write_parquet`) so a crash loses at most the rows since the last flush."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from poaql_dist.storage import write_parquet


class MetricsWriter:
    def __init__(self, path: str | Path, resume: bool = False) -> None:
        self.path = Path(path)
        self.rows: list[dict[str, Any]] = []
        if resume and self.path.is_file():
            self.rows = pq.read_table(self.path).to_pylist()

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(
            {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}
        )

    def flush(self) -> None:
        if not self.rows:
            return
        columns: dict[str, None] = {}
        for row in self.rows:
            columns.update(dict.fromkeys(row))
        table = pa.Table.from_pylist([{c: r.get(c) for c in columns} for r in self.rows])
        write_parquet(table, self.path)
