"""The plain classes behind the Ray actors: the replay server (wire decoding, rejection of bad
chunks, the replay-ratio gate, draining, snapshots) and the coordinator (weights, reports,
status), and the resource rule that refuses a run the cluster cannot hold. No Ray: the classes
are driven directly, with real chunks from a tiny rollout (the supervision of the actors:
tests/test_supervisor.py)."""

from __future__ import annotations

import copy
import logging
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import torch

from poaql_dist.chunks.wire import SCHEMA_VERSION, encode_chunk
from poaql_dist.config import Config, load_config
from poaql_dist.errors import UserError
from poaql_dist.learning.replay import Replay, SnapshotLayoutError
from poaql_dist.learning.rollout import Chunk, Rollout, epsilon_at
from poaql_dist.learning.samples import flatten
from poaql_dist.runtime.services import AddReply, Coordinator, ReplayServer, ShardDrain
from tests.conftest import TINY

torch.set_num_threads(1)  # a shared machine: extra threads only slow these tests down

# Horizon 4 so that 6-step chunks carry finished episodes; a small gate to exercise.
SERVER = [
    *TINY,
    "env.max_steps=4",
    "train.batch_size=4",
    "train.learning_starts=30",
    "train.replay_ratio=0.5",
    "train.replay_capacity=1000",
]


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config(None, SERVER)


@pytest.fixture(scope="module")
def chunks(cfg: Config) -> list[Chunk]:
    rollout = Rollout(cfg, worker=2)
    out = [rollout.collect(6, 0.5) for _ in range(3)]
    for c in out:
        assert c.ego is not None and c.alt is not None
    assert any(c.episodes for c in out)
    return out


def _n(chunk: Chunk) -> int:
    return int(chunk.ego.ret.shape[0]) if chunk.ego is not None else 0


def _n_alt(chunk: Chunk) -> int:
    return int(chunk.alt.ret.shape[0]) if chunk.alt is not None else 0


def _replay_state(replay: Replay) -> dict[str, Any]:
    """Everything that decides what the replay holds and what it samples next."""
    state: dict[str, Any] = {"rng": copy.deepcopy(replay.rng.bit_generator.state)}
    for name, buf in (("ego", replay.ego), ("alt", replay.alt)):
        state[name] = (
            buf.size,
            buf.cursor,
            buf.inserted,
            list(buf.names),
            [s.copy() for s in buf.storage],
        )
    return state


def _assert_same_replay(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert a["rng"] == b["rng"]
    for name in ("ego", "alt"):
        (sa, ca, ia, na, xa), (sb, cb, ib, nb, xb) = a[name], b[name]
        assert (sa, ca, ia, na) == (sb, cb, ib, nb), name
        assert len(xa) == len(xb)
        for x, y in zip(xa, xb, strict=True):
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


def _same_batch(a: Any, b: Any) -> None:
    for sa, sb in zip(a, b, strict=True):
        if sa is None or sb is None:
            assert sa is None and sb is None
            continue
        for (k, x), (_, y) in zip(flatten(sa), flatten(sb), strict=True):
            assert x.tobytes() == y.tobytes(), k


# ---- replay server ----------------------------------------------------------------------------
def test_a_valid_chunk_is_accepted_and_counted(cfg: Config, chunks: list[Chunk]) -> None:
    server = ReplayServer(cfg)
    reply = server.add_encoded(encode_chunk(chunks[0]))
    n = _n(chunks[0])
    assert reply == AddReply(True, pytest.approx(0.5 * n))
    stats = server.stats()
    assert stats.ego == n and stats.alt == _n_alt(chunks[0])
    assert stats.inserted == n and stats.drawn == 0 and stats.rejected == 0
    assert stats.restored is False and stats.shard == 0
    assert "B/egoistic sample" in stats.memory
    server.add_encoded(encode_chunk(chunks[1]))
    assert server.stats().inserted == n + _n(chunks[1])
    assert server.stats().alt == _n_alt(chunks[0]) + _n_alt(chunks[1])


def _malformed(cfg: Config, chunk: Chunk) -> dict[str, bytes]:
    good = encode_chunk(chunk)
    out: dict[str, bytes] = {
        "random bytes": np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8).tobytes(),
        "empty": b"",
        "truncated": good[: len(good) - 3],
        "truncated early": good[:40],
    }

    def edited(edit: Any) -> bytes:
        message = msgpack.unpackb(good, raw=False)
        edit(message)
        return msgpack.packb(message, use_bin_type=True)

    out["wrong schema"] = edited(lambda m: m.update(schema=SCHEMA_VERSION + 1))
    out["schema 1"] = edited(lambda m: m.update(schema=1))  # before goal_dist
    out["missing worker"] = edited(lambda m: m["meta"].pop("worker"))
    out["wrong dtype"] = edited(lambda m: m["ego"]["arrays"][0].__setitem__(1, "|i1"))
    out["extra array"] = edited(
        lambda m: m["ego"]["arrays"].append(["x", "|u1", [m["ego"]["count"]], bytes(0)])
    )
    # The egoistic part is valid; only the last altruistic array is short. Nothing may land.
    out["bad altruistic tail"] = edited(
        lambda m: m["alt"]["arrays"][-1].__setitem__(3, m["alt"]["arrays"][-1][3][:-1])
    )
    vdn = Rollout(load_config(None, [*TINY, "train.method=vdn"])).collect(6, 0.5)
    out["another method"] = encode_chunk(vdn)
    return out


def test_malformed_chunks_are_rejected_and_change_nothing(cfg: Config, chunks: list[Chunk]) -> None:
    server = ReplayServer(cfg)
    assert server.add_encoded(encode_chunk(chunks[0])).accepted
    before_stats = server.stats()
    before_replay = _replay_state(server.replay)
    before_pending = copy.deepcopy(server._pending)
    twin = copy.deepcopy(server.replay)  # sampled below from the same rng state
    bad = _malformed(cfg, chunks[1])
    for k, (what, payload) in enumerate(bad.items(), start=1):
        reply = server.add_encoded(payload)
        assert reply.accepted is False, what
        assert isinstance(reply.error, str) and reply.error, what
        assert reply.lag == pytest.approx(0.5 * before_stats.inserted), what
        assert server.stats().rejected == k, what
    after = server.stats()
    assert after.rejected == len(bad)
    counters = ("rejected", "rejected_by_reason", "rejected_by_worker", "rejection_streaks")
    assert {k: v for k, v in asdict(after).items() if k not in counters} == {
        k: v for k, v in asdict(before_stats).items() if k not in counters
    }
    assert sum(after.rejected_by_reason.values()) == len(bad)
    assert sum(after.rejected_by_worker.values()) == len(bad)
    assert after.rejected_by_reason["msgpack"] == 4  # random, empty, truncated twice
    _assert_same_replay(before_replay, _replay_state(server.replay))
    assert server._pending == before_pending
    _same_batch(server.replay.sample(8), twin.sample(8))
    # ... and the server still takes good chunks afterwards.
    assert server.add_encoded(encode_chunk(chunks[1])).accepted
    assert server.stats().inserted == _n(chunks[0]) + _n(chunks[1])


def test_rejections_are_counted_by_reason_and_worker_and_logged_once_per_reason(
    cfg: Config, chunks: list[Chunk], caplog: pytest.LogCaptureFixture
) -> None:
    server = ReplayServer(cfg)
    good = encode_chunk(chunks[0])  # from worker 2
    message = msgpack.unpackb(good, raw=False)

    def with_ret(value: float) -> bytes:
        m = copy.deepcopy(message)
        item = next(a for a in m["ego"]["arrays"] if a[0] == "ret")
        ret = np.frombuffer(item[3], np.float32).copy()
        ret[0] = value
        item[3] = ret.tobytes()
        return msgpack.packb(m, use_bin_type=True)

    with caplog.at_level(logging.WARNING, logger="poaql.replay"):
        for _ in range(5):
            reply = server.add_encoded(with_ret(np.nan))
            assert reply.accepted is False and reply.reason == "ret"
        for _ in range(3):
            assert server.add_encoded(b"junk").reason == "msgpack"
        assert server.consecutive_rejections(2) == 5
        assert server.consecutive_rejections("unknown") == 3
        assert server.consecutive_rejections(7) == 0  # never seen
        stats = server.stats()
        assert stats.rejected == 8
        assert stats.rejected_by_reason == {"ret": 5, "msgpack": 3}
        assert stats.rejected_by_worker == {2: 5, "unknown": 3}
        # An accepted chunk ends the worker's run of rejections; the counters keep the totals.
        assert server.add_encoded(good).accepted
        assert server.consecutive_rejections(2) == 0
        assert server.add_encoded(with_ret(np.inf)).accepted is False
        assert server.consecutive_rejections(2) == 1
        assert server.stats().rejected_by_reason["ret"] == 6
    lines = [r.getMessage() for r in caplog.records if r.name == "poaql.replay"]
    assert len(lines) == 2, lines  # one line per reason, not one per chunk
    assert "worker 2" in lines[0] and "ret" in lines[0] and "msgpack" in lines[1]


def test_sampling_gate_holds_learning_starts_and_the_replay_ratio(
    cfg: Config, chunks: list[Chunk]
) -> None:
    server = ReplayServer(cfg)
    ratio, batch = cfg.train.replay_ratio, cfg.train.batch_size
    assert server.learning_starts == 30
    assert server.sample(batch) is None  # empty
    server.add_encoded(encode_chunk(chunks[0]))
    assert server.stats().ego < server.learning_starts <= _n(chunks[0]) + _n(chunks[1])
    assert ratio * server.inserted >= batch  # the ratio alone would allow a batch ...
    assert server.sample(batch) is None  # ... but the replay is below learning_starts
    assert server.drawn == 0 and server.lag() == pytest.approx(ratio * server.inserted)
    server.add_encoded(encode_chunk(chunks[1]))
    assert server.stats().ego >= server.learning_starts
    draws = 0
    while server.drawn + batch <= ratio * server.inserted:
        out = server.sample(batch)
        assert out is not None
        ego, alt = out
        assert ego.ret.shape == (batch,) and alt is not None and alt.ret.shape == (batch,)
        draws += 1
        assert server.drawn == draws * batch
        assert server.lag() == pytest.approx(ratio * server.inserted - server.drawn)
    assert draws == int(ratio * server.inserted) // batch > 0
    # The learner is ahead now: the gate holds it, several times over, without drawing.
    for _ in range(3):
        assert server.sample(batch) is None
    assert server.drawn == draws * batch
    lag = server.lag()
    assert lag == pytest.approx(ratio * server.inserted - server.drawn)
    assert 0 <= lag < batch
    # More samples inserted open the gate again.
    reply = server.add_encoded(encode_chunk(chunks[2]))
    assert reply.lag == pytest.approx(ratio * server.inserted - server.drawn)
    assert server.lag() == pytest.approx(lag + ratio * _n(chunks[2]))
    assert server.sample(batch) is not None
    assert server.stats().drawn == (draws + 1) * batch


def test_drain_returns_progress_then_resets(cfg: Config, chunks: list[Chunk]) -> None:
    server = ReplayServer(cfg)
    for c in chunks[:2]:
        server.add_encoded(encode_chunk(c))
    server.add_encoded(b"junk")  # rejected chunks count nowhere in the progress
    server.sample(cfg.train.batch_size)
    out = server.drain()
    assert out.env_steps == chunks[0].env_steps + chunks[1].env_steps == 24
    assert out.episodes == chunks[0].episodes + chunks[1].episodes
    assert out.inserted == _n(chunks[0]) + _n(chunks[1])
    assert out.chunks == 2
    assert out.drawn_total == server.drawn == cfg.train.batch_size
    again = server.drain()
    assert again == ShardDrain(
        env_steps=0, episodes=[], inserted=0, chunks=0, drawn_total=cfg.train.batch_size
    )
    assert server.stats().inserted == out.inserted  # the totals are not reset
    server.add_encoded(encode_chunk(chunks[2]))
    third = server.drain()
    assert third.env_steps == 12 and third.inserted == _n(chunks[2])
    assert out.episodes and out.episodes is not third.episodes


def test_snapshot_restores_sizes(cfg: Config, chunks: list[Chunk], tmp_path: Path) -> None:
    server = ReplayServer(cfg)
    for c in chunks:
        server.add_encoded(encode_chunk(c))
    server.sample(cfg.train.batch_size)
    snap = tmp_path / "replay"
    server.snapshot(str(snap))
    assert (snap / "ego.arrow").is_file() and (snap / "alt.arrow").is_file()
    restored = ReplayServer(cfg, 0, str(snap))
    s0, s1 = server.stats(), restored.stats()
    assert s1.restored is True and restored.restored
    assert (s1.ego, s1.alt, s1.inserted) == (s0.ego, s0.alt, s0.inserted)
    assert s1.rejected == 0
    # The learner already drew its share of the restored samples: the ratio starts balanced.
    assert restored.drawn == int(s1.inserted * cfg.train.replay_ratio)
    assert restored.sample(cfg.train.batch_size) is None
    for name in ("ego", "alt"):
        a, b = getattr(server.replay, name), getattr(restored.replay, name)
        assert a.names == b.names and a.cursor == b.cursor
        for x, y in zip(a.storage, b.storage, strict=True):
            assert x[: a.size].tobytes() == y[: b.size].tobytes()
    # A restored shard goes on taking chunks.
    assert restored.add_encoded(encode_chunk(chunks[0])).accepted
    assert restored.stats().inserted == s0.inserted + _n(chunks[0])


def _drop_goal_dist(replay: Replay) -> None:
    """Make `replay` hold what a version before goal_dist stored: records without it."""
    for buf in (replay.ego, replay.alt):
        keep = [k for k, n in enumerate(buf.names) if not n.endswith(".goal_dist")]
        assert len(keep) == len(buf.names) - 2  # obs.goal_dist and next_obs.goal_dist
        buf.names = [buf.names[k] for k in keep]
        buf.storage = [buf.storage[k] for k in keep]


def test_a_snapshot_without_goal_dist_fails_on_resume_with_one_line(
    cfg: Config, chunks: list[Chunk], tmp_path: Path
) -> None:
    server = ReplayServer(cfg)
    for c in chunks:
        server.add_encoded(encode_chunk(c))
    _drop_goal_dist(server.replay)
    snap = tmp_path / "replay"
    server.snapshot(str(snap))
    with pytest.raises(SnapshotLayoutError) as info:
        ReplayServer(cfg, 0, str(snap))
    message = str(info.value)
    assert isinstance(info.value, UserError) and isinstance(info.value, ValueError)
    assert "\n" not in message and len(message) < 400, message  # one line for `poaql train`
    assert str(snap) in message and "EgoSamples lacks obs.goal_dist, next_obs.goal_dist" in message
    # What the Ray driver checks before it starts replay actors: the schemas alone.
    with pytest.raises(SnapshotLayoutError, match=r"(ego|alt).arrow .*lacks obs.goal_dist"):
        Replay.check_layout(snap)
    # Not a torn write: an older pair beside it is not loaded in its place.
    (snap / "ego.arrow").rename(snap / "ego.prev.arrow")
    (snap / "alt.arrow").rename(snap / "alt.prev.arrow")
    with pytest.raises(SnapshotLayoutError, match="goal_dist"):
        Replay(100).load(snap)


def test_no_snapshot_means_a_fresh_shard(cfg: Config, tmp_path: Path) -> None:
    for where in (None, str(tmp_path / "missing"), str(tmp_path)):
        server = ReplayServer(cfg, 1, where)
        stats = server.stats()
        assert stats.restored is False and stats.ego == 0 and stats.inserted == 0
        assert stats.shard == 1 and stats.memory == ""


def test_shards_split_capacity_and_learning_starts() -> None:
    cfg = load_config(None, [*SERVER, "runtime.replay_shards=2", "train.learning_starts=40"])
    server = ReplayServer(cfg, 1)
    assert server.learning_starts == 20
    assert server.replay.ego.capacity == 500
    tiny = load_config(None, [*SERVER, "runtime.replay_shards=4", "train.learning_starts=8"])
    assert ReplayServer(tiny).learning_starts == tiny.train.batch_size  # never below a batch


# ---- coordinator ------------------------------------------------------------------------------
def test_one_exploration_schedule_from_start_to_end(cfg: Config) -> None:
    train = replace(cfg.train, epsilon_start=1.0, epsilon_decay=0.25, epsilon_end=0.1)
    assert [epsilon_at(train, n) for n in range(6)] == [1.0, 0.75, 0.5, 0.25, 0.1, 0.1]
    assert epsilon_at(cfg.train, 0) == cfg.train.epsilon_start == 0.8
    # The coordinator and a fresh rollout start where the schedule does.
    assert Coordinator(cfg).latest().epsilon == Rollout(cfg).policy.epsilon == 0.8


def test_publish_keeps_only_newer_versions(cfg: Config) -> None:
    coord = Coordinator(cfg)
    assert coord.latest() == (-1, None, cfg.train.epsilon_start, False)
    coord.publish(3, "w3")
    assert coord.latest() == (3, "w3", cfg.train.epsilon_start, False)
    coord.publish(2, "w2")  # older: ignored
    coord.publish(3, "w3-again")  # same version: ignored
    assert coord.latest()[:2] == (3, "w3")
    coord.publish(7, "w7")
    coord.set_epsilon(0.25)
    coord.stop()
    state = coord.latest()
    assert (state.version, state.weights, state.epsilon, state.stopped) == (7, "w7", 0.25, True)
    status = coord.status()
    assert status["policy_version"] == 7 and status["epsilon"] == 0.25 and status["stopped"]
    coord.reset_version()  # a rebuilt learner group publishes anew
    assert coord.latest()[:2] == (-1, None)


def test_worker_reports_policy_lag_and_restarts(cfg: Config) -> None:
    coord = Coordinator(cfg)
    coord.publish(10, "w")
    coord.report_worker(0, {"env_steps": 100, "policy_version": 7, "pid": 11})
    coord.report_worker(1, {"env_steps": 50, "policy_version": 10})
    coord.report_worker(2, {"env_steps": 5})  # no weights yet: version -1
    rows = {w["worker"]: w for w in coord.status()["workers"]}
    assert rows[0]["policy_lag"] == 3 and rows[1]["policy_lag"] == 0 and rows[2]["policy_lag"] == 11
    assert rows[0]["env_steps"] == 100 and rows[0]["pid"] == 11
    assert all(w["alive"] and w["restarts"] == 0 for w in rows.values())
    assert [w["worker"] for w in coord.status()["workers"]] == [0, 1, 2]  # sorted
    coord.publish(12, "w")
    coord.report_worker(0, {"env_steps": 200, "policy_version": 10})
    assert coord.status()["workers"][0]["policy_lag"] == 2
    coord.report_worker(1, {"env_steps": 55, "policy_version": 10, "pid": 21})
    # One SIGKILL: the driver may see the loop fail twice while Ray brings the actor back ...
    coord.worker_restarted(1)
    coord.worker_restarted(1)
    coord.worker_restarted(5)  # failed before it ever reported
    rows = {w["worker"]: w for w in coord.status()["workers"]}
    assert rows[1]["restarts"] == 0 and rows[1]["alive"] is False
    assert rows[5]["restarts"] == 0 and rows[5]["alive"] is False
    # ... but a restart is a new process: counted once, when the new pid reports.
    coord.report_worker(1, {"env_steps": 60, "policy_version": 12, "pid": 22})
    coord.report_worker(1, {"env_steps": 70, "policy_version": 12, "pid": 22})
    rows = {w["worker"]: w for w in coord.status()["workers"]}
    assert rows[1]["restarts"] == 1 and rows[1]["alive"] is True and rows[1]["policy_lag"] == 0
    assert coord.restart_total() == 1
    coord.workers[0]["last_seen"] = time.time() - 60  # silent for a minute: shown as dead
    assert coord.status()["workers"][0]["alive"] is False


def test_status_rows_are_capped_at_500(cfg: Config) -> None:
    coord = Coordinator(cfg)
    for k in range(620):
        coord.add_row({"env_steps": 10 * k, "loss": float(k)})
    rows = coord.status()["rows"]
    assert len(rows) == 500
    assert rows[0]["env_steps"] == 1200 and rows[-1]["env_steps"] == 6190
    rows.clear()  # status hands out copies
    assert len(coord.status()["rows"]) == 500


def test_status_has_everything_the_page_shows(cfg: Config) -> None:
    coord = Coordinator(cfg)
    coord.report_learner({"updates": 5})
    coord.set_evaluation([{"case": "6x6", "soc": 12.0}])
    status = coord.status()
    assert set(status) >= {
        "name",
        "method",
        "uptime_s",
        "policy_version",
        "epsilon",
        "stopped",
        "workers",
        "learner",
        "rows",
        "evaluation",
    }
    assert status["name"] == cfg.name and status["method"] == "poaql"
    assert status["learner"] == {"updates": 5}
    assert status["evaluation"] == [{"case": "6x6", "soc": 12.0}]
    assert 0 <= status["uptime_s"] < 60


def test_resource_requests_the_cluster_cannot_meet_are_refused_at_start() -> None:
    """Ray would leave such an actor pending forever; the run must stop with one line."""
    from poaql_dist.config import ConfigError, load_config
    from poaql_dist.runtime.distributed import check_resources

    gpu = load_config(None, ["runtime.learner_num_gpus=1"])
    with pytest.raises(
        ConfigError,
        match=r"learner_num_gpus=1 per rank x runtime.learners=1 but the Ray cluster has 0 GPUs",
    ):
        check_resources(gpu, {"CPU": 16.0})
    check_resources(gpu, {"CPU": 16.0, "GPU": 1.0})
    big = load_config(None, ["runtime.worker_cpus=4"])
    with pytest.raises(ConfigError, match="asks for 4 CPUs"):
        check_resources(big, {"CPU": 2.0})
    check_resources(load_config(None, []), {"CPU": 2.0})


def test_one_resource_rule_sums_every_actor_request() -> None:
    """Issue 20: 2 workers + 1 learner + 4 x 0.5 shard CPUs = 5 CPUs; a 4-CPU cluster is refused
    at start (before, Ray left a shard pending and the run hung), and the local Ray instance
    is sized by the same sum."""
    from poaql_dist.config import ConfigError, load_config, resources_needed
    from poaql_dist.runtime.distributed import check_resources

    cfg = load_config(None, ["runtime.workers=2", "runtime.replay_shards=4"])
    assert resources_needed(cfg) == {"CPU": 5.0, "GPU": 0.0}
    with pytest.raises(ConfigError, match=r"ask for 5 CPUs in all .* has 4"):
        check_resources(cfg, {"CPU": 4.0})
    check_resources(cfg, {"CPU": 5.0})
    gpus = load_config(
        None, ["runtime.workers=1", "runtime.learners=2", "runtime.learner_num_gpus=1"]
    )
    assert resources_needed(gpus)["GPU"] == 2.0
