"""The one module that imports Ray and calls it: thin actor wrappers around the plain classes,
and the driver's plain handles on those actors.

The actors:
- RolloutWorker: a `Rollout` running a `RolloutLoop` (runtime/loops.py: backpressure, weight
  adoption, pausing while the learner is behind the replay ratio).
- ReplayShard: a `ReplayServer`; restores from its last pyarrow snapshot when Ray restarts it.
- LearnerRank / LearnerGroup: N ranks of a `Learner` in one torch.distributed group (a
  placement group places them); each runs a `LearnerLoop` (two sampled batches in flight);
  rank 0 publishes weights with one `ray.put` every `sync_every` updates. A lost rank makes
  the driver rebuild the group from the latest checkpoint.
- CoordinatorActor: a `Coordinator` plus the status page and Ray's Prometheus metrics.

Weights and sampled batches travel through Ray's object store as numpy arrays (zero-copy
reads); chunks travel as msgpack bytes so the replay can validate them (docs/distributed.md).

The driver's side: `distributed.RayParts` runs against these and makes no Ray call itself
(tests/test_layering.py), so tests drive it over plain fakes (tests/test_supervisor.py).
- RayCluster: joins the cluster (RAY_ADDRESS) or starts a local Ray sized by `resources_needed`.
- CoordinatorHandle, ShardHandle, RolloutWorkerHandle, LearnerRankHandle: one per actor; a
  question blocks and returns a plain value (a shard's: a `Pending`, so the driver asks every
  shard before it waits on one), a report or setting is sent without waiting.
- RunCall: an actor's running `run()`; `ended()` says how it ended (`supervisor.RunEnded`).
"""

from __future__ import annotations

import logging
import math
import os
import secrets
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Generic, TypeVar, cast

import ray
from ray.actor import ActorClass
from ray.util import metrics as ray_metrics

from poaql_dist import metric_names as mn
from poaql_dist.chunks.wire import encode_chunk
from poaql_dist.config import Config, config_from_dict, resources_needed
from poaql_dist.learning.learner import Learner, LearnerDiverged, UpdateResult
from poaql_dist.learning.learner_group import (
    ProcessGroupSync,
    backend_for,
    free_port,
)
from poaql_dist.learning.rollout import Chunk, Rollout, chunk_worker_id
from poaql_dist.runtime.loops import LearnerLoop, PartLost, RolloutLoop
from poaql_dist.runtime.services import (
    AddReply,
    ControlState,
    Coordinator,
    LearnerDrain,
    ReplayServer,
    ShardDrain,
    ShardStats,
)
from poaql_dist.runtime.supervisor import GroupUnplaced, RunEnded
from poaql_dist.status.server import StatusServer, ensure_port_free

log = logging.getLogger("poaql.ray")

_T = TypeVar("_T")


def _restarted() -> bool:
    """Whether Ray restarted this actor after a failure (its deprecated accessor warns)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return bool(ray.get_runtime_context().was_current_actor_reconstructed)


def _process_defaults() -> None:
    """What every actor process sets first: one torch thread, glibc keeping freed pages."""
    import torch

    from poaql_dist.allocator import keep_freed_memory

    torch.set_num_threads(1)
    keep_freed_memory()


class RayReply(Generic[_T]):
    """A `Pending` over an ObjectRef, for the driver: Ray's errors propagate as they are."""

    def __init__(self, ref: Any) -> None:
        self.ref = ref

    def result(self, timeout_s: float | None = None) -> _T:
        return cast("_T", ray.get(self.ref, timeout=timeout_s))


class ShardReply(RayReply[_T]):
    """A `Pending` over a replay shard's ObjectRef, for the driver: a shard that died (Ray
    restarts it) surfaces as `PartLost`, so one poll goes on without that shard's answer."""

    def result(self, timeout_s: float | None = None) -> _T:
        try:
            return super().result(timeout_s)
        except ray.exceptions.RayActorError:
            raise PartLost("replay shard died") from None


class RayPending(RayReply[_T]):
    """A `Pending` over an ObjectRef, for the loops: a dead actor surfaces as `PartLost` (the
    loop goes on without that call's result)."""

    def result(self, timeout_s: float | None = None) -> _T:
        try:
            return super().result(timeout_s)
        except ray.exceptions.RayActorError:
            raise PartLost("actor died") from None


class RayReplayPort:
    """A `ReplayPort` over a ReplayShard actor handle."""

    def __init__(self, shard: Any) -> None:
        self.shard = shard

    def add_chunk(self, chunk: Chunk) -> RayPending[AddReply]:
        # Encoded here, in the worker's process: the shard validates what arrives.
        return RayPending(self.shard.add_encoded.remote(encode_chunk(chunk)))

    def sample(self, batch: int) -> RayPending[Any]:
        return RayPending(self.shard.sample.remote(batch))

    def lag(self) -> float:
        return float(RayPending[float](self.shard.lag.remote()).result())


class RayControl:
    """A `ControlPort` over the CoordinatorActor: weights travel as one `ray.put` per
    publication, read by every worker of a node from that node's object store."""

    def __init__(self, coordinator: Any) -> None:
        self.coordinator = coordinator

    def latest(self) -> ControlState:
        return cast("ControlState", ray.get(self.coordinator.latest.remote()))

    def fetch(self, handle: Any) -> dict[str, Any]:
        return cast("dict[str, Any]", ray.get(handle))

    def publish(self, version: int, weights: dict[str, Any]) -> None:
        # Wrapped in a list: Ray resolves an object ref passed as an argument itself, and the
        # coordinator is to keep the ref (`_CoordinatorActor.publish` unwraps it).
        self.coordinator.publish.remote(version, [ray.put(weights)])

    def report_worker(self, worker: int, stats: dict[str, Any]) -> None:
        self.coordinator.report_worker.remote(worker, stats)


class _RolloutWorker:
    def __init__(self, cfg_dict: dict[str, Any], worker: int) -> None:
        _process_defaults()
        self.cfg = config_from_dict(cfg_dict)
        if self.cfg.runtime.worker_nice:
            os.nice(self.cfg.runtime.worker_nice)  # see RuntimeConfig.worker_nice
        self.worker = worker
        self.node = ray.get_runtime_context().get_node_id()
        self.rollout = Rollout(self.cfg, worker=chunk_worker_id(worker))
        self.env_steps = 0

    def pid(self) -> int:
        return os.getpid()

    def run(self, coordinator: Any, shards: list[Any], max_inflight: int = 2) -> int:
        """Collect and push chunks until the coordinator says stop; returns env steps."""
        t = self.cfg.train
        loop = RolloutLoop(
            self.rollout,
            RayControl(coordinator),
            [RayReplayPort(s) for s in shards],
            worker=self.worker,
            chunk_steps=t.chunk_steps,
            max_lag=ReplayServer.max_lag(self.cfg),
            max_inflight=max_inflight,
            node=self.node,
        )
        loop.env_steps = self.env_steps  # a relaunched loop in the same process goes on counting
        self.env_steps = loop.run()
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
        # Egoistic samples the snapshot it started from held (0 when it started empty).
        self.restored_inserted = self.inserted if self.restored else 0

    def pid(self) -> int:
        return os.getpid()

    def ledger(self) -> dict[str, int]:
        """This incarnation's counts for the driver's chunk accounting (`RayParts.ledger`)."""
        return {
            "pid": os.getpid(),
            "inserted": self.inserted,
            "restored_inserted": self.restored_inserted,
            "ego": self.replay.ego.size,
        }


class _LearnerRank:
    """One rank of the learner group: a `Learner` and its `LearnerLoop`.

    Built by `LearnerGroup.build`: `rendezvous` (rank 0's address and a free port), then
    `join` on every rank at once (the process group forms; rank 0's state, from the driver,
    is broadcast so all ranks start bit-identical), then `run`. Ranks are not restarted by
    Ray: when one dies the driver rebuilds the whole group from the latest checkpoint.
    """

    def __init__(self, cfg_dict: dict[str, Any], rank: int, world_size: int) -> None:
        _process_defaults()
        self.cfg = config_from_dict(cfg_dict)
        self.rank = rank
        self.world_size = world_size
        self.node = ray.get_runtime_context().get_node_id()
        self.learner = Learner(self.cfg)
        self.lock = threading.Lock()
        self.loop: LearnerLoop | None = None
        self.restored_from: str | None = None
        # Since the last drain (`drain`): updates stepped and skipped, samples drawn, metrics.
        self._updates = 0
        self._skipped = 0
        self._drawn: float = 0
        self._metrics: list[dict[str, float]] = []

    def rendezvous(self) -> tuple[str, int]:
        """Rank 0's node address (as Ray knows it) and a port free there."""
        host = ray.util.get_node_ip_address()
        return host, free_port(host)

    def join(self, address: str, port: int, state: dict[str, Any] | None) -> str | None:
        """Form the process group and start from rank 0's `state` (None: fresh)."""
        if self.world_size > 1:
            sync = ProcessGroupSync(
                self.rank,
                self.world_size,
                address,
                port,
                backend=backend_for(self.learner.device),
                timeout_s=self.cfg.runtime.learner_timeout_s,
                local_ip=ray.util.get_node_ip_address(),
            )
            self.learner.attach(sync)
            state = sync.broadcast(state if self.rank == 0 else None)
        if state is not None:
            self.learner.load_state_dict(state["learner"])
            self.restored_from = state.get("path")
        return self.restored_from

    def _on_update(self, result: UpdateResult, drawn: float) -> None:
        with self.lock:
            if result.stepped:
                self._updates += 1
                self._metrics.append(result.metrics)
            else:
                self._skipped += 1
            self._drawn += drawn

    def run(self, coordinator: Any, shards: list[Any]) -> int:
        """Update until the coordinator says stop, two sample requests always in flight."""
        t, rt = self.cfg.train, self.cfg.runtime
        self.loop = LearnerLoop(
            self.learner,
            RayControl(coordinator),
            [RayReplayPort(s) for s in shards],
            batch=t.batch_size,
            sync_every=rt.sync_every,
            on_update=self._on_update,
            lock=self.lock,
        )
        return self.loop.run()

    def drain(self) -> LearnerDrain:
        with self.lock:
            updates, skipped, drawn, metrics = (
                self._updates, self._skipped, self._drawn, self._metrics
            )  # fmt: skip
            self._updates, self._skipped, self._drawn, self._metrics = 0, 0, 0, []
        loop = self.loop
        total = (loop.idle_s + loop.busy_s) if loop else 0.0
        return LearnerDrain(
            rank=self.rank,
            pid=os.getpid(),
            node=self.node,
            updates=updates,
            skipped=skipped,
            drawn=drawn,
            metrics=metrics,
            updates_total=self.learner.updates,
            skipped_total=self.learner.skipped,
            idle_fraction=loop.idle_s / total if loop and total > 0 else float("nan"),
        )

    def weights(self) -> tuple[int, dict[str, Any]]:
        with self.lock:
            return self.learner.weights()

    def state_dict(self) -> dict[str, Any]:
        with self.lock:
            return self.learner.state_dict()

    def parameters(self) -> dict[str, Any]:
        """Online and target parameters as numpy arrays (the bit-identity test reads them)."""
        with self.lock:
            models = (("online", self.learner.online), ("target", self.learner.target))
            return {
                "updates": self.learner.updates,
                **{
                    f"{name}.{k}": v.detach().cpu().numpy().copy()
                    for name, model in models
                    for k, v in model.state_dict().items()
                },
            }

    def restored(self) -> str | None:
        return self.restored_from

    def pid(self) -> int:
        return os.getpid()


class _CoordinatorActor(Coordinator):
    """The coordinator, its status page, and Ray custom metrics (Prometheus endpoint)."""

    GAUGES = (
        mn.ENV_STEPS_PER_S,
        mn.AGENT_STEPS_PER_S,
        mn.UPDATES_PER_S,
        mn.REPLAY_EGO,
        mn.REPLAY_ALT,
        mn.REPLAY_RATIO,
        mn.POLICY_LAG,
        mn.LOSS,
        mn.EPSILON,
        mn.EVAL_COMPLETE_RATE,
        mn.EVAL_SUCCESS_RATE,
        mn.EVAL_THROUGHPUT,
        mn.LEARNER_IDLE,
    )

    def __init__(self, cfg_dict: dict[str, Any]) -> None:
        super().__init__(config_from_dict(cfg_dict))
        rt = self.cfg.runtime
        token = secrets.token_urlsafe(16) if rt.dashboard_token == "auto" else rt.dashboard_token
        self.server = StatusServer(
            self.status, rt.dashboard_host, rt.dashboard_port, token=token or None
        )
        self.gauges = {
            k: ray_metrics.Gauge(f"poaql_{k}", description=f"poaql-dist {k}", tag_keys=("run",))
            for k in self.GAUGES
        }
        self.restart_counter = ray_metrics.Counter(
            "poaql_worker_restarts", description="rollout worker restarts", tag_keys=("run",)
        )

    def url(self) -> str:
        return self.server.url

    def publish(self, version: int, weights: Any) -> None:
        """`weights`: [object ref], as `RayControl.publish` sends it; the coordinator keeps
        the ref itself (a ref inside `latest`'s reply reaches the caller unresolved)."""
        super().publish(version, weights[0])

    def report_cluster(self, cluster: dict[str, Any]) -> None:
        """The driver's view of the Ray nodes: each node, alive or lost, and the losses."""
        with self.lock:
            self.cluster = dict(cluster)

    def status(self) -> dict[str, Any]:
        out = super().status()
        with self.lock:
            out["cluster"] = dict(getattr(self, "cluster", {}))
        return out

    def add_row(self, row: dict[str, Any]) -> None:
        super().add_row(row)
        for k, g in self.gauges.items():
            v = row.get(k)
            if isinstance(v, (int, float)) and v == v:
                g.set(float(v), tags={"run": self.cfg.name})

    def report_worker(self, worker: int, stats: dict[str, Any]) -> None:
        before = self.restart_total()
        super().report_worker(worker, stats)
        if (grown := self.restart_total() - before) > 0:
            self.restart_counter.inc(float(grown), tags={"run": self.cfg.name})


def _actor_class(cls: type[_T], **options: Any) -> ActorClass[_T]:
    """`ray.remote(**options)(cls)`. Ray's stubs type the options form for remote functions
    only (no `max_concurrency`), so the decorator is called through `Any`."""
    return cast("ActorClass[_T]", cast(Any, ray.remote)(**options)(cls))


# Threaded so that pid() and other small calls are served while run() loops.
RolloutWorker = _actor_class(_RolloutWorker, num_cpus=1, max_restarts=-1, max_concurrency=2)
ReplayShard = _actor_class(_ReplayShard, num_cpus=0.5, max_restarts=-1)
# max_restarts=0: a lost rank is replaced by rebuilding the whole group (a process group
# cannot take in a new member), see `LearnerGroup`.
LearnerRank = _actor_class(_LearnerRank, num_cpus=1, max_restarts=0, max_concurrency=4)
CoordinatorActor = _actor_class(_CoordinatorActor, num_cpus=0, max_restarts=-1, max_concurrency=8)


# ---- the driver's side: plain handles on the actors ------------------------------------------
class RayCluster:
    """The driver's Ray: the cluster's when RAY_ADDRESS is set (e.g. under `ray job submit`),
    else a local instance started for this run; a Ray already running in this process (a test
    session) is used as it is, and only one this object started is shut down."""

    def __init__(self, cfg: Config) -> None:
        self.started = False
        self.dashboard_url: str | None = None
        if ray.is_initialized():
            return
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
        self.started = True
        self.dashboard_url = context.dashboard_url or None

    def resources(self) -> dict[str, float]:
        """The cluster's resources in all ({"CPU": 16.0, "GPU": 1.0, ...})."""
        return cast("dict[str, float]", ray.cluster_resources())

    def nodes(self) -> list[dict[str, Any]]:
        """Every node the cluster has known: id, address, alive (Ray marks a node dead once
        its raylet fails the GCS health checks), its CPUs."""
        return [
            {
                "node": n["NodeID"],
                "address": n.get("NodeManagerAddress", ""),
                "alive": bool(n.get("Alive")),
                "cpus": float(n.get("Resources", {}).get("CPU", 0.0)),
            }
            for n in ray.nodes()
        ]

    def wait_for_runs(self, runs: Sequence[RunCall], timeout_s: float) -> None:
        """Wait until every one of `runs` has ended, or `timeout_s`."""
        refs = [run.ref for run in runs]
        ray.wait(refs, num_returns=len(refs), timeout=timeout_s)

    def shutdown(self) -> None:
        """Shut down the local Ray this object started (nothing otherwise)."""
        if self.started:
            ray.shutdown()


class RunCall:
    """An actor's running `run()` call."""

    def __init__(self, ref: Any) -> None:
        self.ref = ref

    def ended(self) -> RunEnded | None:
        """How it ended; None while it runs. A learner's LearnerDiverged propagates: the
        guard's verdict stops the run with its one-line error."""
        done, _ = ray.wait([self.ref], timeout=0)
        if not done:
            return None
        try:
            ray.get(self.ref)
            return RunEnded.FINISHED
        except LearnerDiverged:  # Ray's error is also an instance of the remote one
            raise
        except ray.exceptions.RayActorError:
            return RunEnded.PROCESS_DIED
        except ray.exceptions.RayTaskError:
            return RunEnded.TASK_FAILED


class ActorHandle:
    """A Ray actor behind a plain handle."""

    def __init__(self, actor: Any) -> None:
        self.actor = actor  # tests reach the actor's own methods through it

    def kill(self) -> None:
        """End the actor for good (Ray does not restart it)."""
        ray.kill(self.actor, no_restart=True)

    def pid(self, timeout_s: float = 30.0) -> int | None:
        """The actor's process id; None while it is down (dead, restarting, unreachable)."""
        try:
            return int(ray.get(self.actor.pid.remote(), timeout=timeout_s))
        except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
            return None


class CoordinatorHandle(ActorHandle):
    """The CoordinatorActor: questions block; reports and settings are sent without waiting."""

    def url(self) -> str:
        return cast("str", ray.get(self.actor.url.remote()))

    def status(self, timeout_s: float | None = None) -> dict[str, Any]:
        return cast("dict[str, Any]", ray.get(self.actor.status.remote(), timeout=timeout_s))

    def stop(self, timeout_s: float) -> None:
        """Raise the stop flag (every loop ends at its next look), waiting for the actor."""
        ray.get(self.actor.stop.remote(), timeout=timeout_s)

    def set_epsilon(self, epsilon: float) -> None:
        self.actor.set_epsilon.remote(epsilon)

    def worker_restarted(self, worker: int) -> None:
        self.actor.worker_restarted.remote(worker)

    def reset_version(self) -> None:
        self.actor.reset_version.remote()

    def set_rejected(self, by_reason: dict[str, int]) -> None:
        self.actor.set_rejected.remote(by_reason)

    def report_learner(self, stats: dict[str, Any]) -> None:
        self.actor.report_learner.remote(stats)

    def report_cluster(self, cluster: dict[str, Any]) -> None:
        self.actor.report_cluster.remote(cluster)

    def add_row(self, row: dict[str, Any]) -> None:
        self.actor.add_row.remote(row)

    def set_evaluation(self, table: list[dict[str, Any]]) -> None:
        self.actor.set_evaluation.remote(table)


class ShardHandle(ActorHandle):
    """A ReplayShard actor. Its answers are `Pending`: ask every shard, then wait."""

    def stats(self) -> ShardReply[ShardStats]:
        return ShardReply(self.actor.stats.remote())

    def drain(self) -> ShardReply[ShardDrain]:
        return ShardReply(self.actor.drain.remote())

    def ledger(self) -> ShardReply[dict[str, int]]:
        return ShardReply(self.actor.ledger.remote())

    def snapshot(self, directory: Path) -> ShardReply[None]:
        return ShardReply(self.actor.snapshot.remote(str(directory)))


class _LoopHandle(ActorHandle):
    """An actor whose `run()` loops against the run's coordinator and replay shards."""

    def __init__(
        self, actor: Any, coordinator: CoordinatorHandle, shards: Sequence[ShardHandle]
    ) -> None:
        super().__init__(actor)
        self.coordinator = coordinator
        self.shards = shards

    def run(self) -> RunCall:
        shards = [s.actor for s in self.shards]
        return RunCall(self.actor.run.remote(self.coordinator.actor, shards))


class RolloutWorkerHandle(_LoopHandle):
    """A RolloutWorker actor."""

    def restart(self) -> None:
        """End the worker's process: Ray starts a fresh one (max_restarts=-1)."""
        ray.kill(self.actor, no_restart=False)


class LearnerRankHandle(_LoopHandle):
    """A LearnerRank actor of the `LearnerGroup`."""

    def drain(self, timeout_s: float) -> LearnerDrain | None:
        """Its progress since the last drain; None if it died or did not answer in time."""
        try:
            return cast("LearnerDrain", ray.get(self.actor.drain.remote(), timeout=timeout_s))
        except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
            return None

    def weights(self) -> tuple[int, dict[str, Any]]:
        """Its policy version and weights; `PartLost` if it died."""
        return cast("tuple[int, dict[str, Any]]", RayPending(self.actor.weights.remote()).result())

    def state_dict(self) -> dict[str, Any]:
        """Its learner state; `PartLost` if it died."""
        return cast("dict[str, Any]", RayPending(self.actor.state_dict.remote()).result())


class LearnerGroup:
    """N `LearnerRank` actors in one placement group (strategy `runtime.learner_placement`)
    forming one torch.distributed group. `build` starts them from a learner state (None:
    fresh); `kill` ends them all (a rebuild after a failure is `kill` then `build`)."""

    def __init__(
        self, cfg: Config, coordinator: CoordinatorHandle, shards: Sequence[ShardHandle]
    ) -> None:
        self.cfg = cfg
        self.coordinator = coordinator
        self.shards = shards
        self.ranks: list[LearnerRankHandle] = []
        self.placement: Any = None
        self.builds = 0

    def build(self, state: dict[str, Any] | None, timeout_s: float = 300.0) -> str | None:
        from ray.util.placement_group import placement_group, remove_placement_group
        from ray.util.scheduling_strategies import (
            NodeAffinitySchedulingStrategy,
            PlacementGroupSchedulingStrategy,
        )

        self.builds += 1  # every try counts (a rank that dies as the group forms too)
        rt, n = self.cfg.runtime, self.cfg.runtime.learners
        cfg_dict = self.cfg.to_dict()
        if n == 1:
            # One rank keeps today's placement: beside the driver and its replay shards.
            here = ray.get_runtime_context().get_node_id()
            strategies: list[Any] = [NodeAffinitySchedulingStrategy(node_id=here, soft=True)]
        else:
            bundle = {"CPU": rt.learner_cpus} | (
                {"GPU": rt.learner_num_gpus} if rt.learner_num_gpus else {}
            )
            self.placement = placement_group([bundle] * n, strategy=rt.learner_placement)
            ready, _ = ray.wait([self.placement.ready()], timeout=timeout_s)
            if not ready:
                remove_placement_group(self.placement)
                self.placement = None
                raise GroupUnplaced(
                    f"the {n} learner ranks ({bundle} each, {rt.learner_placement}) could not be "
                    f"placed within {timeout_s:.0f} s: the cluster lacks the resources"
                )
            strategies = [
                PlacementGroupSchedulingStrategy(self.placement, placement_group_bundle_index=r)
                for r in range(n)
            ]
        actors: list[Any] = [
            LearnerRank.options(
                scheduling_strategy=strategies[r],
                num_cpus=rt.learner_cpus,
                num_gpus=rt.learner_num_gpus,
            ).remote(cfg_dict, r, n)
            for r in range(n)
        ]
        self.ranks = [LearnerRankHandle(a, self.coordinator, self.shards) for a in actors]
        try:
            address, port = RayPending[tuple[str, int]](actors[0].rendezvous.remote()).result(
                timeout_s
            )
        except ray.exceptions.GetTimeoutError:
            raise GroupUnplaced(
                f"learner rank 0 was not scheduled within {timeout_s:.0f} s: the Ray cluster "
                f"has no {rt.learner_cpus:g} CPUs (runtime.learner_cpus) free"
            ) from None
        state_ref = ray.put(state)
        joined = [
            actor.join.remote(address, port, state_ref if r == 0 else None)
            for r, actor in enumerate(actors)
        ]
        try:
            restored = ray.get(joined, timeout=timeout_s)
        except ray.exceptions.RayActorError:
            raise PartLost("a learner rank died while the group formed") from None
        except ray.exceptions.GetTimeoutError:
            raise GroupUnplaced(
                f"the learner ranks did not join within {timeout_s:.0f} s"
            ) from None
        return cast("str | None", restored[0])

    def kill(self) -> None:
        from ray.util.placement_group import remove_placement_group

        for rank in self.ranks:
            try:
                rank.kill()
            except Exception as exc:  # already gone
                log.debug("kill learner rank: %s", exc)
        self.ranks = []
        if self.placement is not None:
            remove_placement_group(self.placement)
            self.placement = None


def start_actors(
    cfg: Config, run_dir: Path, resume: bool
) -> tuple[CoordinatorHandle, list[ShardHandle], list[RolloutWorkerHandle]]:
    """Create coordinator, replay shards and rollout workers for one run (the learner group
    is built by the driver, `LearnerGroup`, from the state it holds).

    Workers are spread over nodes (SPREAD); replay shards share the driver's node (where
    they fit), the coordinator always does.
    """
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    ensure_port_free(cfg.runtime.dashboard_host, cfg.runtime.dashboard_port)
    cfg_dict = cfg.to_dict()
    here = ray.get_runtime_context().get_node_id()
    near = NodeAffinitySchedulingStrategy(node_id=here, soft=True)
    rt = cfg.runtime
    coordinator = CoordinatorHandle(
        # Pinned to the driver's node (it asks for no CPU, so it always fits there): a
        # coordinator on another node would go with that node, and its state (weights,
        # stop flag, status page) with it.
        CoordinatorActor.options(
            scheduling_strategy=NodeAffinitySchedulingStrategy(node_id=here, soft=False)
        ).remote(cfg_dict)
    )
    shards = []
    for k in range(cfg.runtime.replay_shards):
        snap = (
            run_dir / "replay"
            if cfg.runtime.replay_shards == 1
            else run_dir / "replay" / f"shard-{k}"
        )
        actor = ReplayShard.options(scheduling_strategy=near, num_cpus=rt.replay_cpus).remote(
            cfg_dict, k, str(snap), resume
        )
        shards.append(ShardHandle(actor))
    workers = [
        RolloutWorkerHandle(
            RolloutWorker.options(scheduling_strategy="SPREAD", num_cpus=rt.worker_cpus).remote(
                cfg_dict, w
            ),
            coordinator,
            shards,
        )
        for w in range(cfg.runtime.workers)
    ]
    return coordinator, shards, workers
