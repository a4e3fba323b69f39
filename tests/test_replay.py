"""The replay: ring buffers that wrap and never grow, uniform sampling, and pyarrow snapshots
that round-trip bit for bit. Samples have the real shapes: they come from a tiny rollout."""

from __future__ import annotations

import itertools
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import pytest
import torch

from poaql_dist.config import load_config
from poaql_dist.learning.replay import Replay, RingBuffer
from poaql_dist.learning.rollout import Rollout
from poaql_dist.learning.samples import (
    AltSamples,
    EgoSamples,
    concat,
    flatten,
    size,
    take,
    unflatten,
)
from tests.conftest import TINY
from tests.crashing import run_killed

torch.set_num_threads(1)  # a shared machine: extra threads only slow these tests down


@pytest.fixture(scope="module")
def samples() -> tuple[EgoSamples, AltSamples]:
    rollout = Rollout(load_config(None, TINY))
    chunk = rollout.collect(30, epsilon=0.8)
    assert chunk.ego is not None and chunk.alt is not None
    assert size(chunk.ego) >= 40 and size(chunk.alt) >= 40
    return chunk.ego, chunk.alt


def _numbered(s, n: int, first: int = 0):
    """Samples first .. first + n - 1 of `s` cycled; ret = that number, their identity."""
    out = take(s, np.arange(first, first + n) % size(s))
    return out._replace(ret=np.arange(first, first + n, dtype=np.float32))


def _storage_of(buf: RingBuffer) -> list[tuple[str, np.ndarray]]:
    return list(zip(buf.names, buf.storage, strict=True))


def test_samples_have_the_real_shapes(samples) -> None:
    ego, alt = samples
    assert ego.obs.view.shape[1:] == (9, 9) and ego.obs.view.dtype == np.uint8
    assert ego.action.dtype == np.int8 and ego.ret.dtype == np.float32
    assert alt.relative.shape[1:] == (2,) and alt.observed.dtype == np.bool_
    names = [k for k, _ in flatten(alt)]
    assert "obs.view" in names and "next_obs.valid" in names and "observed" in names
    back = unflatten(AltSamples, [a for _, a in flatten(alt)])
    for (_, a), (_, b) in zip(flatten(alt), flatten(back), strict=True):
        assert a is b


@pytest.mark.parametrize("chunk", [7, 13, 40])
def test_ring_wraps_and_keeps_the_newest(samples, chunk: int) -> None:
    ego, _ = samples
    cap, total = 40, 100  # 2.5 x capacity
    buf = RingBuffer(cap, EgoSamples)
    sent = 0
    while sent < total:
        n = min(chunk, total - sent)
        buf.add(_numbered(ego, n, first=sent))
        sent += n
        assert buf.size == min(sent, cap)
    assert buf.size == cap and buf.inserted == total
    ret = buf.storage[buf.names.index("ret")]
    assert sorted(ret.tolist()) == list(range(total - cap, total))
    # Sequential inserts from an empty ring put sample k at slot k mod capacity.
    for k in range(total - cap, total):
        assert ret[k % cap] == k
    assert buf.cursor == total % cap


def test_a_chunk_larger_than_the_ring_keeps_its_newest(samples) -> None:
    ego, _ = samples
    buf = RingBuffer(40, EgoSamples)
    buf.add(_numbered(ego, 15))
    buf.add(_numbered(ego, 95, first=15))
    assert buf.size == 40 and buf.inserted == 110
    ret = buf.storage[buf.names.index("ret")]
    assert sorted(ret.tolist()) == list(range(70, 110))
    buf.add(_numbered(ego, 5, first=110))  # overwrites the 5 oldest (70..74)
    assert sorted(ret.tolist()) == list(range(75, 115))


def test_memory_never_grows(samples) -> None:
    ego, alt = samples
    replay = Replay(64)
    assert replay.ego.bytes_per_sample == 0  # nothing allocated before the first insert
    replay.add(_numbered(ego, 10), _numbered(alt, 10))
    stores = [list(replay.ego.storage), list(replay.alt.storage)]
    nbytes = [sum(a.nbytes for a in s) for s in stores]
    for buf, total in zip((replay.ego, replay.alt), nbytes, strict=True):
        assert total == buf.capacity * buf.bytes_per_sample
        assert all(a.shape[0] == buf.capacity for a in buf.storage)
    assert replay.ego.bytes_per_sample == sum(a[0].nbytes for _, a in flatten(ego))
    assert replay.alt.bytes_per_sample == sum(a[0].nbytes for _, a in flatten(alt))
    for k in range(12):
        replay.add(_numbered(ego, 17, first=17 * k), _numbered(alt, 23, first=23 * k))
        for buf, before, total in zip((replay.ego, replay.alt), stores, nbytes, strict=True):
            assert sum(a.nbytes for a in buf.storage) == total
            assert all(a is b for a, b in zip(buf.storage, before, strict=True))  # same arrays
    text = replay.memory_estimate()
    assert "MiB" in text and f"{replay.ego.bytes_per_sample} B" in text


def test_uniform_sampling_covers_every_slot_and_only_filled_ones(samples) -> None:
    ego, _ = samples
    buf = RingBuffer(40, EgoSamples)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(4, rng)
    buf.add(_numbered(ego, 10))
    seen = np.concatenate([buf.sample(64, rng).ret for _ in range(10)])
    assert set(seen.tolist()) == set(range(10))  # partially filled: only the 10 samples
    buf.add(_numbered(ego, 70, first=10))
    draws = np.concatenate([buf.sample(64, rng).ret for _ in range(40)]).astype(int)
    assert set(draws.tolist()) == set(range(40, 80))
    counts = np.bincount(draws - 40, minlength=40)
    expected = draws.size / 40
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 90  # 39 degrees of freedom: p < 1e-5 of failing when uniform
    # A sampled row is the stored sample, field by field.
    batch = buf.sample(16, rng)
    source = _numbered(ego, 80)
    for row, k in enumerate(batch.ret.astype(int)):
        for (name, a), (_, b) in zip(flatten(batch), flatten(source), strict=True):
            assert np.array_equal(a[row], b[k]), name


def _filled(samples, capacity: int, ego_n: int, alt_n: int) -> Replay:
    ego, alt = samples
    replay = Replay(capacity, seed=3)
    for k in range(0, max(ego_n, alt_n), 11):
        e = _numbered(ego, min(11, ego_n - k), first=k) if k < ego_n else None
        a = _numbered(alt, min(11, alt_n - k), first=k) if k < alt_n else None
        replay.add(e, a)
    return replay


def _assert_same(a: RingBuffer, b: RingBuffer) -> None:
    assert (a.cursor, a.size, a.inserted, a.capacity) == (b.cursor, b.size, b.inserted, b.capacity)
    assert a.names == b.names
    for (name, x), (_, y) in zip(_storage_of(a), _storage_of(b), strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name  # bit for bit


@pytest.mark.parametrize(("ego_n", "alt_n"), [(130, 97), (20, 0), (50, 33)])
def test_snapshot_round_trips_bit_for_bit(samples, tmp_path: Path, ego_n: int, alt_n: int) -> None:
    replay = _filled(samples, 50, ego_n, alt_n)
    replay.save(tmp_path / "replay")
    assert sorted(p.name for p in (tmp_path / "replay").iterdir()) == ["alt.arrow", "ego.arrow"]
    with open(tmp_path / "replay" / "ego.arrow", "rb") as f:  # plain Arrow IPC files
        table = ipc.open_file(f).read_all()
    assert table.num_rows == replay.ego.size and "obs.view" in table.column_names
    back = Replay(50)
    back.load(tmp_path / "replay")
    _assert_same(replay.ego, back.ego)
    if alt_n:
        _assert_same(replay.alt, back.alt)
    else:
        assert back.alt.size == 0 and back.alt.inserted == 0
    # The loaded replay keeps working: the ring goes on from the saved cursor.
    ego, alt = samples
    replay.add(_numbered(ego, 9, first=1000), _numbered(alt, 9, first=1000))
    back.add(_numbered(ego, 9, first=1000), _numbered(alt, 9, first=1000))
    _assert_same(replay.ego, back.ego)
    _assert_same(replay.alt, back.alt)


def test_a_truncated_snapshot_is_a_clear_value_error(samples, tmp_path: Path) -> None:
    replay = _filled(samples, 50, 60, 60)
    replay.save(tmp_path / "replay")
    path = tmp_path / "replay" / "ego.arrow"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"replay snapshot .*ego\.arrow"):
        Replay(50).load(tmp_path / "replay")
    path.unlink()
    with pytest.raises(ValueError, match=r"ego\.arrow"):
        Replay(50).load(tmp_path / "replay")


def test_concat_and_take_are_inverse(samples) -> None:
    ego, _ = samples
    parts = [take(ego, np.arange(0, 5)), take(ego, np.arange(5, 12))]
    joined = concat(parts)
    for (_, a), (_, b) in zip(flatten(joined), flatten(take(ego, np.arange(12))), strict=True):
        assert np.array_equal(a, b)


# ---- torn writes: SIGKILL during a snapshot leaves a loadable one ------------------------------


def _which(states: list[Replay], directory: Path) -> int:
    """Index of the state `directory` loads as (both buffers from that one save)."""
    back = Replay(states[0].ego.capacity)
    back.load(directory)
    for k, state in enumerate(states):
        if (back.ego.inserted, back.alt.inserted) == (state.ego.inserted, state.alt.inserted):
            _assert_same(state.ego, back.ego)
            _assert_same(state.alt, back.alt)
            return k
    raise AssertionError(f"loaded a pair from no single save: {back.ego.inserted}, "
                         f"{back.alt.inserted}")  # fmt: skip


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_kill_at_any_step_of_a_snapshot_leaves_a_loadable_one(samples, tmp_path: Path) -> None:
    old, new = _filled(samples, 50, 60, 33), _filled(samples, 50, 81, 47)
    directory = tmp_path / "replay"
    old.save(directory)
    killed_at = []
    for step in itertools.count():
        died = run_killed(lambda: new.save(directory), at_call=step)
        loaded = _which([old, new], directory)
        if not died:
            assert loaded == 1  # the save completed
            assert sorted(p.name for p in directory.iterdir()) == ["alt.arrow", "ego.arrow"]
            break
        killed_at.append(loaded)
        old.save(directory)  # back to the old state, from whatever the kill left
        assert _which([old, new], directory) == 0
    # Killed at each of the save's steps: the old pair until both new files are in place.
    assert len(killed_at) >= 8 and killed_at[0] == 0 and 0 in killed_at and 1 in killed_at
    assert killed_at == sorted(killed_at)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_kill_at_random_times_during_snapshots_leaves_a_loadable_one(
    samples, tmp_path: Path
) -> None:
    states = [_filled(samples, 600, n, m) for n, m in ((500, 700), (650, 610), (720, 800))]
    directory = tmp_path / "replay"
    states[0].save(directory)

    def save_forever() -> None:
        for k in itertools.count(1):
            states[k % 3].save(directory)

    # Kills spread over about four saves' time, as long as a save takes on this machine now
    # (a fixed window falls inside the first save on a loaded one).
    start = time.perf_counter()
    for k in range(3):
        states[k].save(tmp_path / "timing")
    window = max(0.08, 4 * (time.perf_counter() - start) / 3)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(12):
        assert run_killed(save_forever, after_s=float(rng.uniform(0.0, window)))
        seen.add(_which(states, directory))  # one whole save, whichever
    assert len(seen) >= 2  # the kills fell into different saves


def test_a_mixed_pair_is_never_loaded(samples, tmp_path: Path) -> None:
    a, b = _filled(samples, 50, 60, 33), _filled(samples, 50, 81, 47)
    a.save(tmp_path / "a")
    b.save(tmp_path / "b")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(tmp_path / "b" / "ego.arrow", mixed / "ego.arrow")
    shutil.copy(tmp_path / "a" / "alt.arrow", mixed / "alt.arrow")
    with pytest.raises(ValueError, match="different snapshots"):
        Replay(50).load(mixed)
    # With the previous pair beside it (a save killed between its renames), that one loads.
    shutil.copy(tmp_path / "a" / "ego.arrow", mixed / "ego.prev.arrow")
    shutil.copy(tmp_path / "a" / "alt.arrow", mixed / "alt.prev.arrow")
    assert Replay.has_snapshot(mixed)
    assert _which([a, b], mixed) == 0
    # The next save tidies up and wins.
    b.save(mixed)
    assert sorted(p.name for p in mixed.iterdir()) == ["alt.arrow", "ego.arrow"]
    assert _which([a, b], mixed) == 1


def test_snapshots_written_before_snapshot_ids_still_load(samples, tmp_path: Path) -> None:
    replay = _filled(samples, 50, 60, 33)
    directory = tmp_path / "old"
    directory.mkdir()
    for name, buf in (("ego", replay.ego), ("alt", replay.alt)):  # the earlier save, verbatim
        table = buf.to_arrow()
        with pa.OSFile(str(directory / f"{name}.arrow"), "wb") as sink:
            with ipc.new_file(sink, table.schema) as writer:
                writer.write_table(table)
    assert _which([replay], directory) == 0
    replay.save(directory)  # and a new save over them
    assert _which([replay], directory) == 0
