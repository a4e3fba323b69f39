"""Two uniform ring buffers (egoistic, altruistic) of compact samples, with pyarrow snapshots.

Storage is preallocated on the first insert from the sample's own shapes and dtypes, so memory
is exactly capacity x bytes-per-sample and never grows. A snapshot records its arrays' names,
shapes and dtypes; one whose arrays are not those of today's sample type (written before
`goal_dist` joined the agent records, say) is refused on load with a `SnapshotLayoutError`.
"""

from __future__ import annotations

import json
import os
import sys
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc

from poaql_dist.errors import UserError
from poaql_dist.learning.samples import AltSamples, EgoSamples, flatten, size, unflatten
from poaql_dist.policies.features import AgentRecord
from poaql_dist.storage import fsync_dir, fsync_file


class SnapshotLayoutError(UserError, ValueError):
    """A snapshot whose arrays are not those of the current sample layout (an older version
    of the code wrote it): nothing to resume from; a one-line user error."""


def array_names(kind: type) -> list[str]:
    """The flattened array names of a sample type (`flatten`'s, without a sample at hand)."""
    most = len(kind._fields) * len(AgentRecord._fields)  # type: ignore[attr-defined]
    return [name for name, _ in flatten(unflatten(kind, [np.empty(0)] * most))]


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
        # Slots cursor .. cursor + n - 1 modulo capacity: at most two slice writes, the one
        # copy a sample makes in a shard (a decoded chunk's arrays are views of the message).
        first = min(n, self.capacity - self.cursor)
        for store, a in zip(self.storage, arrays, strict=True):
            store[self.cursor : self.cursor + first] = a[:first]
            if first < n:  # wrapped past the end
                store[: n - first] = a[first:]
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
        names, expected = list(meta["shapes"]), array_names(self.kind)
        if names != expected:
            missing = [n for n in expected if n not in names]
            extra = [n for n in names if n not in expected]
            parts = [f"{word} {', '.join(ns)}" for word, ns in
                     (("lacks", missing), ("has unknown", extra)) if ns]  # fmt: skip
            what = "; ".join(parts) or "holds its arrays in another order"
            raise SnapshotLayoutError(
                f"{self.kind.__name__} {what}: another version's sample layout, which this "
                "one cannot resume (move the run's replay/ folder away to resume the "
                "checkpoint with an empty replay)"
            )
        self.names = names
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
    """The egoistic and altruistic buffers of docs/semantics.md §6 (VDN keeps joint samples in the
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

    # ---- snapshots: a pair of Arrow IPC files that a kill at any moment leaves loadable ----
    # Each file carries its snapshot's id. `save` writes and fsyncs the new pair under temporary
    # names, keeps the current pair as {ego,alt}.prev.arrow while it renames the new one into
    # place, and drops the old pair last; `load` takes the first pair whose ids agree, so a kill
    # between the two renames never pairs a new ego with an old alt.
    PAIRS = (
        ("ego.arrow", "alt.arrow"),
        ("ego.prev.arrow", "alt.arrow"),  # killed between moving ego and alt aside
        ("ego.prev.arrow", "alt.prev.arrow"),  # killed before both new files were in place
        ("ego.arrow", "alt.prev.arrow"),
    )

    @staticmethod
    def has_snapshot(directory: str | Path) -> bool:
        """Whether `directory` holds a snapshot (or what is left of one) to `load`."""
        d = Path(directory)
        return any((d / e).is_file() for e, _ in Replay.PAIRS)

    @staticmethod
    def check_layout(directory: str | Path) -> None:
        """Raise `SnapshotLayoutError` if a snapshot file in `directory` holds another
        version's sample layout, reading only the files' schemas (no samples): what a driver
        checks before it starts replay actors that would otherwise fail, and be restarted,
        inside Ray. Unreadable files are left to `load` (torn writes fall back there)."""
        d = Path(directory)
        kinds = {"ego": EgoSamples, "alt": AltSamples}
        for path in sorted(d.glob("*.arrow")):
            kind = kinds.get(path.name.split(".")[0])
            if kind is None:
                continue
            try:
                with pa.memory_map(str(path), "r") as source:
                    schema = ipc.open_file(source).schema
                meta = json.loads((schema.metadata or {})[b"poaql"])
            except (OSError, pa.ArrowInvalid, KeyError, ValueError):
                continue
            names, expected = list(meta.get("shapes", {})), array_names(kind)
            if meta.get("size") and names != expected:
                missing = [n for n in expected if n not in names]
                raise SnapshotLayoutError(
                    f"replay snapshot {d}: {path.name} holds another version's sample layout"
                    + (f" (lacks {', '.join(missing)})" if missing else "")
                    + ", which this one cannot resume (move the run's replay/ folder away to "
                    "resume the checkpoint with an empty replay)"
                )

    def save(self, directory: str | Path) -> None:
        """Write both buffers to `directory/{ego,alt}.arrow` (Arrow IPC), torn-write safe."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        snapshot = uuid.uuid4().hex
        names = ("ego", "alt")
        for name, buf in zip(names, (self.ego, self.alt), strict=True):
            tmp = directory / f".{name}.arrow.tmp"
            table = buf.to_arrow()
            meta = dict(table.schema.metadata or {})
            meta[_SNAPSHOT_KEY] = snapshot.encode()
            table = table.replace_schema_metadata(meta)
            with pa.OSFile(str(tmp), "wb") as sink:
                with ipc.new_file(sink, table.schema) as writer:
                    writer.write_table(table)
            fsync_file(tmp)
        # Move the pair `load` would take now aside as the fallback, dropping what is not part
        # of it (a mixed pair an interrupted save left); each step keeps one pair loadable.
        keep = self._loadable_pair(directory)
        for n in names:
            if f"{n}.arrow" not in keep:
                (directory / f"{n}.arrow").unlink(missing_ok=True)
        for n in names:  # ego first: in between, (ego.prev, alt) is the loadable pair
            if f"{n}.arrow" in keep:
                os.replace(directory / f"{n}.arrow", directory / f"{n}.prev.arrow")
        fsync_dir(directory)
        for n in names:  # in between, the .prev pair is the loadable one
            os.replace(directory / f".{n}.arrow.tmp", directory / f"{n}.arrow")
        fsync_dir(directory)
        for n in names:
            (directory / f"{n}.prev.arrow").unlink(missing_ok=True)
        fsync_dir(directory)

    @classmethod
    def _loadable_pair(cls, directory: Path) -> tuple[str, ...]:
        """The file names of the first pair whose snapshot ids agree (by their schemas only)."""
        ids = {n: _snapshot_id(directory / n) for pair in cls.PAIRS for n in pair}
        for pair in cls.PAIRS:
            a, b = (ids[n] for n in pair)
            if a == b and a not in (_MISSING, _UNREADABLE):
                return pair
        return ()

    def load(self, directory: str | Path) -> None:
        """Load the newest complete pair of `save` (or of the single-pair snapshots written
        before snapshot ids existed)."""
        directory = Path(directory)
        errors: list[str] = []
        for k, (ego_name, alt_name) in enumerate(self.PAIRS):
            if not ((directory / ego_name).is_file() and (directory / alt_name).is_file()):
                if k == 0:
                    missing = ego_name if not (directory / ego_name).is_file() else alt_name
                    errors.append(f"cannot read {missing} (missing)")
                continue
            try:
                tables = [_read_table(directory / n) for n in (ego_name, alt_name)]
            except ValueError as exc:
                errors.append(str(exc))
                continue
            ids = [(t.schema.metadata or {}).get(_SNAPSHOT_KEY) for t in tables]
            if ids[0] != ids[1]:
                errors.append(f"{ego_name} and {alt_name} belong to different snapshots")
                continue
            ego, alt = (
                RingBuffer(self.ego.capacity, EgoSamples),
                RingBuffer(self.alt.capacity, AltSamples),
            )
            for buf, table in ((ego, tables[0]), (alt, tables[1])):
                meta = json.loads(table.schema.metadata[b"poaql"])
                if meta["size"]:
                    try:
                        buf.load_arrow(table)
                    except SnapshotLayoutError as exc:  # not a torn write: no fallback
                        raise SnapshotLayoutError(f"replay snapshot {directory}: {exc}") from None
            self.ego, self.alt = ego, alt
            if k:
                print(f"warning: replay snapshot {directory}: {errors[0]}; loaded the previous "
                      f"snapshot ({ego_name}, {alt_name})", file=sys.stderr)  # fmt: skip
            return
        raise ValueError(f"replay snapshot {directory}: {errors[0]}")


_SNAPSHOT_KEY = b"poaql_snapshot"
_MISSING, _UNREADABLE = b"<missing>", b"<unreadable>"


def _read_table(path: Path) -> pa.Table:
    try:
        with pa.memory_map(str(path), "r") as source:
            return ipc.open_file(source).read_all()
    except (OSError, pa.ArrowInvalid) as exc:
        raise ValueError(f"cannot read {path.name} ({exc})") from None


def _snapshot_id(path: Path) -> bytes | None:
    """The snapshot id in a file's schema (None for files written before ids existed)."""
    if not path.is_file():
        return _MISSING
    try:
        with pa.memory_map(str(path), "r") as source:
            meta = ipc.open_file(source).schema.metadata or {}
    except (OSError, pa.ArrowInvalid):
        return _UNREADABLE
    return meta.get(_SNAPSHOT_KEY)
