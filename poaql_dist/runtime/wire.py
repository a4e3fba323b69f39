"""The versioned msgpack format in which rollout chunks travel to the replay.

A message is a msgpack map:
    {"schema": 1, "kind": "chunk",
     "meta": {"env_steps", "policy_version", "worker", "act_seconds", "episodes": [...]},
     "ego": {"count": S, "arrays": [[name, dtype, shape, bytes], ...]} | None,
     "alt": {...} | None}
Arrays are raw little-endian bytes with their dtype string and shape. `decode_chunk` checks
everything against the layout the config implies (names, dtypes, trailing shapes, a common
sample count, byte lengths) and raises `WireError` on any mismatch, so a malformed, truncated
or wrong-version message can be counted and dropped without touching the replay.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import msgpack
import numpy as np

from poaql_dist.config import Config
from poaql_dist.env.batched import EpisodeStats
from poaql_dist.learning.rollout import Chunk
from poaql_dist.learning.samples import AltSamples, EgoSamples, flatten, unflatten

SCHEMA_VERSION = 1


class WireError(ValueError):
    """A message that is not a valid chunk of this schema and config."""


def _record_layout(cfg: Config, lead: tuple[int, ...]) -> list[tuple[str, str, tuple[int, ...]]]:
    e = cfg.env
    nb = (e.fov * e.fov + 7) // 8
    return [
        ("view", "|u1", (*lead, e.fov, e.fov)),
        ("obstacle_history", "|u1", (*lead, e.history + 1, nb)),
        ("action_history", "|i1", (*lead, e.history)),
        ("goal_offset", "<i2", (*lead, 2)),
        ("status", "|i1", lead),
        ("position", "<i2", (*lead, 2)),
        ("valid", "|b1", (*lead, 6)),
    ]


def expected_layout(cfg: Config, kind: str) -> list[tuple[str, str, tuple[int, ...]]]:
    """(name, dtype, trailing shape) of every flattened array of a sample kind."""
    lead: tuple[int, ...] = (cfg.env.num_agents,) if cfg.train.method == "vdn" else ()

    def rec(prefix: str, lead_: tuple[int, ...]) -> list[tuple[str, str, tuple[int, ...]]]:
        return [(f"{prefix}.{n}", d, s) for n, d, s in _record_layout(cfg, lead_)]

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
        arrays.append([name, a.dtype.str, list(a.shape), a.tobytes()])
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


def _unpack_samples(cfg: Config, kind: str, body: Any) -> Any:
    if body is None:
        return None
    if not isinstance(body, dict) or set(body) != {"count", "arrays"}:
        raise WireError(f"{kind}: expected a map with count and arrays")
    count, arrays = body["count"], body["arrays"]
    layout = expected_layout(cfg, kind)
    if not isinstance(count, int) or count < 0 or not isinstance(arrays, list):
        raise WireError(f"{kind}: bad count or arrays")
    if len(arrays) != len(layout):
        raise WireError(f"{kind}: {len(arrays)} arrays, expected {len(layout)}")
    out = []
    for item, (name, dtype, trailing) in zip(arrays, layout, strict=True):
        if not (isinstance(item, list) and len(item) == 4):
            raise WireError(f"{kind}: malformed array entry")
        got_name, got_dtype, shape, data = item
        if got_name != name or got_dtype != dtype:
            raise WireError(f"{kind}.{name}: got {got_name} {got_dtype}, expected {name} {dtype}")
        if not isinstance(shape, list) or tuple(shape) != (count, *trailing):
            raise WireError(f"{kind}.{name}: shape {shape}, expected {[count, *trailing]}")
        if not isinstance(data, bytes):
            raise WireError(f"{kind}.{name}: data is not bytes")
        dt = np.dtype(dtype)
        if len(data) != dt.itemsize * int(np.prod(shape)):
            raise WireError(f"{kind}.{name}: {len(data)} bytes for shape {shape} ({dtype})")
        out.append(np.frombuffer(data, dtype=dt).reshape(shape).copy())
    return unflatten(EgoSamples if kind == "ego" else AltSamples, out)


def decode_chunk(cfg: Config, payload: bytes) -> Chunk:
    """Validate and decode one message; any defect raises WireError."""
    try:
        message = msgpack.unpackb(payload, raw=False)
    except Exception as exc:  # msgpack raises several types for truncated input
        raise WireError(f"not a msgpack message ({type(exc).__name__})") from None
    if not isinstance(message, dict):
        raise WireError("not a map")
    if message.get("schema") != SCHEMA_VERSION:
        raise WireError(f"schema version {message.get('schema')!r}, expected {SCHEMA_VERSION}")
    if message.get("kind") != "chunk" or not isinstance(message.get("meta"), dict):
        raise WireError("not a chunk message")
    meta = message["meta"]
    try:
        episodes = [EpisodeStats(**e) for e in meta["episodes"]]
        chunk = Chunk(
            ego=_unpack_samples(cfg, "ego", message.get("ego")),
            alt=_unpack_samples(cfg, "alt", message.get("alt")),
            env_steps=int(meta["env_steps"]),
            episodes=episodes,
            policy_version=int(meta["policy_version"]),
            act_seconds=float(meta["act_seconds"]),
            worker=int(meta["worker"]),
        )
    except WireError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise WireError(f"bad chunk metadata ({exc})") from None
    return chunk
