"""The loops that rollout workers and learner ranks run, as plain classes over small ports.

A loop talks to the rest of the system only through a `ControlPort` (the coordinator: weights,
exploration rate, stop flag, reports) and `ReplayPort`s (replay shards). `ray_actors.py` hands
in ports backed by actor handles; tests hand in ports backed by in-process `Coordinator` and
`ReplayServer` objects, so the backpressure, prefetch and stop logic is tested without Ray.

A remote call returns a `Pending` whose `result()` blocks; a part that died (a replay shard
Ray is restarting) raises `PartLost` there, and the loops carry on without it. The driver's
handles on the actors (`ray_actors`: shards' stats, drains, snapshots) answer with a `Pending`
too, so it asks every shard before it waits on any.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Generic, Protocol, TypeVar, cast

from poaql_dist.learning.learner import Learner, Outcome, UpdateResult
from poaql_dist.learning.rollout import Chunk, Rollout
from poaql_dist.runtime.services import ControlState

if TYPE_CHECKING:
    from poaql_dist.runtime.services import Coordinator, ReplayServer


class PartLost(RuntimeError):
    """The part behind a port died (Ray restarts it); the call's result is lost."""


_T = TypeVar("_T")
_T_co = TypeVar("_T_co", covariant=True)


class Pending(Protocol[_T_co]):
    def result(self) -> _T_co:
        """The call's value, waiting for it."""
        ...


class ReplayPort(Protocol):
    def add_chunk(self, chunk: Chunk) -> Pending:
        """Insert a chunk: a Ray port sends it in the versioned wire format (`wire.py`), an
        in-process one hands the object over."""
        ...

    def sample(self, batch: int) -> Pending: ...

    def lag(self) -> float: ...


class ControlPort(Protocol):
    def latest(self) -> ControlState:
        """The control state (its weights: a handle for `fetch`, None before the first
        publication)."""
        ...

    def fetch(self, handle: Any) -> dict[str, Any]:
        """The weights behind a handle from `latest`."""
        ...

    def publish(self, version: int, weights: dict[str, Any]) -> None: ...

    def report_worker(self, worker: int, stats: dict[str, Any]) -> None: ...


@dataclass
class Done(Generic[_T]):
    """A `Pending` that is already resolved (in-process ports, tests' fake handles)."""

    value: _T

    def result(self) -> _T:
        return self.value


class LocalReplayPort:
    """A `ReplayPort` over an in-process `ReplayServer` (the serial mode; tests)."""

    def __init__(self, server: ReplayServer) -> None:
        self.server = server

    def add_chunk(self, chunk: Chunk) -> Done:
        return Done(self.server.add_chunk(chunk))

    def sample(self, batch: int) -> Done:
        return Done(self.server.sample(batch))

    def lag(self) -> float:
        return self.server.lag()


class LocalControl:
    """A `ControlPort` over an in-process `Coordinator`: weights are handed over as they are."""

    def __init__(self, coordinator: Coordinator) -> None:
        self.coordinator = coordinator

    def latest(self) -> ControlState:
        return self.coordinator.latest()

    def fetch(self, handle: Any) -> dict[str, Any]:
        return cast("dict[str, Any]", handle)

    def publish(self, version: int, weights: dict[str, Any]) -> None:
        self.coordinator.publish(version, weights)

    def report_worker(self, worker: int, stats: dict[str, Any]) -> None:
        self.coordinator.report_worker(worker, stats)


class RolloutLoop:
    """Collect chunks and push them to the shards in turn, at most `max_inflight` pushes
    outstanding (backpressure); adopt the newest weights between chunks; pause while the
    learner is more than `max_lag` samples behind the replay ratio."""

    POLL_S = 0.02  # lag polls while paused
    STOP_EVERY = 25  # ... and a stop-flag check every 25 polls (half a second)

    def __init__(
        self,
        rollout: Rollout,
        control: ControlPort,
        shards: Sequence[ReplayPort],
        worker: int,
        chunk_steps: int,
        max_lag: float,
        max_inflight: int = 2,
        node: str = "",
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.rollout = rollout
        self.control = control
        self.shards = shards
        self.worker = worker
        self.chunk_steps = chunk_steps
        self.max_lag = max_lag
        self.max_inflight = max_inflight
        self.node = node
        self.sleep = sleep
        self.env_steps = 0
        self.pushes = 0
        self._inflight: deque[tuple[ReplayPort, Pending]] = deque()

    def step(self) -> Chunk | None:
        """One chunk: adopt the newest weights, collect at the coordinator's epsilon, push it
        (waiting on the oldest push beyond `max_inflight`). None once the coordinator says
        stop (nothing collected)."""
        latest = self.control.latest()
        if latest.stopped:
            return None
        self.adopt(latest)
        chunk = self.rollout.collect(self.chunk_steps, latest.epsilon)
        shard = self.shards[self.pushes % len(self.shards)]
        self._inflight.append((shard, shard.add_chunk(chunk)))
        self.pushes += 1
        self.env_steps += chunk.env_steps
        self.control.report_worker(
            self.worker,
            {
                "env_steps": self.env_steps,
                "policy_version": self.rollout.version,
                "pid": os.getpid(),
                "node": self.node,
            },
        )
        while len(self._inflight) >= self.max_inflight:
            self._settle(*self._inflight.popleft())
        return chunk

    def adopt(self, latest: ControlState | None = None) -> None:
        """Act with the newest published weights (`latest`: a reply of `control.latest()`
        already at hand)."""
        state = latest or self.control.latest()
        # `!=`, not `>`: a learner group rebuilt from a checkpoint publishes an older version.
        if state.version != self.rollout.version and state.weights is not None:
            self.rollout.set_weights(state.version, self.control.fetch(state.weights))

    def run(self) -> int:
        """Until the coordinator says stop; returns the env steps collected."""
        while self.step() is not None:
            pass
        while self._inflight:
            try:
                self._inflight.popleft()[1].result()
            except PartLost:
                pass
        return self.env_steps

    def _settle(self, shard: ReplayPort, pending: Pending) -> None:
        try:
            lag = float(pending.result().lag)
        except PartLost:
            return  # the shard restarted: that chunk is lost, training goes on
        polls = 0
        while lag > self.max_lag:  # the learner draws too few: wait for it
            self.sleep(self.POLL_S)
            polls += 1
            if polls % self.STOP_EVERY == 0 and self.control.latest().stopped:
                return
            try:
                lag = shard.lag()
            except PartLost:
                return


class LearnerLoop:
    """Update on batches from the shards (`prefetch` sample requests always in flight, taken
    from the shards in turn) until the coordinator says stop.

    With several ranks every update is a collective: a rank that sees the stop flag joins the
    others' next collective with `Learner.leave`, so all ranks leave after the same update and
    none waits on a collective forever. Rank 0 publishes weights every `sync_every` updates.
    """

    STOP_CHECK_S = 0.5
    EMPTY_WAIT_S = 0.005  # a shard had no batch yet (learning_starts, or the ratio gate)

    def __init__(
        self,
        learner: Learner,
        control: ControlPort,
        shards: Sequence[ReplayPort],
        batch: int,
        sync_every: int,
        prefetch: int = 2,
        on_update: Callable[[UpdateResult, float], None] | None = None,
        lock: AbstractContextManager[Any] | None = None,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.learner = learner
        self.control = control
        self.shards = shards
        self.batch = batch
        self.sync_every = sync_every
        self.prefetch = prefetch
        self.on_update = on_update
        # Held during each update so that weights and state reads from other threads (the
        # actor serves them concurrently) never see a half-stepped network.
        self.lock = lock or nullcontext()
        self.clock = clock
        self.sleep = sleep
        self.idle_s = 0.0
        self.busy_s = 0.0
        self.requests = 0

    def publish(self) -> int:
        version, weights = self.learner.weights()
        self.control.publish(version, weights)
        return version

    def run(self) -> int:
        """Returns the learner's update count when it stops."""
        if self.learner.rank == 0:
            self.publish()
        pending: deque[Pending] = deque()
        for _ in range(self.prefetch):
            pending.append(self._request())
        last_check = self.clock()
        while True:
            if self.clock() - last_check > self.STOP_CHECK_S:
                last_check = self.clock()
                if self.control.latest().stopped:
                    with self.lock:
                        self.learner.leave()
                    break
            wait_start = self.clock()
            try:
                batch = pending.popleft().result()
            except PartLost:
                batch = None
                self.sleep(0.2)  # the shard is restarting
            pending.append(self._request())
            if batch is None:
                self.sleep(self.EMPTY_WAIT_S)
                self.idle_s += self.clock() - wait_start
                continue
            busy_start = self.clock()
            self.idle_s += busy_start - wait_start
            if self.learn(batch).outcome is Outcome.STOPPED:
                break
            self.busy_s += self.clock() - busy_start
        return self.learner.updates

    def learn(self, batch: tuple[Any, Any]) -> UpdateResult:
        """One update on a batch: report it, and (rank 0) publish every `sync_every` stepped
        updates. The serial mode calls this for each batch its replay admits."""
        with self.lock:
            result = self.learner.update(*batch)
        if result.outcome is Outcome.STOPPED:
            return result
        if self.on_update is not None:
            self.on_update(result, float(self.batch))
        if (
            self.learner.rank == 0
            and result.stepped
            and self.learner.updates % self.sync_every == 0
        ):
            self.publish()
        return result

    def _request(self) -> Pending:
        shard = self.shards[self.requests % len(self.shards)]
        self.requests += 1
        try:
            return shard.sample(self.batch)
        except PartLost:
            return Done(None)
