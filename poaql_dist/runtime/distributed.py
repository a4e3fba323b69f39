"""The distributed mode: the same driver loop (`Trainer`) with parts that run as Ray actors.

`RayParts.step` does not act or learn itself: rollout workers and the learner run on their
own; each call waits a poll interval, then gathers what happened (env steps and episodes from
the replay shards, updates and losses from the learner), restarts failed actor loops as the
plain `Supervisor` decides, and feeds the status page. It reaches the actors through the plain
handles of `ray_actors` (`RayActors`) and makes no Ray call itself, so tests hand it fakes
(tests/test_supervisor.py).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from poaql_dist.config import Config, ConfigError, resources_needed
from poaql_dist.runtime.driver import Counters, Trainer
from poaql_dist.runtime.loops import Pending
from poaql_dist.runtime.parts import Progress
from poaql_dist.runtime.services import ShardStats
from poaql_dist.runtime.supervisor import Rebuild, Supervisor

if TYPE_CHECKING:
    from poaql_dist.runtime.ray_actors import (
        CoordinatorHandle,
        LearnerGroup,
        LearnerRankHandle,
        RayCluster,
        RolloutWorkerHandle,
        RunCall,
        ShardHandle,
    )

_T = TypeVar("_T")


def check_resources(cfg: Config, available: dict[str, float]) -> None:
    """Refuse at start what Ray would otherwise leave pending forever: actors that ask, in all
    (`config.resources_needed`) or one by one, for more GPUs or CPUs than the cluster has are
    never all scheduled, and the run would hang."""
    rt = cfg.runtime
    needed = resources_needed(cfg)
    gpus = available.get("GPU", 0.0)
    if needed["GPU"] > gpus + 1e-9:
        raise ConfigError(
            f"runtime.learner_num_gpus={rt.learner_num_gpus:g} per rank x runtime.learners="
            f"{rt.learners} but the Ray cluster has "
            f"{gpus:g} GPUs: use a GPU node (deploy/cluster-aws.yaml ray.head.gpu) or set it to 0"
        )
    cpus = available.get("CPU", 0.0)
    biggest = max(rt.worker_cpus, rt.learner_cpus, rt.replay_cpus)
    if biggest > cpus + 1e-9:
        raise ConfigError(
            f"an actor asks for {biggest:g} CPUs (runtime.worker_cpus / learner_cpus / "
            f"replay_cpus) but the Ray cluster has {cpus:g}"
        )
    if needed["CPU"] > cpus + 1e-9:
        raise ConfigError(
            f"the actors ask for {needed['CPU']:g} CPUs in all ({rt.workers} workers x "
            f"{rt.worker_cpus:g} + {rt.learners} learner ranks x {rt.learner_cpus:g} + "
            f"{rt.replay_shards} replay shards x {rt.replay_cpus:g}) but the Ray cluster has "
            f"{cpus:g}: Ray would leave some pending forever (lower runtime.workers, learners "
            "or replay_shards, or add nodes)"
        )


@dataclass
class RayActors:
    """A run's actors as `RayParts` reaches them: the plain handles of `ray_actors`
    (`start_on_ray`), or fakes with the same methods (tests)."""

    cluster: RayCluster
    coordinator: CoordinatorHandle
    shards: list[ShardHandle]
    workers: list[RolloutWorkerHandle]
    group: LearnerGroup
    """The learner ranks: `RayParts` builds them (at `restore`, else at its first `step`) and
    rebuilds them after a failure."""


def start_on_ray(cfg: Config, run_dir: Path, resume: bool) -> RayActors:
    """Join or start Ray, refuse a run the cluster cannot hold, and start its actors."""
    from poaql_dist.runtime import ray_actors  # imports Ray: only the Ray mode pays for it

    cluster = ray_actors.RayCluster(cfg)
    if cluster.dashboard_url:
        print(f"Ray dashboard: http://{cluster.dashboard_url}", file=sys.stderr)
    check_resources(cfg, cluster.resources())
    if resume:
        # A shard that cannot load its snapshot would fail inside Ray and be restarted
        # forever: refuse here, with the one-line error, before any actor starts.
        from poaql_dist.learning.replay import Replay

        replay_root = Path(run_dir) / "replay"
        for snap in (replay_root, *sorted(replay_root.glob("shard-*"))):
            Replay.check_layout(snap)
    coordinator, shards, workers = ray_actors.start_actors(cfg, run_dir, resume=resume)
    group = ray_actors.LearnerGroup(cfg, coordinator, shards)
    return RayActors(cluster, coordinator, shards, workers, group)


def _results(pending: Sequence[Pending[_T]]) -> list[_T]:
    """The answers to calls already sent to every shard (they ran meanwhile)."""
    return [p.result() for p in pending]


class RayParts:
    """The driver's parts on Ray: actors polled every `poll_s` seconds, their failures handled
    as the plain `Supervisor` decides.

    `RayParts(cfg, counters, run_dir)` starts the actors on Ray (`start_on_ray`; a run with
    env steps counted is a resumed one); `actors` hands in handles made elsewhere, e.g. a test's
    plain fakes.
    """

    def __init__(
        self,
        cfg: Config,
        counters: Counters,
        run_dir: Path,
        actors: RayActors | None = None,
        poll_s: float = 1.0,
    ) -> None:
        self.cfg = cfg
        self.counters = counters
        self.run_dir = run_dir
        self.poll_s = poll_s
        if actors is None:
            actors = start_on_ray(cfg, run_dir, resume=counters.env_steps > 0)
        self.cluster = actors.cluster
        self.coordinator = actors.coordinator
        self.shards = actors.shards
        self.workers = actors.workers
        self.group = actors.group
        self.worker_runs: dict[int, RunCall] = {}
        self.learner_runs: list[RunCall] = []
        self.supervisor = Supervisor(
            workers=len(self.workers),
            ranks=cfg.runtime.learners,
            max_rejected_chunks=cfg.runtime.max_rejected_chunks,
        )
        self.rank_stats: list[dict[str, Any]] = [{} for _ in range(cfg.runtime.learners)]
        self.last_idle = float("nan")
        self.last_drain = time.perf_counter()
        self.url = self.coordinator.url()
        print(f"status page: {self.url}  (JSON: {self.url}api/status)", file=sys.stderr)
        self._state: dict[str, Any] | None = None  # set by restore() on a resumed run
        self._launched = False

    @property
    def learners(self) -> list[LearnerRankHandle]:
        return self.group.ranks

    @property
    def learner(self) -> LearnerRankHandle:
        """Rank 0: it publishes weights and its state is the run's checkpoint."""
        return self.group.ranks[0]

    @property
    def learner_restarts(self) -> int:
        """Rebuilds of the learner group after a failure."""
        return max(0, self.group.builds - 1)

    @property
    def restarts(self) -> dict[int, int]:
        """Rollout worker restarts, one per new process (the coordinator counts pids)."""
        status = self.coordinator.status()
        counted = {int(w["worker"]): int(w.get("restarts", 0)) for w in status["workers"]}
        return {w: counted.get(w, 0) for w in range(len(self.workers))}

    def _launch(self) -> None:
        if not self.group.ranks:
            self.group.build(self._state)
        self.learner_runs = [rank.run() for rank in self.learners]
        for w, worker in enumerate(self.workers):
            self.worker_runs[w] = worker.run()
        self._launched = True

    def restore(self, learner_state: dict[str, Any], replay_dir: Path) -> None:
        # The shards restore themselves from run_dir/replay when they start; the learner
        # group starts from this state (rank 0 gets it and broadcasts it).
        self._state = {"learner": learner_state}
        self.group.build(self._state)

    def _supervise(self) -> None:
        for w, run in list(self.worker_runs.items()):
            how = run.ended()
            if how is not None and self.supervisor.worker_ended(w, how):
                print(f"rollout worker {w} failed ({how.value}); Ray restarts it", file=sys.stderr)
                self.coordinator.worker_restarted(w)
                self.worker_runs[w] = self.workers[w].run()
        ended = [(rank, how) for rank, run in enumerate(self.learner_runs)
                 if (how := run.ended()) is not None]  # fmt: skip
        rebuild = self.supervisor.ranks_ended(ended, self.group.builds)
        if rebuild is not None:
            self._rebuild_group(rebuild)

    def _rebuild_group(self, rebuild: Rebuild) -> None:
        """End every rank, rebuild the group from the latest checkpoint, relaunch."""
        from poaql_dist.runtime.checkpoint import load_latest

        print(
            f"learner rank(s) {', '.join(map(str, rebuild.dead))} failed; rebuilding the group "
            f"of {self.cfg.runtime.learners} from the latest checkpoint",
            file=sys.stderr,
        )
        self.group.kill()
        ckpt_dir = self.run_dir / "checkpoints"
        state = load_latest(ckpt_dir) if any(ckpt_dir.glob("ckpt-*.pt")) else self._state
        self.coordinator.reset_version()
        self.group.build(state)
        self.learner_runs = [rank.run() for rank in self.learners]

    def _restart_rejected_workers(self, stats: list[ShardStats]) -> None:
        """Restart the workers the supervisor names for their rejected chunks: Ray brings up
        a fresh process, which the coordinator counts as one restart when it reports."""
        restart = self.supervisor.rejected_workers(stats)
        self.coordinator.set_rejected(self.supervisor.rejected_by_reason)
        for w in restart:
            print(
                f"rollout worker {w}: its last chunks were all rejected (reasons so far: "
                f"{self.supervisor.rejected_by_reason}); restarting it",
                file=sys.stderr,
            )
            self.coordinator.worker_restarted(w)
            self.workers[w].restart()

    def step(self, epsilon: float) -> Progress:
        if not self._launched:
            self._launch()
        self.coordinator.set_epsilon(epsilon)
        time.sleep(self.poll_s)
        self._supervise()
        self._restart_rejected_workers(_results([s.stats() for s in self.shards]))
        prog = Progress()
        for took in _results([s.drain() for s in self.shards]):
            prog.env_steps += took.env_steps
            prog.episodes.extend(took.episodes)
            prog.samples_inserted += took.inserted
        now = time.perf_counter()
        dt, self.last_drain = max(now - self.last_drain, 1e-9), now
        replies = [rank.drain(timeout_s=30) for rank in self.learners]
        if replies and (first := replies[0]) is not None:
            # The ranks step together: rank 0's updates are the group's; draws add up.
            prog.updates = first.updates
            prog.metrics = first.metrics
            self.last_idle = first.idle_fraction
        for rank, reply in enumerate(replies):
            if reply is None:
                self.rank_stats[rank] = {**self.rank_stats[rank], "alive": False}
                continue
            prog.samples_drawn += reply.drawn
            self.rank_stats[rank] = {
                "rank": rank,
                "alive": True,
                "pid": reply.pid,
                "node": reply.node,
                "updates": reply.updates_total,
                "updates_per_s": reply.updates / dt,
                "skipped": reply.skipped_total,
                "idle": reply.idle_fraction,
                "restarts": self.supervisor.rank_restarts[rank],
            }
        self.coordinator.report_learner(
            {"ranks": self.rank_stats, "group_rebuilds": self.learner_restarts}
        )
        return prog

    def weights(self) -> tuple[int, dict[str, np.ndarray]]:
        return self.learner.weights()

    def learner_state(self) -> dict[str, Any]:
        return self.learner.state_dict()

    def save_replay(self, directory: Path) -> None:
        if len(self.shards) == 1:
            dirs = [directory]
        else:
            dirs = [directory / f"shard-{k}" for k in range(len(self.shards))]
        _results([s.snapshot(d) for s, d in zip(self.shards, dirs, strict=True)])

    def memory_estimate(self) -> str | None:
        return self.shards[0].stats().result().memory or None

    def replay_sizes(self) -> tuple[int, int]:
        stats = _results([s.stats() for s in self.shards])
        # (rejections are counted every step by _restart_rejected_workers)
        return sum(s.ego for s in stats), sum(s.alt for s in stats)

    def extra_metrics(self) -> dict[str, float]:
        status = self.coordinator.status()
        lags = [w.get("policy_lag", 0) for w in status["workers"]]
        return {
            "policy_lag": float(np.mean(lags)) if lags else float("nan"),
            "learner_idle": self.last_idle,
            "worker_restarts": float(sum(int(w.get("restarts", 0)) for w in status["workers"])),
            "learner_restarts": float(self.learner_restarts),
            "rejected_chunks": float(self.supervisor.rejected),
            "rejection_restarts": float(self.supervisor.rejection_restarts),
            **{
                f"rejected_{k}": float(v)
                for k, v in sorted(self.supervisor.rejected_by_reason.items())
            },
            "skipped_updates": float(sum(r.get("skipped", 0) for r in self.rank_stats)),
        }

    def publish_row(self, row: dict[str, Any]) -> None:
        self.coordinator.add_row(row)

    def publish_evaluation(self, table: list[dict[str, Any]]) -> None:
        self.coordinator.set_evaluation(table)

    def publish_quality(self, quality: dict[str, Any]) -> None:
        self.coordinator.report_learner({"quality": quality})

    def close(self) -> None:
        try:
            # Keep the final worker table (nodes, restarts, steps) with the run.
            import json

            status = self.coordinator.status(timeout_s=10)
            (self.run_dir / "workers.json").write_text(json.dumps(status["workers"], indent=1))
            # ... and the learner ranks (node, updates, restarts), with the group's rebuilds.
            ranks = {"ranks": self.rank_stats, "group_rebuilds": self.learner_restarts}
            (self.run_dir / "learners.json").write_text(json.dumps(ranks, indent=1))
        except Exception as exc:  # shutting down: report, never hang
            print(f"warning: could not save the worker table: {exc}", file=sys.stderr)
        try:
            self.coordinator.stop(timeout_s=10)
            self.cluster.wait_for_runs([*self.worker_runs.values(), *self.learner_runs], 30)
        except Exception as exc:  # shutting down: report, never hang
            print(f"warning while stopping actors: {exc}", file=sys.stderr)
        # End every actor of this run now: on a shared Ray instance (a cluster, or a test
        # session) their CPUs would otherwise stay reserved until Ray collects the handles.
        self.group.kill()
        for actor in [*self.workers, *self.shards, self.coordinator]:
            try:
                actor.kill()
            except Exception as exc:  # already gone
                print(f"warning while ending an actor: {exc}", file=sys.stderr)
        self.cluster.shutdown()  # only a Ray this run started


def train_distributed(
    cfg: Config, run_dir: str | Path, resume: bool = False, init: str | Path | None = None
) -> Path:
    return Trainer(cfg, run_dir, resume=resume, parts_factory=RayParts, init=init).run()
