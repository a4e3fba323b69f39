"""The one module that imports Ray: thin actor wrappers around the plain classes.

- RolloutWorker: a `Rollout`; pushes msgpack chunks straight to a replay shard with at most
  `max_inflight` pushes outstanding (backpressure), adopts the newest published weights between
  chunks, pauses while the learner is behind the replay ratio.
- ReplayShard: a `ReplayServer`; restores from its last pyarrow snapshot when Ray restarts it.
- LearnerWorker: a `Learner`; keeps two sampled batches in flight, publishes weights with one
  `ray.put` every `sync_every` updates; restores from the latest checkpoint after a restart.
- CoordinatorActor: a `Coordinator` plus the status page and Ray's Prometheus metrics.

Weights and sampled batches travel through Ray's object store as numpy arrays (zero-copy
reads); chunks travel as msgpack bytes so the replay can validate them (docs/distributed.md).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, TypeVar, cast

import ray
from ray.actor import ActorClass
from ray.util import metrics as ray_metrics

from poaql_dist.config import Config, config_from_dict
from poaql_dist.learning.learner import Learner
from poaql_dist.learning.rollout import Rollout
from poaql_dist.runtime.dashboard import StatusServer
from poaql_dist.runtime.services import Coordinator, ReplayServer
from poaql_dist.runtime.wire import encode_chunk

log = logging.getLogger("poaql.ray")

_T = TypeVar("_T")


def _restarted() -> bool:
    """Whether Ray restarted this actor after a failure (its deprecated accessor warns)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return bool(ray.get_runtime_context().was_current_actor_reconstructed)


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


class _RolloutWorker:
    def __init__(self, cfg_dict: dict[str, Any], worker: int) -> None:
        _one_thread()
        self.cfg = config_from_dict(cfg_dict)
        self.worker = worker
        self.node = ray.get_runtime_context().get_node_id()
        self.rollout = Rollout(self.cfg, worker=worker + 1)
        self.env_steps = 0

    def pid(self) -> int:
        return os.getpid()

    def run(self, coordinator: Any, shards: list[Any], max_inflight: int = 2) -> int:
        """Collect and push chunks until the coordinator says stop; returns env steps."""
        cfg, t = self.cfg, self.cfg.train
        inflight: deque[Any] = deque()
        pushes = 0
        max_lag = cfg.runtime.max_replay_lag * t.batch_size
        while True:
            version, ref, epsilon, stopped = ray.get(coordinator.latest.remote())
            if stopped:
                break
            if version > self.rollout.version and ref:
                self.rollout.set_weights(version, ray.get(ref[0]))
            chunk = self.rollout.collect(t.chunk_steps, epsilon)
            shard = shards[pushes % len(shards)]
            inflight.append(shard.add_encoded.remote(encode_chunk(chunk)))
            pushes += 1
            self.env_steps += chunk.env_steps
            coordinator.report_worker.remote(
                self.worker,
                {
                    "env_steps": self.env_steps,
                    "policy_version": self.rollout.version,
                    "pid": os.getpid(),
                    "node": self.node,
                },
            )
            while len(inflight) >= max_inflight:
                try:
                    reply = ray.get(inflight.popleft())
                except ray.exceptions.RayActorError:
                    continue  # the shard restarted: that chunk is lost, training goes on
                # Throttle while the learner is behind the replay ratio (it draws too few):
                # poll the shard's lag every 20 ms, the stop flag every half second.
                polls = 0
                while reply["lag"] > max_lag:
                    time.sleep(0.02)
                    polls += 1
                    if polls % 25 == 0 and ray.get(coordinator.latest.remote())[3]:
                        break
                    try:
                        reply = {"lag": ray.get(shard.lag.remote())}
                    except ray.exceptions.RayActorError:
                        break
        for ref_ in inflight:
            try:
                ray.get(ref_)
            except ray.exceptions.RayActorError:
                pass
        return self.env_steps


class _ReplayShard(ReplayServer):
    def __init__(
        self, cfg_dict: dict[str, Any], shard: int, snapshot_dir: str, resume: bool
    ) -> None:
        # A fresh run ignores old snapshots; a resumed run, or a shard that Ray restarted
        # after a crash, restores from the latest one.
        restarted = _restarted()
        super().__init__(
            config_from_dict(cfg_dict), shard, snapshot_dir if resume or restarted else None
        )
        if restarted:
            log.warning("replay shard %d restarted; restored=%s", shard, self.restored)

    def pid(self) -> int:
        return os.getpid()


class _LearnerWorker:
    def __init__(self, cfg_dict: dict[str, Any], checkpoint_dir: str, resume: bool) -> None:
        _one_thread()
        self.cfg = config_from_dict(cfg_dict)
        self.learner = Learner(self.cfg)
        self.lock = threading.Lock()
        self.restored_from = None
        restarted = _restarted()
        if (resume or restarted) and any(Path(checkpoint_dir).glob("ckpt-*.pt")):
            from poaql_dist.runtime.checkpoint import load_latest

            state = load_latest(checkpoint_dir)
            self.learner.load_state_dict(state["learner"])
            self.restored_from = state["path"]
        self._pending: dict[str, Any] = {"updates": 0, "drawn": 0, "metrics": []}
        self.idle_s = 0.0
        self.busy_s = 0.0
        self.running = False

    def publish(self, coordinator: Any) -> int:
        version, weights = self.learner.weights()
        coordinator.publish.remote(version, [ray.put(weights)])
        return version

    def run(self, coordinator: Any, shards: list[Any]) -> int:
        """Update until the coordinator says stop, two sample requests always in flight."""
        t, rt = self.cfg.train, self.cfg.runtime
        self.running = True
        self.publish(coordinator)
        pending: deque[tuple[Any, Any]] = deque()
        k = 0

        def request() -> None:
            nonlocal k
            shard = shards[k % len(shards)]
            k += 1
            pending.append((shard, shard.sample.remote(t.batch_size)))

        for _ in range(2):
            request()
        stop_check = time.perf_counter()
        while True:
            if time.perf_counter() - stop_check > 0.5:
                stop_check = time.perf_counter()
                if ray.get(coordinator.latest.remote())[3]:
                    break
            wait_start = time.perf_counter()
            _, ref = pending.popleft()
            try:
                batch = ray.get(ref)
            except ray.exceptions.RayActorError:
                batch = None
                time.sleep(0.2)  # the shard is restarting
            request()
            if batch is None:
                time.sleep(0.005)
                self.idle_s += time.perf_counter() - wait_start
                continue
            self.idle_s += time.perf_counter() - wait_start
            busy_start = time.perf_counter()
            with self.lock:
                metrics = self.learner.update(*batch)
                p = self._pending
                p["updates"] += 1
                p["drawn"] += t.batch_size
                p["metrics"].append(metrics)
            self.busy_s += time.perf_counter() - busy_start
            if self.learner.updates % rt.sync_every == 0:
                self.publish(coordinator)
        self.running = False
        return self.learner.updates

    def drain(self) -> dict[str, Any]:
        with self.lock:
            out = self._pending
            self._pending = {"updates": 0, "drawn": 0, "metrics": []}
        total = self.idle_s + self.busy_s
        out["idle_fraction"] = self.idle_s / total if total > 0 else float("nan")
        out["updates_total"] = self.learner.updates
        return out

    def reset_timers(self) -> None:
        self.idle_s = self.busy_s = 0.0

    def weights(self) -> tuple[int, dict[str, Any]]:
        with self.lock:
            return self.learner.weights()

    def state_dict(self) -> dict[str, Any]:
        with self.lock:
            return self.learner.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        with self.lock:
            self.learner.load_state_dict(state)

    def restored(self) -> str | None:
        return self.restored_from

    def pid(self) -> int:
        return os.getpid()


class _CoordinatorActor(Coordinator):
    """The coordinator, its status page, and Ray custom metrics (Prometheus endpoint)."""

    GAUGES = (
        "env_steps_per_s",
        "agent_steps_per_s",
        "updates_per_s",
        "replay_ego",
        "replay_alt",
        "replay_ratio",
        "policy_lag",
        "loss",
        "epsilon",
        "eval_complete_rate",
        "eval_success_rate",
        "learner_idle",
    )

    def __init__(self, cfg_dict: dict[str, Any]) -> None:
        super().__init__(config_from_dict(cfg_dict))
        rt = self.cfg.runtime
        self.server = StatusServer(self.status, rt.dashboard_host, rt.dashboard_port)
        self.gauges = {
            k: ray_metrics.Gauge(f"poaql_{k}", description=f"poaql-dist {k}", tag_keys=("run",))
            for k in self.GAUGES
        }
        self.restart_counter = ray_metrics.Counter(
            "poaql_worker_restarts", description="rollout worker restarts", tag_keys=("run",)
        )

    def url(self) -> str:
        return self.server.url

    def add_row(self, row: dict[str, Any]) -> None:
        super().add_row(row)
        for k, g in self.gauges.items():
            v = row.get(k)
            if isinstance(v, (int, float)) and v == v:
                g.set(float(v), tags={"run": self.cfg.name})

    def worker_restarted(self, worker: int) -> None:
        super().worker_restarted(worker)
        self.restart_counter.inc(1.0, tags={"run": self.cfg.name})


def _actor_class(cls: type[_T], **options: Any) -> ActorClass[_T]:
    """`ray.remote(**options)(cls)`. Ray's stubs type the options form for remote functions
    only (no `max_concurrency`), so the decorator is called through `Any`."""
    return cast("ActorClass[_T]", cast(Any, ray.remote)(**options)(cls))


# Threaded so that pid() and other small calls are served while run() loops.
RolloutWorker = _actor_class(_RolloutWorker, num_cpus=1, max_restarts=-1, max_concurrency=2)
ReplayShard = _actor_class(_ReplayShard, num_cpus=0.5, max_restarts=-1)
LearnerWorker = _actor_class(_LearnerWorker, num_cpus=1, max_restarts=-1, max_concurrency=4)
CoordinatorActor = _actor_class(_CoordinatorActor, num_cpus=0, max_restarts=-1, max_concurrency=8)


def start_actors(cfg: Config, run_dir: Path, resume: bool) -> dict[str, Any]:
    """Create coordinator, replay shards, learner and rollout workers for one run.

    Workers are spread over nodes (SPREAD); replay and learner share the driver's node.
    """
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    cfg_dict = cfg.to_dict()
    here = ray.get_runtime_context().get_node_id()
    near = NodeAffinitySchedulingStrategy(node_id=here, soft=True)
    rt = cfg.runtime
    coordinator = CoordinatorActor.options(scheduling_strategy=near).remote(cfg_dict)
    shards = []
    for k in range(cfg.runtime.replay_shards):
        snap = (
            run_dir / "replay"
            if cfg.runtime.replay_shards == 1
            else run_dir / "replay" / f"shard-{k}"
        )
        shards.append(
            ReplayShard.options(scheduling_strategy=near, num_cpus=rt.replay_cpus).remote(
                cfg_dict, k, str(snap), resume
            )
        )
    learner = LearnerWorker.options(
        scheduling_strategy=near, num_gpus=rt.learner_num_gpus, num_cpus=rt.learner_cpus
    ).remote(cfg_dict, str(run_dir / "checkpoints"), resume)
    workers = [
        RolloutWorker.options(scheduling_strategy="SPREAD", num_cpus=rt.worker_cpus).remote(
            cfg_dict, w
        )
        for w in range(cfg.runtime.workers)
    ]
    return {"coordinator": coordinator, "shards": shards, "learner": learner, "workers": workers}
