"""Two uniform ring buffers (egoistic, altruistic) of compact samples, with pyarrow snapshots.

Storage is preallocated on the first insert from the sample's own shapes and dtypes, so memory
is exactly capacity x bytes-per-sample and never grows.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc

from poaql_dist.learning.samples import AltSamples, EgoSamples, flatten, size, unflatten


class RingBuffer:
    """A ring of samples of one NamedTuple type, uniform sampling."""

    def __init__(self, capacity: int, kind: type) -> None:
        self.capacity = capacity
        self.kind = kind
        self.names: list[str] = []
        self.storage: list[np.ndarray] = []
        self.cursor = 0
        self.size = 0
        self.inserted = 0

    @property
    def bytes_per_sample(self) -> int:
        return sum(a[0].nbytes for a in self.storage) if self.storage else 0

    def _allocate(self, samples: Any) -> None:
        flat = flatten(samples)
        self.names = [k for k, _ in flat]
        self.storage = [np.zeros((self.capacity, *a.shape[1:]), a.dtype) for _, a in flat]

    def add(self, samples: Any) -> None:
        n = size(samples)
        if n == 0:
            return
        if not self.storage:
            self._allocate(samples)
        arrays = [a for _, a in flatten(samples)]
        if n > self.capacity:  # only the newest fit
            arrays = [a[-self.capacity :] for a in arrays]
            self.inserted += n - self.capacity
            n = self.capacity
        idx = (self.cursor + np.arange(n)) % self.capacity
        for store, a in zip(self.storage, arrays, strict=True):
            store[idx] = a
        self.cursor = int((self.cursor + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)
        self.inserted += n

    def sample(self, batch: int, rng: np.random.Generator) -> Any:
        if self.size == 0:
            raise ValueError("cannot sample from an empty buffer")
        idx = rng.integers(0, self.size, batch)
        return unflatten(self.kind, [s[idx] for s in self.storage])

    # ---- snapshots ------------------------------------------------------------------------
    def to_arrow(self) -> pa.Table:
        cols = {}
        for name, store in zip(self.names, self.storage, strict=True):
            a = store[: self.size]
            width = int(np.prod(a.shape[1:])) if a.ndim > 1 else 1
            flat = pa.array(a.reshape(-1))
            cols[name] = pa.FixedSizeListArray.from_arrays(flat, width) if a.ndim > 1 else flat
        meta = {
            "kind": self.kind.__name__,
            "capacity": self.capacity,
            "cursor": self.cursor,
            "size": self.size,
            "inserted": self.inserted,
            "shapes": {n: list(s.shape[1:]) for n, s in zip(self.names, self.storage, strict=True)},
            "dtypes": {n: s.dtype.str for n, s in zip(self.names, self.storage, strict=True)},
        }
        table = pa.table(cols) if cols else pa.table({})
        return table.replace_schema_metadata({"poaql": json.dumps(meta)})

    def load_arrow(self, table: pa.Table) -> None:
        meta = json.loads(table.schema.metadata[b"poaql"])
        if meta["kind"] != self.kind.__name__:
            raise ValueError(f"snapshot holds {meta['kind']}, expected {self.kind.__name__}")
        self.names = list(meta["shapes"])
        self.storage = []
        for name in self.names:
            shape, dtype = tuple(meta["shapes"][name]), np.dtype(meta["dtypes"][name])
            store = np.zeros((self.capacity, *shape), dtype)
            col = table.column(name).combine_chunks()
            values = col.flatten() if shape else col
            data = values.to_numpy(zero_copy_only=False).astype(dtype).reshape(-1, *shape)
            n = min(len(data), self.capacity)
            store[:n] = data[:n]
            self.storage.append(store)
        self.size = min(int(meta["size"]), self.capacity)
        self.cursor = int(meta["cursor"]) % self.capacity
        self.inserted = int(meta["inserted"])


class Replay:
    """The egoistic and altruistic buffers of SPEC section 6 (VDN keeps joint samples in the
    egoistic one; IQL and VDN leave the altruistic one empty)."""

    def __init__(self, capacity: int, seed: int = 0) -> None:
        self.ego = RingBuffer(capacity, EgoSamples)
        self.alt = RingBuffer(capacity, AltSamples)
        self.rng = np.random.default_rng(seed)

    def add(self, ego: EgoSamples | None, alt: AltSamples | None) -> None:
        if ego is not None:
            self.ego.add(ego)
        if alt is not None:
            self.alt.add(alt)

    def sample(self, batch: int) -> tuple[EgoSamples, AltSamples | None]:
        alt = self.alt.sample(batch, self.rng) if self.alt.size else None
        return self.ego.sample(batch, self.rng), alt

    def memory_estimate(self) -> str:
        e, a = self.ego.bytes_per_sample, self.alt.bytes_per_sample
        total = (e + a) * self.ego.capacity
        return (
            f"replay: capacity {self.ego.capacity:,} per buffer, {e} B/egoistic sample, "
            f"{a} B/altruistic sample, {total / 2**20:,.1f} MiB when full"
        )

    def save(self, directory: str | Path) -> None:
        """Write each buffer to `directory/{ego,alt}.arrow` (Arrow IPC), atomically."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        for name, buf in (("ego", self.ego), ("alt", self.alt)):
            tmp = directory / f".{name}.arrow.tmp"
            with pa.OSFile(str(tmp), "wb") as sink:
                table = buf.to_arrow()
                with ipc.new_file(sink, table.schema) as writer:
                    writer.write_table(table)
            os.replace(tmp, directory / f"{name}.arrow")

    def load(self, directory: str | Path) -> None:
        directory = Path(directory)
        for name, buf in (("ego", self.ego), ("alt", self.alt)):
            try:
                with pa.memory_map(str(directory / f"{name}.arrow"), "r") as source:
                    table = ipc.open_file(source).read_all()
            except (OSError, pa.ArrowInvalid) as exc:
                raise ValueError(
                    f"replay snapshot {directory}: cannot read {name}.arrow ({exc})"
                ) from None
            meta = json.loads(table.schema.metadata[b"poaql"])
            if meta["size"]:
                buf.load_arrow(table)
