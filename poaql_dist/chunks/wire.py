"""The versioned msgpack format in which rollout chunks travel to the replay.

A message is a msgpack map:
    {"schema": 3, "kind": "chunk",
     "meta": {"env_steps", "policy_version", "worker", "act_seconds", "episodes": [...]},
     "ego": {"count": S, "arrays": [[name, dtype, shape, bytes], ...]} | None,
     "alt": {...} | None}
Arrays are raw little-endian bytes with their dtype string and shape; an agent record's arrays
are the fields of `env.observation_spec.RECORD`, in its order, so a change to that table is a
change of layout and needs a new schema version (tests/test_wire.py holds today's layout
written out). `decode_chunk` checks everything against the layout the config implies (names,
dtypes, trailing shapes, a common sample count, byte lengths), then every value against what
the env can produce (`validation.py`), and raises `WireError` on any defect, so a malformed,
truncated, forged or wrong-version message can be counted and dropped without touching the
replay. msgpack decodes under explicit size limits derived from the config, so a forged length
cannot allocate more than the largest legal array. A decoded chunk's arrays are read-only views
of the bytes msgpack decoded (no copy): the replay's ring write (`RingBuffer.add`) is the one
copy a sample makes in a shard.

Schema versions (a message of any other version is rejected with reason `schema`):
    1: the first layout (agent records of view, obstacle and action history, goal offset,
       status, position, valid mask);
    2: every agent record also carries `goal_dist` (int16 [..., 5]), the BFS distances to the
       agent's goal from its 4 neighbour cells and its own (`env.observation_spec`);
    3: every episode's statistics also carry `agents`, the episode's agent count (a source's
       `agents` range leaves the env's slots above it empty; docs/env.md, "Agent slots"), and
       `tasks`, the tasks completed (one per complete agent, or many under env.tasks =
       lifelong).
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import msgpack
import numpy as np

from poaql_dist.chunks import validation
from poaql_dist.config import Config
from poaql_dist.env import observation_spec
from poaql_dist.env.batched import EpisodeStats
from poaql_dist.learning.rollout import Chunk
from poaql_dist.learning.samples import AltSamples, EgoSamples, flatten, unflatten

SCHEMA_VERSION = 3


class WireError(ValueError):
    """A message that is not a valid chunk of this schema and config.

    reason: a short code from a fixed vocabulary (`size`, `msgpack`, `schema`, `layout`,
    `meta`, `episodes`, `count`, or the name of a value rule of `validation.py`), for
    per-reason counters; worker: the sender's id when its metadata could be read, else None.
    """

    def __init__(self, reason: str, detail: str = "", worker: int | None = None) -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail
        self.worker = worker


def expected_layout(cfg: Config, kind: str) -> list[tuple[str, str, tuple[int, ...]]]:
    """(name, dtype, trailing shape) of every flattened array of a sample kind: its agent
    records as the observation spec lays them out, and the sample's own arrays."""
    lead = cfg.train.descriptor.wire_lead(cfg.env.num_agents)

    def rec(prefix: str, lead_: tuple[int, ...]) -> list[tuple[str, str, tuple[int, ...]]]:
        return [(f"{prefix}.{n}", d, s) for n, d, s in observation_spec.layout(cfg.env, lead_)]

    if kind == "ego":
        return [
            *rec("obs", lead),
            ("action", "|i1", lead),
            ("ret", "<f4", ()),
            ("discount", "<f4", ()),
            *rec("next_obs", lead),
            ("next_action", "|i1", lead),
        ]
    return [
        *rec("obs", ()),
        ("relative", "<i2", (2,)),
        ("action", "|i1", ()),
        ("ret", "<f4", ()),
        ("discount", "<f4", ()),
        *rec("next_obs", ()),
        ("next_relative", "<i2", (2,)),
        ("observed", "|b1", ()),
        ("next_action", "|i1", ()),
    ]


def _pack_samples(samples: Any) -> dict[str, Any] | None:
    if samples is None:
        return None
    arrays = []
    for name, a in flatten(samples):
        a = np.ascontiguousarray(a)
        # msgpack packs a buffer as bin, the same bytes as `a.tobytes()` without copying first
        arrays.append([name, a.dtype.str, list(a.shape), a.data])
    return {"count": int(samples.ret.shape[0]), "arrays": arrays}


def encode_chunk(chunk: Chunk) -> bytes:
    message = {
        "schema": SCHEMA_VERSION,
        "kind": "chunk",
        "meta": {
            "env_steps": chunk.env_steps,
            "policy_version": chunk.policy_version,
            "worker": chunk.worker,
            "act_seconds": chunk.act_seconds,
            "episodes": [asdict(e) for e in chunk.episodes],
        },
        "ego": _pack_samples(chunk.ego),
        "alt": _pack_samples(chunk.alt),
    }
    return msgpack.packb(message, use_bin_type=True)


def _unpack_samples(cfg: Config, kind: str, body: Any, most: int) -> Any:
    if body is None:
        return None
    if not isinstance(body, dict) or set(body) != {"count", "arrays"}:
        raise WireError("layout", f"{kind}: expected a map with count and arrays")
    count, arrays = body["count"], body["arrays"]
    layout = expected_layout(cfg, kind)
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise WireError("layout", f"{kind}: bad count {count!r:.40}")
    if not isinstance(arrays, list):
        raise WireError("layout", f"{kind}: bad arrays")
    if count > most:
        raise WireError("count", f"{kind}: {count} samples, at most {most} in a chunk")
    if len(arrays) != len(layout):
        raise WireError("layout", f"{kind}: {len(arrays)} arrays, expected {len(layout)}")
    out = []
    for item, (name, dtype, trailing) in zip(arrays, layout, strict=True):
        if not (isinstance(item, list) and len(item) == 4):
            raise WireError("layout", f"{kind}: malformed array entry")
        got_name, got_dtype, shape, data = item
        if got_name != name or got_dtype != dtype:
            raise WireError(
                "layout", f"{kind}.{name}: got {got_name!r:.40} {got_dtype!r:.20}, "
                f"expected {name} {dtype}"
            )  # fmt: skip
        if not isinstance(shape, list) or shape != [count, *trailing]:
            raise WireError("layout", f"{kind}.{name}: shape {shape!r:.60}, "
                                      f"expected {[count, *trailing]}")  # fmt: skip
        if not isinstance(data, bytes):
            raise WireError("layout", f"{kind}.{name}: data is not bytes")
        dt = np.dtype(dtype)
        if len(data) != dt.itemsize * int(np.prod(shape)):
            raise WireError(
                "layout", f"{kind}.{name}: {len(data)} bytes for shape {shape} ({dtype})"
            )
        # A read-only view of the bytes msgpack decoded: the replay's ring write is the copy.
        out.append(np.frombuffer(data, dtype=dt).reshape(shape))
    return unflatten(EgoSamples if kind == "ego" else AltSamples, out)


def _unpack(lim: validation.Limits, payload: bytes) -> Any:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise WireError("msgpack", f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > lim.max_payload:
        raise WireError("size", f"{len(payload):,} bytes, at most {lim.max_payload:,}")
    try:
        return msgpack.unpackb(payload, raw=False, **lim.unpack_limits())
    except ValueError as exc:  # the size limits raise ValueError "... exceeds max_..."
        if "exceeds max_" in str(exc):
            raise WireError("size", str(exc)[:120]) from None
        raise WireError("msgpack", f"not a msgpack message ({type(exc).__name__})") from None
    except Exception as exc:  # msgpack raises several types for truncated or bad input
        raise WireError("msgpack", f"not a msgpack message ({type(exc).__name__})") from None


def decode_chunk(cfg: Config, payload: bytes) -> Chunk:
    """Validate and decode one message; any defect raises WireError (with the sender's worker
    id whenever the message got as far as a readable `meta.worker`)."""
    lim = validation.limits_of(cfg)
    message = _unpack(lim, payload)
    if not isinstance(message, dict):
        raise WireError("layout", "not a map")
    worker = validation.worker_of(message.get("meta"))
    try:
        return _decode_message(cfg, lim, message)
    except WireError as exc:
        exc.worker = worker
        raise
    except validation.Rejected as exc:
        raise WireError(exc.reason, exc.detail, worker) from None


def _decode_message(cfg: Config, lim: validation.Limits, message: dict[str, Any]) -> Chunk:
    schema = message.get("schema")
    if type(schema) is not int or schema != SCHEMA_VERSION:  # 2.0 equals 2 (True, 1)
        raise WireError("schema", f"schema version {schema!r:.20}, expected {SCHEMA_VERSION}")
    if message.get("kind") != "chunk" or not isinstance(message.get("meta"), dict):
        raise WireError("layout", "not a chunk message")
    meta = message["meta"]
    validation.check_meta(lim, meta)
    env_steps = meta["env_steps"]
    chunk = Chunk(
        ego=_unpack_samples(cfg, "ego", message.get("ego"), lim.max_samples("ego", env_steps)),
        alt=_unpack_samples(cfg, "alt", message.get("alt"), lim.max_samples("alt", env_steps)),
        env_steps=env_steps,
        episodes=[EpisodeStats(**e) for e in meta["episodes"]],
        policy_version=meta["policy_version"],
        act_seconds=float(meta["act_seconds"]),
        worker=meta["worker"],
    )
    validation.check_chunk(lim, chunk)
    return chunk
