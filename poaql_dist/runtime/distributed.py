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
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from poaql_dist import metric_names as mn
from poaql_dist.config import Config, ConfigError, resources_needed
from poaql_dist.runtime.driver import Counters, Trainer
from poaql_dist.runtime.loops import PartLost, Pending
from poaql_dist.runtime.parts import Progress
from poaql_dist.runtime.services import ShardDrain, ShardStats
from poaql_dist.runtime.supervisor import (
    GroupFailed,
    GroupUnplaced,
    Rebuild,
    RunEnded,
    Supervisor,
)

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


def _answers(pending: Sequence[Pending[_T]]) -> list[_T | None]:
    """The answers to calls already sent to every shard (they ran meanwhile), None for a
    shard that died meanwhile (Ray restarts it; `PartLost`)."""
    out: list[_T | None] = []
    for p in pending:
        try:
            out.append(p.result())
        except PartLost:
            out.append(None)
    return out


def _lost(pending: Sequence[Pending[None]]) -> list[bool]:
    """Waits for every call; True where its shard died meanwhile."""
    out = []
    for p in pending:
        try:
            p.result()
            out.append(False)
        except PartLost:
            out.append(True)
    return out


@dataclass
class ShardLedger:
    """The driver's count of one replay shard's egoistic samples, across its restarts.

    `counted`: samples of the chunks the driver drained from it (each drain once); `start`:
    what the current incarnation restored from a snapshot; `since_start`: drained from the
    current incarnation. A restart closes an incarnation: of what the driver counted by then
    (start + since_start), what the new one did not restore is `lost` (accepted after the
    snapshot; negative: the snapshot held chunks the dead shard had not yet been drained of).
    Once the workers stopped, the last incarnation's inserted count must equal start +
    since_start: every chunk counted once and wholly (`RayParts.account`)."""

    shard: int
    pid: int | None = None
    counted: int = 0
    chunks: int = 0
    start: int = 0
    first_start: int = 0
    since_start: int = 0
    restarts: list[dict[str, int]] = field(default_factory=list)
    inserted: int = 0
    ego: int = 0

    def saw(self, ledger: dict[str, int] | None, took: ShardDrain | None) -> None:
        """One poll: the shard's drain, then its ledger (None: it was down)."""
        if ledger is not None and ledger["pid"] != self.pid:
            if self.pid is None:
                self.first_start = ledger["restored_inserted"]
            else:
                had = self.start + self.since_start
                self.restarts.append(
                    {"counted": had, "restored": ledger["restored_inserted"],
                     "lost": had - ledger["restored_inserted"]}
                )  # fmt: skip
            self.pid, self.start, self.since_start = ledger["pid"], ledger["restored_inserted"], 0
        if took is not None:
            self.counted += took.inserted
            self.chunks += took.chunks
            self.since_start += took.inserted
        if ledger is not None and ledger["pid"] == self.pid:
            self.inserted, self.ego = ledger["inserted"], ledger["ego"]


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
        self._failing: set[int] = set()  # workers whose loop failed since it last ran
        self._stepped_build = 1  # the group's build count when rank 0 last took an update
        # Set once the group cannot be rebuilt: the driver's final checkpoint asks rank 0 for
        # its state and gets this same one line (no rank is left to ask), not an IndexError.
        self._group_failed: GroupFailed | None = None
        self.ledgers = [ShardLedger(k) for k in range(len(self.shards))]
        self.after_stop = ShardDrain()  # what the shards took in after the last step
        self.nodes: dict[str, dict[str, Any]] = {}  # node id -> the driver's view of it
        self.node_events: list[dict[str, Any]] = []
        self.started_at = time.time()

    @property
    def learners(self) -> list[LearnerRankHandle]:
        return self.group.ranks

    @property
    def learner(self) -> LearnerRankHandle:
        """Rank 0: it publishes weights and its state is the run's checkpoint."""
        return self.group.ranks[0]

    def _builds_in_a_row(self) -> int:
        """Builds of the learner group since the last one that took an update (all of them
        before any did): the supervisor gives up on a group that keeps failing, not on a
        long run whose ranks were lost now and then."""
        return self.group.builds - self._stepped_build + 1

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

    def _build(self, state: dict[str, Any] | None, timeout_s: float = 300.0) -> None:
        """Build the learner group; again while a rank dies as it forms (each try counts as a
        build, `Supervisor.max_group_rebuilds` at most)."""
        while True:
            try:
                self.group.build(state, timeout_s=timeout_s)
                return
            except PartLost as exc:
                self.group.kill()
                if self._builds_in_a_row() > self.supervisor.max_group_rebuilds:
                    raise GroupFailed(f"the learner group failed to form: {exc}") from None
                print(f"{exc}; building the group again", file=sys.stderr)

    def _rank0(self, ask: Callable[[LearnerRankHandle], _T]) -> _T:
        """`ask(rank 0)`; if rank 0 died, rebuild the group from the latest checkpoint first
        (the driver asks for weights and state between polls: it cannot wait for the next).
        Once the group could not be rebuilt, `GroupFailed` again: the latest checkpoint stands."""
        while True:
            if self._group_failed is not None:
                raise self._group_failed
            try:
                return ask(self.learner)
            except PartLost:
                rebuild = self.supervisor.ranks_ended(
                    [(0, RunEnded.PROCESS_DIED)], self._builds_in_a_row()
                )
                assert rebuild is not None
                self._rebuild_group(rebuild)

    def _launch(self) -> None:
        if not self.group.ranks:
            self._build(self._state)
        self.learner_runs = [rank.run() for rank in self.learners]
        for w, worker in enumerate(self.workers):
            self.worker_runs[w] = worker.run()
        self._launched = True

    def restore(self, learner_state: dict[str, Any], replay_dir: Path) -> None:
        # The shards restore themselves from run_dir/replay when they start; the learner
        # group starts from this state (rank 0 gets it and broadcasts it).
        self._state = {"learner": learner_state}
        self._build(self._state)

    def _supervise(self) -> None:
        for w, run in list(self.worker_runs.items()):
            how = run.ended()
            if how is None:
                self._failing.discard(w)
            elif self.supervisor.worker_ended(w, how):
                # One line per outage: while Ray cannot place the restarted actor (its node
                # lost, no room elsewhere) each relaunched loop fails at once, every poll.
                if w not in self._failing:
                    print(
                        f"rollout worker {w} failed ({how.value}); Ray restarts it", file=sys.stderr
                    )
                    self._failing.add(w)
                self.coordinator.worker_restarted(w)
                self.worker_runs[w] = self.workers[w].run()
        ended = [(rank, how) for rank, run in enumerate(self.learner_runs)
                 if (how := run.ended()) is not None]  # fmt: skip
        rebuild = self.supervisor.ranks_ended(ended, self._builds_in_a_row())
        if rebuild is not None:
            self._rebuild_group(rebuild)

    def _rebuild_group(self, rebuild: Rebuild) -> None:
        """End every rank, rebuild the group from the latest checkpoint, relaunch."""
        from poaql_dist.storage import load_latest

        print(
            f"learner rank(s) {', '.join(map(str, rebuild.dead))} failed; rebuilding the group "
            f"of {self.cfg.runtime.learners} from the latest checkpoint",
            file=sys.stderr,
        )
        self.group.kill()
        ckpt_dir = self.run_dir / "checkpoints"
        state = load_latest(ckpt_dir) if any(ckpt_dir.glob("ckpt-*.pt")) else self._state
        self.coordinator.reset_version()
        try:
            self._build(state, timeout_s=self.cfg.runtime.learner_timeout_s)
        except GroupUnplaced as exc:
            self.group.kill()
            ckpts = sorted(ckpt_dir.glob("ckpt-*.pt"))
            since = f"from {ckpts[-1].name}" if ckpts else "from the start"
            self._group_failed = GroupFailed(
                f"the learner group cannot be rebuilt on the nodes left ({exc}); stopping at "
                f"{self.counters.env_steps} env steps: add the node back (or lower "
                f"runtime.learners) and `poaql train --resume {self.run_dir}` continues {since}"
            )
            raise self._group_failed from None
        except GroupFailed as exc:  # it kept failing to form: no rank left either
            self._group_failed = exc
            raise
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
        self._watch_nodes()
        stats = _answers([s.stats() for s in self.shards])
        self._restart_rejected_workers([st for st in stats if st is not None])
        prog = Progress()
        for took in self._drain_shards():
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
            if first.updates > 0:
                self._stepped_build = self.group.builds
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

    def _drain_shards(self) -> list[ShardDrain]:
        """Every shard's drain, then its ledger (asked in that order, so a restart between
        two polls shows as a new pid with the new incarnation's drain), into `ledgers`."""
        drains = [s.drain() for s in self.shards]
        ledgers = [s.ledger() for s in self.shards]
        out = []
        for ledger, took, entry in zip(_answers(ledgers), _answers(drains), self.ledgers,
                                       strict=True):  # fmt: skip
            entry.saw(ledger, took)
            if took is not None:
                out.append(took)
        return out

    def _watch_nodes(self) -> None:
        """Ray's nodes as this run saw them: a node alive at some poll and dead at a later
        one is lost (its actors fail; Ray restarts the workers and shards where they fit, the
        driver rebuilds the learner group); a node first seen after the start joined."""
        now = time.time()
        first = not self.nodes
        for n in self.cluster.nodes():
            seen = self.nodes.get(n["node"])
            if seen is None:
                seen = self.nodes[n["node"]] = {**n, "lost_at_s": None, "joined_at_s": None}
                if not first and n["alive"]:
                    seen["joined_at_s"] = round(now - self.started_at, 1)
                    self.node_events.append({"t_s": seen["joined_at_s"], "joined": n["node"]})
                    print(f"node {n['node'][:12]} ({n['address']}) joined", file=sys.stderr)
            elif seen["alive"] and not n["alive"]:
                seen["lost_at_s"] = round(now - self.started_at, 1)
                self.node_events.append({"t_s": seen["lost_at_s"], "lost": n["node"]})
                print(
                    f"node {n['node'][:12]} ({n['address']}) lost: Ray marked it dead; its "
                    "rollout workers and shards restart where they fit, a learner rank there "
                    "rebuilds the group",
                    file=sys.stderr,
                )
            seen["alive"] = n["alive"]
        self.coordinator.report_cluster(
            {
                "nodes": list(self.nodes.values()),
                "alive": sum(1 for n in self.nodes.values() if n["alive"]),
                "lost": sum(1 for e in self.node_events if "lost" in e),
                "joined": sum(1 for e in self.node_events if "joined" in e),
                "events": self.node_events[-20:],
                "shard_restarts": sum(len(e.restarts) for e in self.ledgers),
            }
        )

    def account(self) -> dict[str, Any]:
        """The chunk accounting (`ShardLedger`): per shard what the driver counted, what the
        replay holds and evicted, what restarts lost, and whether the identity holds."""
        shards = []
        for e in self.ledgers:
            lost = sum(r["lost"] for r in e.restarts)
            shards.append(
                {
                    **asdict(e),
                    "evicted": e.inserted - e.ego,
                    "lost": lost,
                    # counted = (in replay + evicted) - what the first incarnation restored
                    #           + what restarts lost
                    "identity_holds": e.counted == e.inserted - e.first_start + lost
                    and e.inserted - e.start == e.since_start,
                }
            )
        return {
            "accepted_samples": sum(e.counted for e in self.ledgers),
            "accepted_chunks": sum(e.chunks for e in self.ledgers),
            "in_replay": sum(e.ego for e in self.ledgers),
            "evicted": sum(s["evicted"] for s in shards),
            "restored_at_start": sum(e.first_start for e in self.ledgers),
            "lost_at_shard_restarts": sum(s["lost"] for s in shards),
            "shard_restarts": sum(len(e.restarts) for e in self.ledgers),
            "after_last_step": asdict(self.after_stop)
            | {"episodes": len(self.after_stop.episodes)},
            "rejected": self.supervisor.rejected,
            "rejected_by_reason": dict(self.supervisor.rejected_by_reason),
            "identity_holds": all(s["identity_holds"] for s in shards),
            "shards": shards,
        }

    def weights(self) -> tuple[int, dict[str, np.ndarray]]:
        return self._rank0(lambda rank: rank.weights())

    def learner_state(self) -> dict[str, Any]:
        return self._rank0(lambda rank: rank.state_dict())

    def save_replay(self, directory: Path) -> None:
        if len(self.shards) == 1:
            dirs = [directory]
        else:
            dirs = [directory / f"shard-{k}" for k in range(len(self.shards))]
        pending = [s.snapshot(d) for s, d in zip(self.shards, dirs, strict=True)]
        for k, (done, d) in enumerate(zip(_lost(pending), dirs, strict=True)):
            if done:  # it keeps its previous snapshot, which it restores from
                print(f"warning: replay shard {k} died during its snapshot ({d})", file=sys.stderr)

    def memory_estimate(self) -> str | None:
        first = _answers([self.shards[0].stats()])[0]
        return (first.memory or None) if first is not None else None

    def replay_sizes(self) -> tuple[int, int]:
        """Egoistic and altruistic samples held; a shard that died meanwhile counts 0 in
        this row (it restores its snapshot; the next row counts it again)."""
        stats = [st for st in _answers([s.stats() for s in self.shards]) if st is not None]
        # (rejections are counted every step by _restart_rejected_workers)
        return sum(s.ego for s in stats), sum(s.alt for s in stats)

    def extra_metrics(self) -> dict[str, float]:
        status = self.coordinator.status()
        lags = [w.get("policy_lag", 0) for w in status["workers"]]
        return {
            mn.POLICY_LAG: float(np.mean(lags)) if lags else float("nan"),
            mn.LEARNER_IDLE: self.last_idle,
            mn.WORKER_RESTARTS: float(sum(int(w.get("restarts", 0)) for w in status["workers"])),
            mn.LEARNER_RESTARTS: float(self.learner_restarts),
            mn.REJECTED_CHUNKS: float(self.supervisor.rejected),
            mn.REJECTION_RESTARTS: float(self.supervisor.rejection_restarts),
            **{
                mn.REJECTED_PREFIX + k: float(v)
                for k, v in sorted(self.supervisor.rejected_by_reason.items())
            },
            mn.SKIPPED_UPDATES: float(sum(r.get("skipped", 0) for r in self.rank_stats)),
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
        try:
            # The chunks that arrived after the last step, then the accounting of every one
            # (accounting.json) and the nodes as this run saw them (nodes.json).
            for took in self._drain_shards():
                a = self.after_stop
                self.after_stop = ShardDrain(
                    env_steps=a.env_steps + took.env_steps, episodes=[*a.episodes, *took.episodes],
                    inserted=a.inserted + took.inserted, chunks=a.chunks + took.chunks,
                )  # fmt: skip
            import json

            (self.run_dir / "accounting.json").write_text(json.dumps(self.account(), indent=1))
            nodes = {"nodes": list(self.nodes.values()), "events": self.node_events}
            (self.run_dir / "nodes.json").write_text(json.dumps(nodes, indent=1))
        except Exception as exc:  # shutting down: report, never hang
            print(f"warning: could not write the chunk accounting: {exc}", file=sys.stderr)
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
