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
from poaql_dist.runtime.supervisor import Rebuild, RunEnded, Supervisor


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
    """The driver's parts on Ray: actors started by `ray_actors`, polled once a second, and
    their failures handled as the plain `Supervisor` decides."""

    POLL_S = 1.0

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
        self.supervisor = Supervisor(
            workers=len(self.workers),
            ranks=cfg.runtime.learners,
            max_rejected_chunks=cfg.runtime.max_rejected_chunks,
        )
        self.rank_stats: list[dict[str, Any]] = [{} for _ in range(cfg.runtime.learners)]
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

    def _ended(self, ref: Any) -> RunEnded | None:
        """How an actor's `run()` ended (None: still running). A learner's LearnerDiverged
        propagates: the guard's verdict stops the run with its one-line error."""
        from poaql_dist.learning.learner import LearnerDiverged

        ray = self.ray
        done, _ = ray.wait([ref], timeout=0)
        if not done:
            return None
        try:
            ray.get(ref)
            return RunEnded.FINISHED
        except LearnerDiverged:  # Ray's error is also an instance of the remote one
            raise
        except ray.exceptions.RayActorError:
            return RunEnded.PROCESS_DIED
        except ray.exceptions.RayTaskError:
            return RunEnded.TASK_FAILED

    def _supervise(self) -> None:
        for w, ref in list(self.worker_runs.items()):
            how = self._ended(ref)
            if how is not None and self.supervisor.worker_ended(w, how):
                print(f"rollout worker {w} failed ({how.value}); Ray restarts it", file=sys.stderr)
                self.coordinator.worker_restarted.remote(w)
                self.worker_runs[w] = self.workers[w].run.remote(self.coordinator, self.shards)
        ended = [(rank, how) for rank, ref in enumerate(self.learner_runs)
                 if (how := self._ended(ref)) is not None]  # fmt: skip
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
        self.coordinator.reset_version.remote()
        self.group.build(state)
        self.learner_runs = [r.run.remote(self.coordinator, self.shards) for r in self.learners]

    def _restart_rejected_workers(self, stats: list[dict[str, Any]]) -> None:
        """Restart the workers the supervisor names for their rejected chunks: Ray brings up
        a fresh process, which the coordinator counts as one restart when it reports."""
        restart = self.supervisor.rejected_workers(stats)
        self.coordinator.set_rejected.remote(self.supervisor.rejected_by_reason)
        for w in restart:
            print(
                f"rollout worker {w}: its last chunks were all rejected (reasons so far: "
                f"{self.supervisor.rejected_by_reason}); restarting it",
                file=sys.stderr,
            )
            self.coordinator.worker_restarted.remote(w)
            self.ray.kill(self.workers[w], no_restart=False)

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
                "restarts": self.supervisor.rank_restarts[rank],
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
            "rejected_chunks": float(self.supervisor.rejected),
            "rejection_restarts": float(self.supervisor.rejection_restarts),
            **{
                f"rejected_{k}": float(v)
                for k, v in sorted(self.supervisor.rejected_by_reason.items())
            },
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
