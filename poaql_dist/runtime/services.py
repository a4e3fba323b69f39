"""The plain classes the Ray actors host: replay server, coordinator, their bookkeeping, and
the typed replies the driver polls (`ShardDrain`, `ShardStats`, `LearnerDrain`).

Nothing here imports Ray; `ray_actors.py` wraps these classes and adds only the remote calls,
so tests drive them directly.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

from poaql_dist import metric_names as mn
from poaql_dist.chunks.wire import WireError, decode_chunk
from poaql_dist.config import Config
from poaql_dist.env.batched import EpisodeStats
from poaql_dist.learning.replay import Replay
from poaql_dist.learning.rollout import Chunk, epsilon_at

log = logging.getLogger("poaql.replay")


@dataclass(frozen=True)
class AddReply:
    """A replay shard's answer to one chunk (`ReplayServer.add_encoded` / `add_chunk`)."""

    accepted: bool
    lag: float
    """The shard's lag after it (the rollout loop's backpressure reads it)."""
    reason: str = ""
    """Why it was rejected: the `WireError.reason` (empty when accepted)."""
    error: str = ""
    """The rejection's one-line message (empty when accepted)."""


@dataclass(frozen=True)
class ShardDrain:
    """What a replay shard took in since its previous drain (`ReplayServer.drain`)."""

    env_steps: int = 0
    """Env steps of the chunks it accepted."""
    episodes: list[EpisodeStats] = field(default_factory=list)
    """The episodes those chunks finished, in arrival order."""
    inserted: int = 0
    """Egoistic samples they inserted."""
    chunks: int = 0
    """Chunks accepted (rejected ones count nowhere here)."""
    drawn_total: int = 0
    """Samples drawn from the shard since it started (not reset by a drain)."""


@dataclass(frozen=True)
class ShardStats:
    """A replay shard's totals (`ReplayServer.stats`): sizes, the ratio gate's counts, and the
    rejected chunks the supervisor reads (`Supervisor.rejected_workers`)."""

    shard: int
    """The shard's index."""
    ego: int
    """Egoistic samples it holds."""
    alt: int
    """Altruistic samples it holds."""
    inserted: int
    """Egoistic samples inserted since it started (a restored shard: since the snapshot's run
    started)."""
    drawn: int
    """Samples drawn (the ratio gate's count)."""
    rejected: int
    """Chunks rejected."""
    rejected_by_reason: dict[str, int]
    """Rejected chunks by `WireError.reason`."""
    rejected_by_worker: dict[int | str, int]
    """Rejected chunks by sender: chunk worker id, or 'unknown' where it could not be read."""
    rejection_streaks: dict[int | str, int]
    """Each sender's current run of rejections (0 after an accepted chunk)."""
    restored: bool
    """Whether it started from a snapshot."""
    memory: str
    """The replay's memory estimate line ('' while it holds nothing)."""


@dataclass(frozen=True)
class LearnerDrain:
    """What a learner rank did since its previous drain (`ray_actors` `_LearnerRank.drain`)."""

    rank: int
    """The rank in the learner group."""
    pid: int
    """Its process id."""
    node: str
    """Its Ray node id."""
    updates: int
    """Updates it stepped."""
    skipped: int
    """Updates it skipped (a non-finite loss or gradient)."""
    drawn: float
    """Samples it drew: a batch per update, stepped or skipped."""
    metrics: list[dict[str, float]]
    """The metrics of each stepped update, in order."""
    updates_total: int
    """Updates stepped since the learner started (a restored one: since its run started)."""
    skipped_total: int
    """Updates skipped since the learner started."""
    idle_fraction: float
    """The share of its loop's time spent waiting for batches (NaN before the loop ran)."""


class ReplayServer:
    """A replay shard fed with encoded chunks, gating sampling to hold the replay ratio.

    `sample` returns None (the learner waits) until the shard holds `learning_starts` samples
    and while the learner is ahead: drawn + batch > replay_ratio x inserted. Workers ask `lag`
    and pause while drawn lags far behind ratio x inserted (the learner is behind).
    """

    def __init__(self, cfg: Config, shard: int = 0, snapshot_dir: str | None = None) -> None:
        self.cfg = cfg
        self.shard = shard
        shards = cfg.runtime.replay_shards
        self.replay = Replay(
            max(cfg.train.batch_size, cfg.train.replay_capacity // shards),
            seed=cfg.train.seed + shard,
        )
        self.learning_starts = max(cfg.train.batch_size, cfg.train.learning_starts // shards)
        self.inserted = 0
        self.drawn = 0
        self.rejected = 0
        # Rejected chunks by reason and by sender (worker id, or 'unknown' when the metadata
        # could not be read), and each sender's current run of rejections (0 after an accept).
        self.rejected_by_reason: Counter[str] = Counter()
        self.rejected_by_worker: Counter[int | str] = Counter()
        self._consecutive: dict[int | str, int] = {}
        self.restored = False
        self._pending = ShardDrain()  # what the next drain returns
        if snapshot_dir and Replay.has_snapshot(snapshot_dir):
            self.restore(snapshot_dir)

    def restore(self, snapshot_dir: str | Path) -> None:
        """Load a replay snapshot; the ratio gate restarts caught up (drawn = ratio x
        inserted), so a resumed run neither bursts updates nor waits for new samples."""
        self.replay.load(snapshot_dir)
        self.inserted = self.replay.ego.inserted
        self.drawn = int(self.inserted * self.cfg.train.replay_ratio)
        self.restored = True

    def add_encoded(self, payload: bytes) -> AddReply:
        try:
            chunk = decode_chunk(self.cfg, payload)
        except WireError as exc:
            self._count_rejection(exc)
            return AddReply(False, self.lag(), reason=exc.reason, error=str(exc))
        self._consecutive[chunk.worker] = 0
        return self.add_chunk(chunk)

    def add_chunk(self, chunk: Chunk) -> AddReply:
        """Insert a decoded (or in-process) chunk; the serial mode calls this directly."""
        self.replay.add(chunk.ego, chunk.alt)
        n = int(chunk.ego.ret.shape[0]) if chunk.ego is not None else 0
        self.inserted += n
        p = self._pending
        self._pending = replace(
            p,
            env_steps=p.env_steps + chunk.env_steps,
            episodes=[*p.episodes, *chunk.episodes],
            inserted=p.inserted + n,
            chunks=p.chunks + 1,
        )
        return AddReply(True, self.lag())

    def _count_rejection(self, exc: WireError) -> None:
        worker: int | str = "unknown" if exc.worker is None else exc.worker
        self.rejected += 1
        first = exc.reason not in self.rejected_by_reason
        self.rejected_by_reason[exc.reason] += 1
        self.rejected_by_worker[worker] += 1
        self._consecutive[worker] = self._consecutive.get(worker, 0) + 1
        if first:  # one line per reason: a flood of bad chunks must not flood the log
            log.warning(
                "replay shard %d: rejected a chunk from worker %s: %s (further '%s' "
                "rejections are only counted: stats().rejected_by_reason)",
                self.shard, worker, exc, exc.reason,
            )  # fmt: skip

    def consecutive_rejections(self, worker: int | str) -> int:
        """Chunks of `worker` rejected in a row since its last accepted one."""
        return self._consecutive.get(worker, 0)

    @staticmethod
    def max_lag(cfg: Config) -> int:
        """The `lag` past which rollout workers pause: runtime.max_replay_lag batches."""
        return cfg.runtime.max_replay_lag * cfg.train.batch_size

    def lag(self) -> float:
        """Samples the learner is behind the target ratio (positive: workers are ahead)."""
        return self.cfg.train.replay_ratio * self.inserted - self.drawn

    def sample(self, batch: int) -> Any:
        if (
            self.replay.ego.size < self.learning_starts
            or self.drawn + batch > self.cfg.train.replay_ratio * self.inserted
        ):
            return None
        self.drawn += batch
        return self.replay.sample(batch)

    def drain(self) -> ShardDrain:
        """Progress since the last drain (env steps, episodes, inserted samples)."""
        out, self._pending = replace(self._pending, drawn_total=self.drawn), ShardDrain()
        return out

    def stats(self) -> ShardStats:
        return ShardStats(
            shard=self.shard,
            ego=self.replay.ego.size,
            alt=self.replay.alt.size,
            inserted=self.inserted,
            drawn=self.drawn,
            rejected=self.rejected,
            rejected_by_reason=dict(self.rejected_by_reason),
            rejected_by_worker=dict(self.rejected_by_worker),
            rejection_streaks=dict(self._consecutive),
            restored=self.restored,
            memory=self.replay.memory_estimate() if self.replay.ego.storage else "",
        )

    def snapshot(self, directory: str) -> None:
        self.replay.save(directory)


class ControlState(NamedTuple):
    """What a worker or learner rank asks the coordinator for before each chunk or check."""

    version: int
    """The newest published policy version (-1 before the first publication)."""
    weights: Any
    """The weights' handle, as the control port published it (in-process the arrays, on Ray
    an object ref; `ControlPort.fetch` reads it); None before the first publication."""
    epsilon: float
    stopped: bool


class Coordinator:
    """Latest weights, exploration rate, stop flag, and everything the status page shows."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.lock = threading.Lock()
        self.version = -1
        self.weights: Any = None
        self.epsilon = epsilon_at(cfg.train, 0)
        self.stopped = False
        self.workers: dict[int, dict[str, Any]] = {}
        self.learner: dict[str, Any] = {}
        self.rows: list[dict[str, Any]] = []
        self.evaluation: list[dict[str, Any]] = []
        self.rejected: dict[str, int] = {}
        self.started = time.time()

    # weights and control --------------------------------------------------------------------
    def publish(self, version: int, weights: Any) -> None:
        """Keep `weights` (a handle, see `ControlState.weights`) if `version` is newer."""
        with self.lock:
            if version > self.version:
                self.version, self.weights = version, weights

    def latest(self) -> ControlState:
        with self.lock:
            return ControlState(self.version, self.weights, self.epsilon, self.stopped)

    def set_epsilon(self, epsilon: float) -> None:
        self.epsilon = epsilon

    def stop(self) -> None:
        self.stopped = True

    # reports -----------------------------------------------------------------------------------
    def report_worker(self, worker: int, stats: dict[str, Any]) -> None:
        """A worker's progress. A new process id for a worker counts one restart: however
        many times its loop failed while Ray brought the actor back, one kill is one restart."""
        with self.lock:
            entry = self.workers.setdefault(worker, {"restarts": 0})
            old_pid, new_pid = entry.get("pid"), stats.get("pid")
            if old_pid is not None and new_pid is not None and new_pid != old_pid:
                entry["restarts"] += 1
            entry.update(stats, alive=True, last_seen=time.time())
            entry["policy_lag"] = max(0, self.version - int(stats.get("policy_version", -1)))

    def worker_restarted(self, worker: int) -> None:
        """The driver saw a worker's loop fail: shown as not alive until it reports again."""
        with self.lock:
            self.workers.setdefault(worker, {"restarts": 0})["alive"] = False

    def restart_total(self) -> int:
        with self.lock:
            return sum(int(w["restarts"]) for w in self.workers.values())

    def reset_version(self) -> None:
        """A rebuilt learner group restarts from a checkpoint's (older) policy version."""
        with self.lock:
            self.version, self.weights = -1, None

    def report_learner(self, stats: dict[str, Any]) -> None:
        """The learner side: `ranks` (one entry per rank), group rebuilds, quality reached."""
        with self.lock:
            self.learner.update(stats)

    def add_row(self, row: dict[str, Any]) -> None:
        with self.lock:
            self.rows.append(row)
            del self.rows[:-500]

    def set_evaluation(self, table: list[dict[str, Any]]) -> None:
        with self.lock:
            self.evaluation = table

    def set_rejected(self, by_reason: dict[str, int]) -> None:
        """Rejected chunks per reason, over all replay shards (the status page's table)."""
        with self.lock:
            self.rejected = dict(by_reason)

    def status(self) -> dict[str, Any]:
        with self.lock:
            now = time.time()
            workers = []
            for k, w in sorted(self.workers.items()):
                alive = bool(w.get("alive")) and now - w.get("last_seen", 0) < 30
                workers.append({"worker": k, **w, "alive": alive})
            return {
                "name": self.cfg.name,
                "method": self.cfg.train.method,
                "uptime_s": now - self.started,
                "policy_version": self.version,
                "epsilon": self.epsilon,
                "stopped": self.stopped,
                "workers": workers,
                "learner": dict(self.learner),
                "rows": list(self.rows),
                "evaluation": list(self.evaluation),
                "rejected": dict(self.rejected),
                "targets": self._targets(),
            }

    def _targets(self) -> dict[str, float]:
        """The quality target's thresholds by metrics key: the status page draws them as
        lines on the periodic evaluation's charts."""
        from poaql_dist.config import ConfigError, parse_quality_target

        try:
            target = parse_quality_target(self.cfg.train.quality_target, self.cfg.train.method)
        except ConfigError:
            return {}
        if target is None:
            return {}
        keys = {mn.EVAL_SOC: target.soc, mn.EVAL_COMPLETE_RATE: target.complete,
                mn.EVAL_SUCCESS_RATE: target.success}  # fmt: skip
        return {k: v for k, v in keys.items() if v is not None}
