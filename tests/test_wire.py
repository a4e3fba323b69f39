"""The chunk wire format: real rollout chunks round-trip bit for bit, and every kind of defect
(garbage, truncation, another schema version, missing fields, wrong dtypes or shapes, short
data, extra arrays) is a `WireError`, never a crash or a silently wrong chunk. Schema 2 added the
agent records' `goal_dist`; a stored sample stays under 1 KiB."""

from __future__ import annotations

import copy
from dataclasses import asdict, replace
from typing import Any

import msgpack
import numpy as np
import pytest
import torch

from poaql_dist.chunks.wire import (
    SCHEMA_VERSION,
    WireError,
    decode_chunk,
    encode_chunk,
    expected_layout,
)
from poaql_dist.config import Config, load_config
from poaql_dist.learning.replay import RingBuffer
from poaql_dist.learning.rollout import Chunk, Rollout
from poaql_dist.learning.samples import AltSamples, EgoSamples, flatten
from tests.conftest import TINY

torch.set_num_threads(1)  # a shared machine: extra threads only slow these tests down

METHODS = ("poaql", "vdn", "iql-team")


def _cfg(method: str, *extra: str) -> Config:
    return load_config(None, [*TINY, f"train.method={method}", *extra])


def _chunk(cfg: Config, worker: int = 0, version: int = -1, steps: int = 6) -> Chunk:
    rollout = Rollout(cfg, worker=worker)
    if version >= 0:
        weights = {k: v.numpy().copy() for k, v in rollout.model.state_dict().items()}
        rollout.set_weights(version, weights)
    return rollout.collect(steps, 0.5)


@pytest.fixture(scope="module")
def chunks() -> dict[str, tuple[Config, Chunk]]:
    out = {}
    for k, method in enumerate(METHODS):
        cfg = _cfg(method)
        out[method] = (cfg, _chunk(cfg, worker=k + 1, version=3 * k + 2))
    return out


@pytest.fixture(scope="module")
def with_episodes() -> tuple[Config, Chunk]:
    """A chunk whose episodes finish inside it (horizon 4 < 6 steps), so episodes travel too."""
    cfg = _cfg("poaql", "env.max_steps=4")
    chunk = _chunk(cfg, worker=5, version=11)
    assert chunk.episodes, "horizon 4 in a 6-step chunk must finish episodes"
    return cfg, chunk


def _message(payload: bytes) -> dict[str, Any]:
    message: dict[str, Any] = msgpack.unpackb(payload, raw=False)
    return message


def _pack(message: Any) -> bytes:
    return msgpack.packb(message, use_bin_type=True)


def _assert_same_samples(a: Any, b: Any) -> None:
    if a is None or b is None:
        assert a is None and b is None
        return
    assert type(a) is type(b)
    fa, fb = flatten(a), flatten(b)
    assert [k for k, _ in fa] == [k for k, _ in fb]
    for (name, x), (_, y) in zip(fa, fb, strict=True):
        assert x.dtype == y.dtype, name
        assert x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name  # bit for bit, NaN payloads and -0.0 included
        # No copy in the decode: a read-only view of the bytes msgpack decoded (the replay's
        # ring write is the one copy a shard makes).
        assert y.flags.c_contiguous and not y.flags.writeable, name
        assert isinstance(_owner(y), bytes), name


def _owner(a: np.ndarray) -> Any:
    """The object that holds an array's memory (the end of its chain of views)."""
    while isinstance(a.base, np.ndarray):
        a = a.base
    return a.base


def _assert_same_chunk(a: Chunk, b: Chunk) -> None:
    _assert_same_samples(a.ego, b.ego)
    _assert_same_samples(a.alt, b.alt)
    assert b.env_steps == a.env_steps
    assert b.episodes == a.episodes
    assert b.policy_version == a.policy_version
    assert b.worker == a.worker
    assert b.act_seconds == a.act_seconds


# ---- round trips ------------------------------------------------------------------------------
@pytest.mark.parametrize("method", METHODS)
def test_round_trip_is_bit_exact(chunks, method: str) -> None:
    cfg, chunk = chunks[method]
    assert chunk.ego is not None
    if method == "poaql":
        assert chunk.alt is not None
    else:
        assert chunk.alt is None  # IQL and VDN keep no altruistic samples
    back = decode_chunk(cfg, encode_chunk(chunk))
    _assert_same_chunk(chunk, back)
    assert back.worker != 0 and back.policy_version > 0  # the fixture set real values
    for samples, got in ((chunk.ego, back.ego), (chunk.alt, back.alt)):
        if samples is None:
            continue
        for part in ("obs", "next_obs"):  # schema 2: the goal distances travel too
            sent, received = getattr(samples, part).goal_dist, getattr(got, part).goal_dist
            assert received.dtype == np.int16 and received.shape[-1] == 5
            assert np.array_equal(sent, received)
            assert (received[..., 4] >= 0).all()  # real values, not zeros or padding


@pytest.mark.parametrize("method", METHODS)
def test_layout_matches_real_samples(chunks, method: str) -> None:
    cfg, chunk = chunks[method]
    for kind, samples in (("ego", chunk.ego), ("alt", chunk.alt)):
        if samples is None:
            continue
        layout = expected_layout(cfg, kind)
        flat = flatten(samples)
        assert [n for n, _, _ in layout] == [n for n, _ in flat]
        for (name, dtype, trailing), (_, a) in zip(layout, flat, strict=True):
            assert a.dtype.str == dtype, name
            assert a.shape[1:] == trailing, name


def test_round_trip_carries_episodes(with_episodes) -> None:
    cfg, chunk = with_episodes
    back = decode_chunk(cfg, encode_chunk(chunk))
    _assert_same_chunk(chunk, back)
    assert len(back.episodes) == len(chunk.episodes) > 0
    assert all(1 <= e.length <= 4 for e in back.episodes)


def test_round_trip_of_special_floats_and_empty_chunks(chunks) -> None:
    cfg, chunk = chunks["poaql"]
    assert chunk.ego is not None
    ret = chunk.ego.ret.copy()
    ret[:2] = [-0.0, 0.0]  # bit for bit: -0.0 stays -0.0
    odd = Chunk(ego=chunk.ego._replace(ret=ret), alt=None, env_steps=chunk.env_steps, worker=7)
    _assert_same_chunk(odd, decode_chunk(cfg, encode_chunk(odd)))
    for special in (np.nan, np.inf, -np.inf):  # no env produces them (tests/test_validation.py)
        ret[2] = special
        with pytest.raises(WireError, match="ret"):
            decode_chunk(cfg, encode_chunk(replace(odd, ego=chunk.ego._replace(ret=ret))))
    empty = Chunk(ego=None, alt=None, env_steps=12, policy_version=4)
    _assert_same_chunk(empty, decode_chunk(cfg, encode_chunk(empty)))


def _old_encoding(chunk: Chunk) -> bytes:
    """The message as schema 3 was first written: every array copied out with `tobytes`."""

    def pack(samples: Any) -> dict[str, Any] | None:
        if samples is None:
            return None
        arrays = [[n, a.dtype.str, list(a.shape), a.tobytes()] for n, a in flatten(samples)]
        return {"count": int(samples.ret.shape[0]), "arrays": arrays}

    meta = {
        "env_steps": chunk.env_steps,
        "policy_version": chunk.policy_version,
        "worker": chunk.worker,
        "act_seconds": chunk.act_seconds,
        "episodes": [asdict(e) for e in chunk.episodes],
    }
    message = {"schema": 3, "kind": "chunk", "meta": meta, "ego": pack(chunk.ego),
               "alt": pack(chunk.alt)}  # fmt: skip
    return _pack(message)


@pytest.mark.parametrize("method", METHODS)
def test_the_bytes_are_schema_3s_as_first_written(chunks, with_episodes, method: str) -> None:
    """Packing the arrays' buffers (no `tobytes` copy) writes the very same bytes."""
    for cfg, chunk in (chunks[method], with_episodes):
        assert encode_chunk(chunk) == _old_encoding(chunk)
        _assert_same_chunk(chunk, decode_chunk(cfg, _old_encoding(chunk)))


def test_bytes_per_sample_on_the_wire(chunks) -> None:
    lines = []
    for method in METHODS:
        _, chunk = chunks[method]
        payload = encode_chunk(chunk)
        n_ego = int(chunk.ego.ret.shape[0]) if chunk.ego is not None else 0
        n_alt = int(chunk.alt.ret.shape[0]) if chunk.alt is not None else 0
        raw = sum(a.nbytes for s in (chunk.ego, chunk.alt) if s is not None for _, a in flatten(s))
        lines.append(
            f"{method:>9}: {len(payload):6d} B for {n_ego} ego + {n_alt} alt samples = "
            f"{len(payload) / (n_ego + n_alt):6.1f} B/sample "
            f"(raw arrays {raw / (n_ego + n_alt):6.1f} B/sample, "
            f"overhead {len(payload) - raw} B/chunk)"
        )
        assert len(payload) >= raw  # no compression: the raw bytes are all there
    print("\nwire bytes per sample (6x6, 3 agents, fov 9, history 10):\n" + "\n".join(lines))


def _layout_bytes(cfg: Config, kind: str) -> int:
    return sum(np.dtype(d).itemsize * int(np.prod(s)) for _, d, s in expected_layout(cfg, kind))


def test_a_stored_sample_of_the_default_config_fits_in_1_kib(chunks) -> None:
    """The replay stores exactly the wire arrays: with goal_dist (2 records x 10 B) a sample of
    the default config (fov 9, history 10) is 484 B egoistic, 493 B altruistic."""
    default = load_config(None)
    ego, alt = _layout_bytes(default, "ego"), _layout_bytes(default, "alt")
    print(f"\nstored bytes per sample ({default.train.method}, fov {default.env.fov}, history "
          f"{default.env.history}): {ego} B egoistic, {alt} B altruistic")  # fmt: skip
    assert ego <= 1024 and alt <= 1024
    # goal_dist is in the layout, 10 bytes per record, twice per sample.
    names = [n for n, _, _ in expected_layout(default, "ego")]
    assert "obs.goal_dist" in names and "next_obs.goal_dist" in names
    # The layout's bytes are what a replay buffer really allocates per sample (TINY keeps the
    # default fov and history, so its samples are the default's size).
    cfg, chunk = chunks["poaql"]
    for kind, samples, t in (("ego", chunk.ego, EgoSamples), ("alt", chunk.alt, AltSamples)):
        buf = RingBuffer(8, t)
        buf.add(samples)
        assert buf.bytes_per_sample == _layout_bytes(cfg, kind) == (ego if kind == "ego" else alt)


# The agent record of schema 3 at the default config (fov 9, history 10), written out by hand:
# a change to the observation spec that changes it is a new wire layout, so SCHEMA_VERSION goes
# up and this table is rewritten (and the version's line added to wire.py's docstring).
SCHEMA_3_RECORD = [
    ("view", "|u1", (9, 9)),
    ("obstacle_history", "|u1", (11, 11)),  # 10 + 1 views of 81 bits in 11 bytes
    ("action_history", "|i1", (10,)),
    ("goal_offset", "<i2", (2,)),
    ("status", "|i1", ()),
    ("position", "<i2", (2,)),
    ("valid", "|b1", (6,)),
    ("goal_dist", "<i2", (5,)),
]


def test_the_record_layout_is_schema_3s() -> None:
    assert SCHEMA_VERSION == 3, "a new schema: write its record layout out here"
    default = load_config(None)
    layout = expected_layout(default, "ego")  # poaql: one agent per sample, no lead axis
    assert layout[:8] == [(f"obs.{n}", d, s) for n, d, s in SCHEMA_3_RECORD]
    assert layout[8:11] == [("action", "|i1", ()), ("ret", "<f4", ()), ("discount", "<f4", ())]
    assert layout[11:19] == [(f"next_obs.{n}", d, s) for n, d, s in SCHEMA_3_RECORD]
    assert layout[19:] == [("next_action", "|i1", ())]
    # 81 + 121 + 10 + 4 + 1 + 4 + 6 + 10 = 237 bytes a record; + 1 + 4 + 4 + 1 = 484 a sample.
    assert _layout_bytes(default, "ego") == 2 * 237 + 10 == 484


# ---- rejections -------------------------------------------------------------------------------
def test_random_bytes_are_rejected(chunks) -> None:
    cfg, _ = chunks["poaql"]
    rng = np.random.default_rng(0)
    for n in (0, 1, 2, 7, 64, 1000, 20_000):
        for _ in range(5):
            with pytest.raises(WireError):
                decode_chunk(cfg, rng.integers(0, 256, n, dtype=np.uint8).tobytes())
    for junk in (b"\x00", b"\xc0", b"\x93\x01\x02\x03", _pack({"a": 1}), _pack([1, 2]), b"\xff"):
        with pytest.raises(WireError):
            decode_chunk(cfg, junk)


@pytest.mark.parametrize("method", METHODS)
def test_truncated_messages_are_rejected(chunks, method: str) -> None:
    cfg, chunk = chunks[method]
    payload = encode_chunk(chunk)
    rng = np.random.default_rng(1)
    # Every prefix around a few sampled cut points, plus the start and the very end.
    cuts = [0, len(payload) // 2, len(payload) - 40, *rng.integers(0, len(payload), 5).tolist()]
    lengths = {k for c in cuts for k in range(max(0, c - 40), min(len(payload), c + 40))}
    lengths.update(range(len(payload) - 40, len(payload)))
    assert len(payload) not in lengths
    for k in sorted(lengths):
        with pytest.raises(WireError):
            decode_chunk(cfg, payload[:k])
    with pytest.raises(WireError):  # trailing garbage is a defect too
        decode_chunk(cfg, payload + b"\x00")


def test_wrong_schema_version_is_rejected(chunks) -> None:
    cfg, chunk = chunks["poaql"]
    assert SCHEMA_VERSION == 3  # 2 added the records' goal_dist, 3 the episodes' agents
    for version in (0, 1, 2, SCHEMA_VERSION + 1, "3", None, 2.5, 3.0, True):
        message = _message(encode_chunk(chunk))
        message["schema"] = version
        with pytest.raises(WireError, match="schema"):
            decode_chunk(cfg, _pack(message))
    message = _message(encode_chunk(chunk))
    del message["schema"]
    with pytest.raises(WireError, match="schema"):
        decode_chunk(cfg, _pack(message))
    message = _message(encode_chunk(chunk))
    message["kind"] = "weights"
    with pytest.raises(WireError):
        decode_chunk(cfg, _pack(message))


def _version_1(message: dict[str, Any]) -> dict[str, Any]:
    """A message as schema 1 wrote it: no goal_dist arrays."""
    old = copy.deepcopy(message)
    for kind in ("ego", "alt"):
        if old.get(kind):
            arrays = old[kind]["arrays"]
            old[kind]["arrays"] = [a for a in arrays if not a[0].endswith(".goal_dist")]
    old["schema"] = 1
    return old


def test_a_version_1_message_is_rejected_as_schema(chunks) -> None:
    cfg, chunk = chunks["poaql"]
    message = _message(encode_chunk(chunk))
    old = _version_1(message)
    assert len(old["ego"]["arrays"]) == len(message["ego"]["arrays"]) - 2
    with pytest.raises(WireError) as info:
        decode_chunk(cfg, _pack(old))
    assert info.value.reason == "schema" and "expected 3" in str(info.value)
    # Relabelled as version 2, the old layout still fails: its arrays are one record field short.
    old["schema"] = SCHEMA_VERSION
    with pytest.raises(WireError) as info:
        decode_chunk(cfg, _pack(old))
    assert info.value.reason == "layout" and "arrays" in str(info.value)


@pytest.mark.parametrize(
    "path",
    [
        ("meta",),
        ("kind",),
        ("meta", "env_steps"),
        ("meta", "policy_version"),
        ("meta", "worker"),
        ("meta", "act_seconds"),
        ("meta", "episodes"),
        ("meta", "episodes", 0, "soc"),
        ("ego", "count"),
        ("ego", "arrays"),
        ("alt", "arrays"),
    ],
)
def test_a_missing_field_is_rejected(with_episodes, path: tuple[Any, ...]) -> None:
    cfg, chunk = with_episodes
    message = _message(encode_chunk(chunk))
    node: Any = message
    for key in path[:-1]:
        node = node[key]
    del node[path[-1]]
    with pytest.raises(WireError):
        decode_chunk(cfg, _pack(message))


def test_a_missing_array_is_rejected(chunks) -> None:
    cfg, chunk = chunks["poaql"]
    for kind in ("ego", "alt"):
        for index in (0, 5, -1):
            message = _message(encode_chunk(chunk))
            del message[kind]["arrays"][index]
            with pytest.raises(WireError, match="arrays"):
                decode_chunk(cfg, _pack(message))


def _array(message: dict[str, Any], kind: str, name: str) -> list[Any]:
    for item in message[kind]["arrays"]:
        if item[0] == name:
            return item
    raise KeyError(name)


@pytest.mark.parametrize(
    ("kind", "name", "dtype", "itemsize"),
    [
        ("ego", "obs.view", "<u2", 2),
        ("ego", "ret", "<f8", 8),
        ("ego", "ret", ">f4", 4),  # same size, other byte order
        ("ego", "action", "|u1", 1),  # same size, other signedness
        ("alt", "relative", "<i4", 4),
        ("alt", "observed", "|u1", 1),
        ("ego", "obs.goal_dist", "<u2", 2),  # same size, other signedness
        ("alt", "next_obs.goal_dist", ">i2", 2),  # same size, other byte order
        ("ego", "ret", "float32", 4),  # not a dtype string of the schema
    ],
)
def test_a_wrong_dtype_is_rejected(chunks, kind: str, name: str, dtype: str, itemsize: int) -> None:
    cfg, chunk = chunks["poaql"]
    message = _message(encode_chunk(chunk))
    item = _array(message, kind, name)
    n = int(np.prod(item[2]))
    item[1], item[3] = dtype, bytes(n * itemsize)  # consistent length: only the dtype is wrong
    with pytest.raises(WireError, match="expected"):
        decode_chunk(cfg, _pack(message))


@pytest.mark.parametrize("method", METHODS)
def test_a_chunk_of_another_fov_is_rejected(chunks, method: str) -> None:
    _, chunk = chunks[method]
    other = _cfg(method, "env.fov=7")
    with pytest.raises(WireError, match="shape"):
        decode_chunk(other, encode_chunk(chunk))


def test_a_chunk_of_another_config_is_rejected(chunks) -> None:
    """Another history length, agent count (VDN's agent axis) or method: layouts differ."""
    cfg_p, poaql = chunks["poaql"]
    cfg_v, vdn = chunks["vdn"]
    with pytest.raises(WireError):
        decode_chunk(_cfg("poaql", "env.history=5"), encode_chunk(poaql))
    with pytest.raises(WireError):
        decode_chunk(_cfg("vdn", "env.num_agents=4"), encode_chunk(vdn))
    with pytest.raises(WireError):
        decode_chunk(cfg_p, encode_chunk(vdn))  # VDN's joint samples into a POAQL replay
    with pytest.raises(WireError):
        decode_chunk(cfg_v, encode_chunk(poaql))


@pytest.mark.parametrize(
    "shape_of",
    [
        lambda s: [s[0] + 1, *s[1:]],  # sample count disagrees with `count`
        lambda s: [s[0], *s[1:][::-1]] if len(s) > 2 and s[1] != s[-1] else [s[0], 99],
        lambda s: [*s, 1],
        lambda s: s[:-1] if len(s) > 1 else [],
        lambda s: [-s[0], *s[1:]],
        lambda s: "x",
    ],
)
def test_a_wrong_shape_is_rejected(chunks, shape_of) -> None:
    cfg, chunk = chunks["poaql"]
    cases = (("ego", "obs.obstacle_history"), ("alt", "relative"), ("ego", "ret"),
             ("ego", "next_obs.goal_dist"))  # fmt: skip
    for kind, name in cases:
        message = _message(encode_chunk(chunk))
        item = _array(message, kind, name)
        item[2] = shape_of(item[2])
        with pytest.raises(WireError, match="shape"):
            decode_chunk(cfg, _pack(message))


def test_a_wrong_count_is_rejected(chunks) -> None:
    cfg, chunk = chunks["poaql"]
    for count in (-1, 0, 1.5, "18", None):
        message = _message(encode_chunk(chunk))
        message["ego"]["count"] = count
        with pytest.raises(WireError):
            decode_chunk(cfg, _pack(message))


@pytest.mark.parametrize("delta", [-1, 1, -7, 64])
def test_a_data_length_mismatch_is_rejected(chunks, delta: int) -> None:
    cfg, chunk = chunks["poaql"]
    for kind, name in (("ego", "obs.view"), ("ego", "discount"), ("alt", "next_obs.valid")):
        message = _message(encode_chunk(chunk))
        item = _array(message, kind, name)
        item[3] = item[3][:delta] if delta < 0 else item[3] + bytes(delta)
        with pytest.raises(WireError, match="bytes"):
            decode_chunk(cfg, _pack(message))


def test_data_that_is_not_bytes_is_rejected(chunks) -> None:
    cfg, chunk = chunks["poaql"]
    message = _message(encode_chunk(chunk))
    item = _array(message, "ego", "ret")
    item[3] = list(np.frombuffer(item[3], np.float32).tolist())
    with pytest.raises(WireError, match="bytes"):
        decode_chunk(cfg, _pack(message))


def test_an_extra_array_is_rejected(chunks) -> None:
    cfg, chunk = chunks["poaql"]
    base = _message(encode_chunk(chunk))
    for kind in ("ego", "alt"):
        count = base[kind]["count"]
        extra = ["extra", "<f4", [count], bytes(4 * count)]
        for where in (0, len(base[kind]["arrays"])):
            message = copy.deepcopy(base)
            message[kind]["arrays"].insert(where, extra)
            with pytest.raises(WireError):
                decode_chunk(cfg, _pack(message))
        message = copy.deepcopy(base)  # an array entry with a fifth element
        message[kind]["arrays"][0].append(b"")
        with pytest.raises(WireError, match="malformed"):
            decode_chunk(cfg, _pack(message))
        message = copy.deepcopy(base)  # a field beside count and arrays
        message[kind]["extra"] = 1
        with pytest.raises(WireError):
            decode_chunk(cfg, _pack(message))


def test_renamed_arrays_are_rejected(chunks) -> None:
    cfg, chunk = chunks["poaql"]
    message = _message(encode_chunk(chunk))
    a, b = message["ego"]["arrays"][0], message["ego"]["arrays"][1]
    message["ego"]["arrays"][0], message["ego"]["arrays"][1] = b, a  # swapped order
    with pytest.raises(WireError):
        decode_chunk(cfg, _pack(message))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("env_steps", "many"),
        ("policy_version", None),
        ("worker", [1]),
        ("act_seconds", "fast"),
        ("episodes", 3),
        ("episodes", [{"bogus": 1}]),
    ],
)
def test_bad_metadata_is_rejected(chunks, field: str, value: Any) -> None:
    cfg, chunk = chunks["poaql"]
    message = _message(encode_chunk(chunk))
    message["meta"][field] = value
    with pytest.raises(WireError):
        decode_chunk(cfg, _pack(message))


def test_body_that_is_not_a_map_is_rejected(chunks) -> None:
    cfg, chunk = chunks["poaql"]
    values: list[Any] = [[], 1, "ego", {"count": 3}]
    for value in values:
        message = _message(encode_chunk(chunk))
        message["ego"] = value
        with pytest.raises(WireError):
            decode_chunk(cfg, _pack(message))
    message = _message(encode_chunk(chunk))
    message["meta"] = [1, 2]
    with pytest.raises(WireError):
        decode_chunk(cfg, _pack(message))
