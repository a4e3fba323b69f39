"""The distributed mode: the same driver loop (`Trainer`) with parts that run as Ray actors.

`RayParts.step` does not act or learn itself: rollout workers and the learner run on their
own; each call waits a poll interval, then gathers what happened (env steps and episodes from
the replay shards, updates and losses from the learner), restarts failed actor loops, and
feeds the status page.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from poaql_dist.config import Config, ConfigError
from poaql_dist.runtime.driver import Counters, Progress, Trainer


def check_resources(cfg: Config, available: dict[str, float]) -> None:
    """Refuse at start what Ray would otherwise leave pending forever: an actor that asks for
    more GPUs or CPUs than the whole cluster has is never scheduled, and the run would hang."""
    rt = cfg.runtime
    gpus = available.get("GPU", 0.0)
    if rt.learner_num_gpus > gpus:
        raise ConfigError(
            f"runtime.learner_num_gpus={rt.learner_num_gpus:g} but the Ray cluster has "
            f"{gpus:g} GPUs: use a GPU node (deploy/cluster-aws.yaml ray.head.gpu) or set it to 0"
        )
    cpus = available.get("CPU", 0.0)
    biggest = max(rt.worker_cpus, rt.learner_cpus)
    if biggest > cpus:
        raise ConfigError(
            f"an actor asks for {biggest:g} CPUs (runtime.worker_cpus / learner_cpus) but the "
            f"Ray cluster has {cpus:g}"
        )


class RayParts:
    POLL_S = 1.0

    def __init__(self, cfg: Config, counters: Counters, run_dir: Path) -> None:
        import ray

        from poaql_dist.runtime import ray_actors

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
                context = ray.init(
                    num_cpus=cfg.runtime.workers + 2,
                    include_dashboard=True,
                    dashboard_host="127.0.0.1",
                    log_to_driver=True,
                )
            self.started_ray = True
            if context.dashboard_url:
                print(f"Ray dashboard: http://{context.dashboard_url}", file=sys.stderr)
        check_resources(cfg, ray.cluster_resources())
        self.actors = ray_actors.start_actors(cfg, run_dir, resume=counters.env_steps > 0)
        self.coordinator = self.actors["coordinator"]
        self.learner = self.actors["learner"]
        self.shards = self.actors["shards"]
        self.workers = self.actors["workers"]
        self.worker_runs: dict[int, Any] = {}
        self.learner_run = None
        self.restarts = {w: 0 for w in range(len(self.workers))}
        self.learner_restarts = 0
        self.rejected = 0
        self.last_idle = float("nan")
        self.url = ray.get(self.coordinator.url.remote())
        print(f"status page: {self.url}  (JSON: {self.url}api/status)", file=sys.stderr)
        self._launched = False

    def _launch(self) -> None:
        self.learner_run = self.learner.run.remote(self.coordinator, self.shards)
        for w, actor in enumerate(self.workers):
            self.worker_runs[w] = actor.run.remote(self.coordinator, self.shards)
        self._launched = True

    def restore(self, learner_state: dict[str, Any], replay_dir: Path) -> None:
        # The learner actor restores itself from run_dir/checkpoints and the shards from
        # run_dir/replay when they start, so there is nothing left to do here.
        restored = self.ray.get(self.learner.restored.remote())
        if restored is None:
            self.ray.get(self.learner.load_state_dict.remote(learner_state))

    def _supervise(self) -> None:
        ray = self.ray
        for w, ref in list(self.worker_runs.items()):
            done, _ = ray.wait([ref], timeout=0)
            if not done:
                continue
            try:
                ray.get(ref)
                continue  # finished normally (stop)
            except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError) as exc:
                self.restarts[w] += 1
                print(
                    f"rollout worker {w} failed ({type(exc).__name__}); Ray restarts it",
                    file=sys.stderr,
                )
                self.coordinator.worker_restarted.remote(w)
                self.worker_runs[w] = self.workers[w].run.remote(self.coordinator, self.shards)
        if self.learner_run is not None:
            done, _ = ray.wait([self.learner_run], timeout=0)
            if done:
                try:
                    ray.get(self.learner_run)
                except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError) as exc:
                    self.learner_restarts += 1
                    if self.learner_restarts > 5:
                        raise RuntimeError("the learner failed 5 times; stopping the run") from exc
                    print(
                        f"learner failed ({type(exc).__name__}); restarting from the latest checkpoint",
                        file=sys.stderr,
                    )
                    self.learner_run = self.learner.run.remote(self.coordinator, self.shards)

    def step(self, epsilon: float) -> Progress:
        ray = self.ray
        if not self._launched:
            self._launch()
        self.coordinator.set_epsilon.remote(epsilon)
        time.sleep(self.POLL_S)
        self._supervise()
        prog = Progress()
        for reply in ray.get([s.drain.remote() for s in self.shards]):
            prog.env_steps += reply["env_steps"]
            prog.episodes.extend(reply["episodes"])
            prog.samples_inserted += reply["inserted"]
        try:
            lr = ray.get(self.learner.drain.remote(), timeout=30)
            prog.updates, prog.samples_drawn, prog.metrics = (
                lr["updates"],
                lr["drawn"],
                lr["metrics"],
            )
            self.last_idle = lr["idle_fraction"]
        except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
            pass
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
        self.rejected = sum(s["rejected"] for s in stats)
        return sum(s["ego"] for s in stats), sum(s["alt"] for s in stats)

    def extra_metrics(self) -> dict[str, float]:
        status = self.ray.get(self.coordinator.status.remote())
        lags = [w.get("policy_lag", 0) for w in status["workers"]]
        return {
            "policy_lag": float(np.mean(lags)) if lags else float("nan"),
            "learner_idle": self.last_idle,
            "worker_restarts": float(sum(self.restarts.values())),
            "learner_restarts": float(self.learner_restarts),
            "rejected_chunks": float(self.rejected),
        }

    def publish_row(self, row: dict[str, Any]) -> None:
        self.coordinator.add_row.remote(row)

    def publish_evaluation(self, table: list[dict[str, Any]]) -> None:
        self.coordinator.set_evaluation.remote(table)

    def close(self) -> None:
        ray = self.ray
        try:
            # Keep the final worker table (nodes, restarts, steps) with the run.
            import json

            status = ray.get(self.coordinator.status.remote(), timeout=10)
            (self.run_dir / "workers.json").write_text(json.dumps(status["workers"], indent=1))
        except Exception as exc:  # shutting down: report, never hang
            print(f"warning: could not save the worker table: {exc}", file=sys.stderr)
        try:
            ray.get(self.coordinator.stop.remote(), timeout=10)
            refs = list(self.worker_runs.values()) + (
                [self.learner_run] if self.learner_run else []
            )
            ray.wait(refs, num_returns=len(refs), timeout=30)
        except Exception as exc:  # shutting down: report, never hang
            print(f"warning while stopping actors: {exc}", file=sys.stderr)
        if self.started_ray:
            ray.shutdown()


def train_distributed(cfg: Config, run_dir: str | Path, resume: bool = False) -> Path:
    return Trainer(cfg, run_dir, resume=resume, parts_factory=RayParts).run()
