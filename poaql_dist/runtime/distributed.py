"""The distributed mode: the same driver loop (`Trainer`) with parts that run as Ray actors.

`RayParts.step` does not act or learn itself: rollout workers and the learner run on their
own; each call waits a poll interval, then gathers what happened (env steps and episodes from
the replay shards, updates and losses from the learner), restarts failed actor loops, and
feeds the status page.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from poaql_dist.config import Config, ConfigError, resources_needed
from poaql_dist.runtime.driver import Counters, Progress, Trainer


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


class RayParts:
    POLL_S = 1.0
    MAX_GROUP_REBUILDS = 5

    def __init__(self, cfg: Config, counters: Counters, run_dir: Path) -> None:
        from poaql_dist.runtime import ray_actors

        ray = ray_actors.ray  # Ray is imported in ray_actors only (tests/test_layering.py)
        self.ray = ray
        self.cfg = cfg
        self.counters = counters
        self.run_dir = run_dir
        self.started_ray = False
        if not ray.is_initialized():
            # On a cluster (RAY_ADDRESS set, e.g. under `ray job submit`) this connects;
            # locally it starts a Ray instance with one logical CPU per actor.
            import os

            if os.environ.get("RAY_ADDRESS"):
                context = ray.init(address="auto", log_to_driver=True)
            else:
                # Ray's GCS keeps the events of the last 100,000 tasks for its dashboard; a
                # training makes millions of small calls, and in a 45-minute soak the GCS grew
                # from 83 to 371 MB. 10,000 keeps the dashboard's task view useful. A user's
                # own setting wins.
                os.environ.setdefault("RAY_task_events_max_num_task_in_gcs", "10000")
                # Logical CPUs for every actor's request (resources_needed, the rule the
                # cluster check applies): a local instance never leaves an actor pending.
                context = ray.init(
                    num_cpus=math.ceil(resources_needed(cfg)["CPU"] - 1e-9),
                    include_dashboard=True,
                    dashboard_host="127.0.0.1",
                    log_to_driver=True,
                )
            self.started_ray = True
            if context.dashboard_url:
                print(f"Ray dashboard: http://{context.dashboard_url}", file=sys.stderr)
        check_resources(cfg, ray.cluster_resources())
        if counters.env_steps > 0:
            # A shard that cannot load its snapshot would fail inside Ray and be restarted
            # forever: refuse here, with the one-line error, before any actor starts.
            from poaql_dist.learning.replay import Replay

            replay_root = Path(run_dir) / "replay"
            for snap in (replay_root, *sorted(replay_root.glob("shard-*"))):
                Replay.check_layout(snap)
        self.actors = ray_actors.start_actors(cfg, run_dir, resume=counters.env_steps > 0)
        self.coordinator = self.actors["coordinator"]
        self.shards = self.actors["shards"]
        self.workers = self.actors["workers"]
        self.group = ray_actors.LearnerGroup(cfg)
        self.worker_runs: dict[int, Any] = {}
        self.learner_runs: list[Any] = []
        self.rank_restarts = [0] * cfg.runtime.learners
        self.rank_stats: list[dict[str, Any]] = [{} for _ in range(cfg.runtime.learners)]
        self.rejected = 0
        self.rejected_by_reason: dict[str, int] = {}
        self.rejection_restarts = 0
        self._rejected_at_restart: dict[int, int] = {}
        self.last_idle = float("nan")
        self.last_drain = time.perf_counter()
        self.url = ray.get(self.coordinator.url.remote())
        print(f"status page: {self.url}  (JSON: {self.url}api/status)", file=sys.stderr)
        self._state: dict[str, Any] | None = None  # set by restore() on a resumed run
        self._launched = False

    @property
    def learners(self) -> list[Any]:
        return self.group.ranks

    @property
    def learner(self) -> Any:
        """Rank 0: it publishes weights and its state is the run's checkpoint."""
        return self.group.ranks[0]

    @property
    def learner_restarts(self) -> int:
        """Rebuilds of the learner group after a failure."""
        return max(0, self.group.builds - 1)

    @property
    def restarts(self) -> dict[int, int]:
        """Rollout worker restarts, one per new process (the coordinator counts pids)."""
        status = self.ray.get(self.coordinator.status.remote())
        counted = {int(w["worker"]): int(w.get("restarts", 0)) for w in status["workers"]}
        return {w: counted.get(w, 0) for w in range(len(self.workers))}

    def _launch(self) -> None:
        if not self.group.ranks:
            self.group.build(self._state)
        self.learner_runs = [r.run.remote(self.coordinator, self.shards) for r in self.learners]
        for w, actor in enumerate(self.workers):
            self.worker_runs[w] = actor.run.remote(self.coordinator, self.shards)
        self._launched = True

    def restore(self, learner_state: dict[str, Any], replay_dir: Path) -> None:
        # The shards restore themselves from run_dir/replay when they start; the learner
        # group starts from this state (rank 0 gets it and broadcasts it).
        self._state = {"learner": learner_state}
        self.group.build(self._state)

    def _supervise(self) -> None:
        from poaql_dist.learning.learner import LearnerDiverged

        ray = self.ray
        for w, ref in list(self.worker_runs.items()):
            done, _ = ray.wait([ref], timeout=0)
            if not done:
                continue
            try:
                ray.get(ref)
                continue  # finished normally (stop)
            except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError) as exc:
                print(
                    f"rollout worker {w} failed ({type(exc).__name__}); Ray restarts it",
                    file=sys.stderr,
                )
                self.coordinator.worker_restarted.remote(w)
                self.worker_runs[w] = self.workers[w].run.remote(self.coordinator, self.shards)
        failed = []
        for rank, ref in enumerate(self.learner_runs):
            done, _ = ray.wait([ref], timeout=0)
            if not done:
                continue
            try:
                ray.get(ref)
            except LearnerDiverged:
                raise  # the guard's verdict: stop the run with its one-line error
            except ray.exceptions.RayActorError:
                failed.append((rank, True))
            except ray.exceptions.RayTaskError:
                failed.append((rank, False))  # e.g. a collective whose peer died
        if failed:
            self._rebuild_group(failed)

    def _rebuild_group(self, failed: list[tuple[int, bool]]) -> None:
        """A rank died (or its collective failed): end every rank, rebuild the group from the
        latest checkpoint, relaunch. The rank whose process died counts the restart; if no
        process died, rank 0's does (one failure, one restart)."""
        from poaql_dist.runtime.checkpoint import load_latest

        if self.group.builds > self.MAX_GROUP_REBUILDS:
            raise RuntimeError(
                f"the learner group failed {self.MAX_GROUP_REBUILDS} times; stopping the run"
            )
        dead = [rank for rank, died in failed if died] or [failed[0][0]]
        for rank in dead:
            self.rank_restarts[rank] += 1
        print(
            f"learner rank(s) {', '.join(map(str, dead))} failed; rebuilding the group of "
            f"{self.cfg.runtime.learners} from the latest checkpoint",
            file=sys.stderr,
        )
        self.group.kill()
        ckpt_dir = self.run_dir / "checkpoints"
        state = load_latest(ckpt_dir) if any(ckpt_dir.glob("ckpt-*.pt")) else self._state
        self.coordinator.reset_version.remote()
        self.group.build(state)
        self.learner_runs = [r.run.remote(self.coordinator, self.shards) for r in self.learners]

    def _restart_rejected_workers(self, stats: list[dict[str, Any]]) -> None:
        """A worker whose last `max_rejected_chunks` chunks were all rejected (by every shard
        it sent to) is restarted: Ray brings up a fresh process, which the coordinator counts
        as one restart when it reports."""
        limit = self.cfg.runtime.max_rejected_chunks
        by_reason: dict[str, int] = {}
        for st in stats:
            for reason, n in st.get("rejected_by_reason", {}).items():
                by_reason[reason] = by_reason.get(reason, 0) + n
        self.rejected_by_reason = by_reason
        self.rejected = sum(st.get("rejected", 0) for st in stats)
        self.coordinator.set_rejected.remote(by_reason)
        for w, actor in enumerate(self.workers):
            wid = w + 1  # chunk ids: worker index + 1 (0 is the serial rollout)
            streaks = [st.get("rejection_streaks", {}).get(wid, 0) for st in stats]
            total = sum(st.get("rejected_by_worker", {}).get(wid, 0) for st in stats)
            fresh = total - self._rejected_at_restart.get(w, 0)  # since the last restart
            if sum(streaks) >= limit and min(streaks) > 0 and fresh >= limit:
                print(
                    f"rollout worker {w}: its last {sum(streaks)} chunks were all rejected "
                    f"(reasons so far: {by_reason}); restarting it",
                    file=sys.stderr,
                )
                self._rejected_at_restart[w] = total
                self.rejection_restarts += 1
                self.coordinator.worker_restarted.remote(w)
                self.ray.kill(actor, no_restart=False)

    def step(self, epsilon: float) -> Progress:
        ray = self.ray
        if not self._launched:
            self._launch()
        self.coordinator.set_epsilon.remote(epsilon)
        time.sleep(self.POLL_S)
        self._supervise()
        self._restart_rejected_workers(ray.get([s.stats.remote() for s in self.shards]))
        prog = Progress()
        for reply in ray.get([s.drain.remote() for s in self.shards]):
            prog.env_steps += reply["env_steps"]
            prog.episodes.extend(reply["episodes"])
            prog.samples_inserted += reply["inserted"]
        now = time.perf_counter()
        dt, self.last_drain = max(now - self.last_drain, 1e-9), now
        replies = []
        for actor in self.learners:
            try:
                replies.append(ray.get(actor.drain.remote(), timeout=30))
            except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
                replies.append(None)
        if replies and replies[0] is not None:
            # The ranks step together: rank 0's updates are the group's; draws add up.
            prog.updates = replies[0]["updates"]
            prog.metrics = replies[0]["metrics"]
            self.last_idle = replies[0]["idle_fraction"]
        for rank, reply in enumerate(replies):
            if reply is None:
                self.rank_stats[rank] = {**self.rank_stats[rank], "alive": False}
                continue
            prog.samples_drawn += reply["drawn"]
            self.rank_stats[rank] = {
                "rank": rank,
                "alive": True,
                "pid": reply["pid"],
                "node": reply["node"],
                "updates": reply["updates_total"],
                "updates_per_s": reply["updates"] / dt,
                "skipped": reply["skipped_total"],
                "idle": reply["idle_fraction"],
                "restarts": self.rank_restarts[rank],
            }
        self.coordinator.report_learner.remote(
            {"ranks": self.rank_stats, "group_rebuilds": self.learner_restarts}
        )
        return prog

    def weights(self) -> tuple[int, dict[str, np.ndarray]]:
        return self.ray.get(self.learner.weights.remote())

    def learner_state(self) -> dict[str, Any]:
        return self.ray.get(self.learner.state_dict.remote())

    def save_replay(self, directory: Path) -> None:
        if len(self.shards) == 1:
            dirs = [directory]
        else:
            dirs = [directory / f"shard-{k}" for k in range(len(self.shards))]
        self.ray.get([s.snapshot.remote(str(d)) for s, d in zip(self.shards, dirs, strict=True)])

    def memory_estimate(self) -> str | None:
        stats = self.ray.get(self.shards[0].stats.remote())
        return stats["memory"] or None

    def replay_sizes(self) -> tuple[int, int]:
        stats = self.ray.get([s.stats.remote() for s in self.shards])
        # (rejections are counted every step by _restart_rejected_workers)
        return sum(s["ego"] for s in stats), sum(s["alt"] for s in stats)

    def extra_metrics(self) -> dict[str, float]:
        status = self.ray.get(self.coordinator.status.remote())
        lags = [w.get("policy_lag", 0) for w in status["workers"]]
        return {
            "policy_lag": float(np.mean(lags)) if lags else float("nan"),
            "learner_idle": self.last_idle,
            "worker_restarts": float(sum(int(w.get("restarts", 0)) for w in status["workers"])),
            "learner_restarts": float(self.learner_restarts),
            "rejected_chunks": float(self.rejected),
            "rejection_restarts": float(self.rejection_restarts),
            **{f"rejected_{k}": float(v) for k, v in sorted(self.rejected_by_reason.items())},
            "skipped_updates": float(sum(r.get("skipped", 0) for r in self.rank_stats)),
        }

    def publish_row(self, row: dict[str, Any]) -> None:
        self.coordinator.add_row.remote(row)

    def publish_evaluation(self, table: list[dict[str, Any]]) -> None:
        self.coordinator.set_evaluation.remote(table)

    def publish_quality(self, quality: dict[str, Any]) -> None:
        self.coordinator.report_learner.remote({"quality": quality})

    def close(self) -> None:
        ray = self.ray
        try:
            # Keep the final worker table (nodes, restarts, steps) with the run.
            import json

            status = ray.get(self.coordinator.status.remote(), timeout=10)
            (self.run_dir / "workers.json").write_text(json.dumps(status["workers"], indent=1))
            # ... and the learner ranks (node, updates, restarts), with the group's rebuilds.
            ranks = {"ranks": self.rank_stats, "group_rebuilds": self.learner_restarts}
            (self.run_dir / "learners.json").write_text(json.dumps(ranks, indent=1))
        except Exception as exc:  # shutting down: report, never hang
            print(f"warning: could not save the worker table: {exc}", file=sys.stderr)
        try:
            ray.get(self.coordinator.stop.remote(), timeout=10)
            refs = list(self.worker_runs.values()) + list(self.learner_runs)
            ray.wait(refs, num_returns=len(refs), timeout=30)
        except Exception as exc:  # shutting down: report, never hang
            print(f"warning while stopping actors: {exc}", file=sys.stderr)
        # End every actor of this run now: on a shared Ray instance (a cluster, or a test
        # session) their CPUs would otherwise stay reserved until Ray collects the handles.
        self.group.kill()
        for actor in [*self.workers, *self.shards, self.coordinator]:
            try:
                ray.kill(actor, no_restart=True)
            except Exception as exc:  # already gone
                print(f"warning while ending an actor: {exc}", file=sys.stderr)
        if self.started_ray:
            ray.shutdown()


def train_distributed(
    cfg: Config, run_dir: str | Path, resume: bool = False, init: str | Path | None = None
) -> Path:
    return Trainer(cfg, run_dir, resume=resume, parts_factory=RayParts, init=init).run()
