"""The rollout and learner loops without Ray: in-process ports over a real `ReplayServer`
and `Coordinator`, fakes where a test needs to steer lag, stop or failures."""

from __future__ import annotations

import itertools
from typing import Any

import pytest
import torch

from poaql_dist.chunks.wire import encode_chunk
from poaql_dist.config import Config, load_config
from poaql_dist.learning.learner import Learner, Outcome, UpdateResult
from poaql_dist.learning.rollout import Chunk, Rollout
from poaql_dist.runtime import loops
from poaql_dist.runtime.loops import Done, LearnerLoop, PartLost, RolloutLoop
from poaql_dist.runtime.services import ControlState, Coordinator, ReplayServer
from tests import conftest

torch.set_num_threads(1)

TINY = [
    *conftest.TINY,
    *conftest.SMALL_NETS,
    "train.chunk_steps=4",
    "train.batch_size=16",
    "train.replay_capacity=4000",
    "train.learning_starts=32",
]


@pytest.fixture
def cfg() -> Config:
    return load_config(None, TINY)


class LocalShard:
    """A `ReplayPort` over an in-process `ReplayServer`; counts the calls it serves."""

    def __init__(self, server: ReplayServer) -> None:
        self.server = server
        self.adds = 0
        self.lag_calls = 0
        self.samples = 0

    def add_chunk(self, chunk: Chunk) -> Done:
        # Through the wire format, as a Ray port sends it: the shard's validation runs too.
        self.adds += 1
        return Done(self.server.add_encoded(encode_chunk(chunk)))

    def sample(self, batch: int) -> Done:
        self.samples += 1
        return Done(self.server.sample(batch))

    def lag(self) -> float:
        self.lag_calls += 1
        return self.server.lag()


class LocalControl(loops.LocalControl):
    """The runtime's in-process `ControlPort` that raises the stop flag once `stop_after`
    calls of `latest` have been answered (or when told), and records what was published."""

    def __init__(self, coordinator: Coordinator, stop_after: int = 10**9) -> None:
        super().__init__(coordinator)
        self.stop_after = stop_after
        self.calls = 0
        self.published: list[int] = []

    def latest(self) -> ControlState:
        self.calls += 1
        if self.calls > self.stop_after:
            self.coordinator.stop()
        return super().latest()

    def publish(self, version: int, weights: dict[str, Any]) -> None:
        self.published.append(version)
        super().publish(version, weights)


def test_rollout_loop_pushes_chunks_until_stop_and_reports(cfg: Config) -> None:
    server = ReplayServer(cfg)
    shards = [LocalShard(server), LocalShard(server)]
    control = LocalControl(Coordinator(cfg), stop_after=6)
    loop = RolloutLoop(Rollout(cfg), control, shards, worker=3, chunk_steps=4, max_lag=1e9)
    env_steps = loop.run()
    # 6 chunks of 4 steps x 2 envs, pushed to the shards in turn.
    assert env_steps == 6 * 4 * 2 == server.drain().env_steps
    assert [s.adds for s in shards] == [3, 3]
    worker = control.coordinator.status()["workers"][0]
    assert worker["worker"] == 3 and worker["env_steps"] == 48


def test_rollout_loop_pauses_while_the_learner_is_behind(cfg: Config) -> None:
    server = ReplayServer(cfg)
    shard = LocalShard(server)
    control = LocalControl(Coordinator(cfg), stop_after=4)
    naps: list[float] = []

    def sleep(s: float) -> None:
        naps.append(s)
        if len(naps) == 7:  # the learner catches up after 7 polls
            server.drawn = int(server.inserted * cfg.train.replay_ratio)

    loop = RolloutLoop(
        Rollout(cfg), control, [shard], 0, chunk_steps=4, max_lag=0.0, max_inflight=1, sleep=sleep
    )
    loop.run()
    # The first chunk's reply showed lag > 0: paused until the catch-up, polling lag each time.
    assert naps[:7] == [RolloutLoop.POLL_S] * 7
    assert shard.lag_calls >= 7


def test_rollout_loop_adopts_weights_also_of_an_older_version(cfg: Config) -> None:
    """A learner group rebuilt from a checkpoint publishes an older version: adopt it."""
    coordinator = Coordinator(cfg)
    weights = Learner(cfg).weights()[1]
    coordinator.publish(50, weights)
    control = LocalControl(coordinator, stop_after=2)
    rollout = Rollout(cfg)
    RolloutLoop(rollout, control, [LocalShard(ReplayServer(cfg))], 0, 4, 1e9).run()
    assert rollout.version == 50
    coordinator.reset_version()
    coordinator.publish(20, weights)
    coordinator.stopped = False
    RolloutLoop(
        rollout, LocalControl(coordinator, 1), [LocalShard(ReplayServer(cfg))], 0, 4, 1e9
    ).run()
    assert rollout.version == 20


class LostShard:
    def add_chunk(self, chunk: Chunk):
        return self

    def result(self):
        raise PartLost("gone")

    def sample(self, batch: int):
        raise PartLost("gone")

    def lag(self) -> float:
        raise PartLost("gone")


def test_rollout_loop_survives_a_lost_shard(cfg: Config) -> None:
    control = LocalControl(Coordinator(cfg), stop_after=3)
    assert RolloutLoop(Rollout(cfg), control, [LostShard()], 0, 4, 0.0).run() == 3 * 4 * 2


def _filled(cfg: Config, chunks: int = 6) -> ReplayServer:
    server = ReplayServer(cfg)
    rollout = Rollout(cfg)
    for _ in range(chunks):
        server.add_chunk(rollout.collect(cfg.train.chunk_steps, 0.8))
    return server


def test_learner_loop_updates_within_the_ratio_gate_and_publishes(cfg: Config) -> None:
    server = _filled(cfg)
    budget = int(server.inserted * cfg.train.replay_ratio) // cfg.train.batch_size
    control = LocalControl(Coordinator(cfg))
    ticks = iter(range(10**6))
    loop = LearnerLoop(
        Learner(cfg),
        control,
        [LocalShard(server)],
        batch=cfg.train.batch_size,
        sync_every=2,
        clock=lambda: next(ticks) * 0.01,  # 10 ms per clock read: a stop check every ~50
        sleep=lambda s: control.coordinator.stop(),  # it only naps once the gate is closed
    )
    updates = loop.run()
    # Exactly the batches the gate admits (drawn <= ratio x inserted), then it stops.
    assert updates == budget
    assert server.drawn == budget * cfg.train.batch_size
    assert control.published[0] == 0  # rank 0 publishes the initial weights ...
    assert control.published[1:] == list(range(2, budget + 1, 2))  # ... then every 2 updates


def test_learner_loop_skips_bad_updates_without_publishing(cfg: Config) -> None:
    server = _filled(cfg)
    server.replay.ego.storage[server.replay.ego.names.index("ret")][:] = float("nan")
    control = LocalControl(Coordinator(cfg), stop_after=3)
    learner = Learner(cfg)
    seen: list[UpdateResult] = []
    loop = LearnerLoop(
        learner, control, [LocalShard(server)], cfg.train.batch_size, 1,
        on_update=lambda m, n: seen.append(m),
        clock=iter(range(10**6)).__next__,
    )  # fmt: skip
    loop.run()
    assert seen and all(r == UpdateResult(Outcome.SKIPPED) for r in seen)
    assert learner.updates == 0 and control.published == [0]


def test_serial_parts_run_the_loops(cfg: Config) -> None:
    """The serial mode publishes through the learner loop every sync_every updates and the
    rollout loop adopts the newest version before each chunk, as Ray's actors do."""
    from dataclasses import replace

    from poaql_dist.runtime.driver import Counters, SerialParts

    cfg = replace(cfg, runtime=replace(cfg.runtime, sync_every=3))
    parts = SerialParts(cfg, Counters())
    assert parts.coordinator.version == parts.rollout.version == 0  # published at the start
    versions = []
    for _ in range(12):
        parts.step(0.5)
        versions.append((parts.learner.updates, parts.coordinator.version, parts.rollout.version))
    updates, published, _ = versions[-1]
    assert updates > 6 and published == updates - updates % 3
    for (_, published_before, _), (_, _, acting_now) in itertools.pairwise(versions):
        assert acting_now == published_before  # adopted at the start of the next chunk
