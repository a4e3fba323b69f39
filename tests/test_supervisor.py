"""The distributed run's supervision without Ray: the plain `Supervisor`'s decisions driven with
plain values, then `RayParts` (the Ray mode's parts) over plain fake handles in place of the
actors: a failed worker loop is relaunched, a worker whose chunks are all rejected is
restarted once, a failed learner rank rebuilds the group from the latest checkpoint, too many
rebuilds stop the run, and each poll's progress is summed from the shards and ranks."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from poaql_dist.config import Config, load_config
from poaql_dist.env.batched import EpisodeStats
from poaql_dist.runtime.distributed import RayActors, RayParts
from poaql_dist.runtime.driver import Counters
from poaql_dist.runtime.loops import Done
from poaql_dist.runtime.services import Coordinator, LearnerDrain, ShardDrain, ShardStats
from poaql_dist.runtime.supervisor import GroupFailed, Rebuild, RunEnded, Supervisor
from poaql_dist.storage import save_checkpoint


def shard_stats(
    shard: int = 0,
    streaks: dict[int | str, int] | None = None,
    by_worker: dict[int | str, int] | None = None,
    by_reason: dict[str, int] | None = None,
    ego: int = 0,
    alt: int = 0,
    memory: str = "",
) -> ShardStats:
    """A shard's stats with the given rejections (their total is `rejected`)."""
    by_reason = by_reason or {}
    return ShardStats(
        shard=shard, ego=ego, alt=alt, inserted=ego, drawn=0, rejected=sum(by_reason.values()),
        rejected_by_reason=by_reason, rejected_by_worker=by_worker or {},
        rejection_streaks=streaks or {}, restored=False, memory=memory,
    )  # fmt: skip


# ---- the supervisor's decisions ---------------------------------------------------------------
def test_a_worker_whose_last_k_chunks_were_all_rejected_is_restarted_once() -> None:
    sup = Supervisor(workers=2, ranks=1, max_rejected_chunks=4)
    # Worker 1 (chunk id 2): 3 rejected in a row on one shard, 1 on the other: 4 = K.
    stats = [
        shard_stats(0, {2: 3}, {2: 3}, {"view": 3}),
        shard_stats(1, {2: 1, 1: 0}, {2: 1}, {"ret": 1}),
    ]
    assert sup.rejected_workers(stats) == [1]
    assert sup.rejection_restarts == 1 and sup.rejected == 4
    assert sup.rejected_by_reason == {"view": 3, "ret": 1}
    # The same streak, seen again before the restarted worker sent anything: no second restart.
    assert sup.rejected_workers(stats) == [] and sup.rejection_restarts == 1
    # A worker whose latest chunk on one shard was accepted (streak 0 there) is left alone.
    left_alone = [shard_stats(0, {1: 9}, {1: 9}, {"view": 9}), shard_stats(1, {1: 0})]
    assert sup.rejected_workers(left_alone) == []


def test_the_supervisor_restarts_failed_workers_and_rebuilds_the_group() -> None:
    sup = Supervisor(workers=2, ranks=3, max_rejected_chunks=4, max_group_rebuilds=2)
    assert not sup.worker_ended(0, RunEnded.FINISHED)  # stopped: nothing to do
    assert sup.worker_ended(1, RunEnded.PROCESS_DIED) and sup.worker_ended(1, RunEnded.TASK_FAILED)
    assert sup.worker_failures == 2
    assert sup.ranks_ended([], builds=1) is None
    assert sup.ranks_ended([(0, RunEnded.FINISHED)], builds=1) is None
    # Rank 2's process died, rank 0's collective failed with it: one rebuild, rank 2 counts.
    assert sup.ranks_ended(
        [(0, RunEnded.TASK_FAILED), (2, RunEnded.PROCESS_DIED)], builds=1
    ) == Rebuild((2,))
    # No process died (a collective timed out): the first failed rank counts the restart.
    assert sup.ranks_ended([(1, RunEnded.TASK_FAILED)], builds=2) == Rebuild((1,))
    assert sup.rank_restarts == [0, 1, 1]
    with pytest.raises(GroupFailed, match="failed 2 times"):
        sup.ranks_ended([(0, RunEnded.PROCESS_DIED)], builds=3)


# ---- fakes for the actor handles of ray_actors --------------------------------------------------
class FakeRun:
    """A `RunCall`: running until the test says how it ended."""

    def __init__(self) -> None:
        self.how: RunEnded | None = None

    def ended(self) -> RunEnded | None:
        return self.how


class FakeCluster:
    def __init__(self) -> None:
        self.waited_for: list[FakeRun] = []
        self.shut_down = False

    def wait_for_runs(self, runs: list[FakeRun], timeout_s: float) -> None:
        self.waited_for = list(runs)

    def nodes(self) -> list[dict[str, Any]]:
        return [dict(n) for n in getattr(self, "node_list", [])]

    def shutdown(self) -> None:
        self.shut_down = True


class FakeCoordinator(Coordinator):
    """A `CoordinatorHandle` over the in-process `Coordinator` (what the actor hosts)."""

    url_text = "http://127.0.0.1:1/"
    killed = False

    def url(self) -> str:
        return self.url_text

    def status(self, timeout_s: float | None = None) -> dict[str, Any]:
        return super().status()

    def stop(self, timeout_s: float = 0.0) -> None:
        super().stop()

    def kill(self) -> None:
        self.killed = True

    def report_cluster(self, cluster: dict[str, Any]) -> None:
        self.cluster = cluster


class FakeShard:
    """A `ShardHandle` answering what the test sets (`stats_reply`, `drains`)."""

    def __init__(self, shard: int) -> None:
        self.stats_reply = shard_stats(shard)
        self.drains: list[ShardDrain] = []  # handed out in order, then empty drains
        self.snapshots: list[Path] = []
        self.killed = False

    def stats(self) -> Done[ShardStats]:
        return Done(self.stats_reply)

    def drain(self) -> Done[ShardDrain]:
        return Done(self.drains.pop(0) if self.drains else ShardDrain())

    def ledger(self) -> Done[dict[str, int]]:
        """pid, inserted, restored_inserted, ego (`ledger_reply`, or one derived from stats)."""
        reply = getattr(self, "ledger_reply", None)
        st = self.stats_reply
        return Done(reply or {"pid": 1, "inserted": st.inserted, "restored_inserted": 0,
                              "ego": st.ego})  # fmt: skip

    def snapshot(self, directory: Path) -> Done[None]:
        self.snapshots.append(directory)
        return Done(None)

    def kill(self) -> None:
        self.killed = True


class FakeWorker:
    """A `RolloutWorkerHandle`: every `run()` is a new `FakeRun`."""

    def __init__(self) -> None:
        self.runs: list[FakeRun] = []
        self.restarts = 0
        self.killed = False

    def run(self) -> FakeRun:
        self.runs.append(FakeRun())
        return self.runs[-1]

    def restart(self) -> None:
        self.restarts += 1

    def kill(self) -> None:
        self.killed = True


class FakeRank(FakeWorker):
    """A `LearnerRankHandle`; `drain` answers `reply` (None: dead or silent)."""

    def __init__(self, rank: int, state: dict[str, Any] | None) -> None:
        super().__init__()
        self.state = state
        self.reply: LearnerDrain | None = learner_drain(rank)

    def drain(self, timeout_s: float) -> LearnerDrain | None:
        return self.reply

    def weights(self) -> tuple[int, dict[str, Any]]:
        return 7, {"w": 1}

    def state_dict(self) -> dict[str, Any]:
        return {"state of": self.state}


class FakeGroup:
    """A `LearnerGroup`: `build` makes fresh `FakeRank`s from the state it is given."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.ranks: list[FakeRank] = []
        self.builds = 0
        self.built_from: list[dict[str, Any] | None] = []
        self.kills = 0

    def build(self, state: dict[str, Any] | None, timeout_s: float = 300.0) -> None:
        self.ranks = [FakeRank(r, state) for r in range(self.size)]
        self.builds += 1
        self.built_from.append(state)

    def kill(self) -> None:
        self.ranks = []
        self.kills += 1


def learner_drain(rank: int, updates: int = 0, drawn: float = 0.0) -> LearnerDrain:
    return LearnerDrain(
        rank=rank, pid=100 + rank, node=f"node-{rank}", updates=updates, skipped=0,
        drawn=drawn, metrics=[{"loss": 0.5}] * updates, updates_total=10 * updates,
        skipped_total=1, idle_fraction=0.25,
    )  # fmt: skip


def fake_parts(
    tmp_path: Path, workers: int = 2, learners: int = 1
) -> tuple[RayParts, RayActors, Config]:
    cfg = load_config(
        None, [f"runtime.workers={workers}", f"runtime.learners={learners}",
               "runtime.replay_shards=2", "runtime.max_rejected_chunks=4"]
    )  # fmt: skip
    actors = RayActors(
        cluster=FakeCluster(),
        coordinator=FakeCoordinator(cfg),
        shards=[FakeShard(0), FakeShard(1)],
        workers=[FakeWorker() for _ in range(workers)],
        group=FakeGroup(learners),
    )
    return RayParts(cfg, Counters(), tmp_path, actors=actors, poll_s=0.0), actors, cfg


# ---- RayParts over the fakes --------------------------------------------------------------------
def test_a_poll_sums_the_shards_and_takes_rank_0s_updates(tmp_path: Path) -> None:
    parts, actors, _ = fake_parts(tmp_path, learners=2)
    episode = EpisodeStats(
        env_index=0, length=4, soc=9, complete_rate=1.0, success=True, makespan=4,
        lower_bound=3, terminated=True, agents=3, tasks=3,
    )  # fmt: skip
    shards, group = actors.shards, actors.group
    shards[0].drains = [ShardDrain(env_steps=16, episodes=[episode], inserted=40, chunks=2)]
    shards[1].drains = [ShardDrain(env_steps=8, inserted=20, chunks=1)]
    prog = parts.step(0.3)  # launches the group and the workers first
    assert group.builds == 1 and [len(w.runs) for w in actors.workers] == [1, 1]
    assert (prog.env_steps, prog.episodes, prog.samples_inserted) == (24, [episode], 60)
    assert prog.updates == 0 and prog.samples_drawn == 0
    group.ranks[0].reply = learner_drain(0, updates=3, drawn=48.0)
    group.ranks[1].reply = None  # dead, or no answer in 30 s
    prog = parts.step(0.2)
    assert prog.env_steps == 0 and prog.updates == 3 and prog.samples_drawn == 48.0
    assert prog.metrics == [{"loss": 0.5}] * 3
    status = actors.coordinator.status()
    assert status["epsilon"] == 0.2
    ranks = status["learner"]["ranks"]
    assert ranks[0]["alive"] and ranks[0]["pid"] == 100 and ranks[0]["updates"] == 30
    assert ranks[1]["alive"] is False and status["learner"]["group_rebuilds"] == 0
    assert parts.extra_metrics()["learner_idle"] == 0.25
    # The replay's sizes and snapshots go to every shard; the memory line comes from the first.
    shards[0].stats_reply = shard_stats(0, ego=5, alt=2, memory="12 B/egoistic sample")
    shards[1].stats_reply = shard_stats(1, ego=7, alt=1)
    assert parts.replay_sizes() == (12, 3) and parts.memory_estimate() == "12 B/egoistic sample"
    parts.save_replay(tmp_path / "replay")
    assert [s.snapshots for s in shards] == [[tmp_path / "replay" / f"shard-{k}"] for k in (0, 1)]
    assert parts.weights() == (7, {"w": 1})


def test_a_failed_worker_loop_is_relaunched_and_a_finished_one_is_not(tmp_path: Path) -> None:
    parts, actors, _ = fake_parts(tmp_path)
    parts.step(0.5)
    first, second = actors.workers
    first.runs[-1].how = RunEnded.FINISHED
    second.runs[-1].how = RunEnded.PROCESS_DIED
    parts.step(0.5)
    assert len(first.runs) == 1 and len(second.runs) == 2  # a new run() on Ray's restart
    assert parts.supervisor.worker_failures == 1
    shown = {w["worker"]: w for w in actors.coordinator.status()["workers"]}
    assert shown[1]["alive"] is False  # until the new process reports
    second.runs[-1].how = RunEnded.TASK_FAILED
    parts.step(0.5)
    assert len(second.runs) == 3 and parts.supervisor.worker_failures == 2
    assert first.restarts == second.restarts == 0  # a failed loop needs no kill


def test_a_worker_whose_chunks_are_all_rejected_is_restarted_once(tmp_path: Path) -> None:
    parts, actors, _ = fake_parts(tmp_path)
    shards = actors.shards
    # Worker 1 (chunk id 2): 3 + 1 rejected in a row on the two shards: K = 4.
    shards[0].stats_reply = shard_stats(0, {2: 3}, {2: 3}, {"view": 3})
    shards[1].stats_reply = shard_stats(1, {2: 1}, {2: 1}, {"ret": 1})
    parts.step(0.5)
    parts.step(0.5)  # the same streak again: no second restart
    assert [w.restarts for w in actors.workers] == [0, 1]
    assert actors.coordinator.status()["rejected"] == {"view": 3, "ret": 1}
    metrics = parts.extra_metrics()
    assert metrics["rejected_chunks"] == 4 and metrics["rejection_restarts"] == 1
    assert (metrics["rejected_ret"], metrics["rejected_view"]) == (1, 3)


def test_a_failed_rank_rebuilds_the_group_from_the_latest_checkpoint(tmp_path: Path) -> None:
    parts, actors, cfg = fake_parts(tmp_path, learners=2)
    parts.restore({"updates": 5}, tmp_path / "replay")  # a resumed run's state
    parts.step(0.5)
    group, coordinator = actors.group, actors.coordinator
    assert group.builds == 1 and group.built_from == [{"learner": {"updates": 5}}]
    coordinator.publish(9, ["weights"])
    # No checkpoint yet: rank 1's process died (rank 0's collective failed with it).
    group.ranks[0].runs[-1].how = RunEnded.TASK_FAILED
    group.ranks[1].runs[-1].how = RunEnded.PROCESS_DIED
    parts.step(0.5)
    assert group.kills == 1 and group.builds == 2 and group.built_from[-1] == group.built_from[0]
    assert parts.learner_restarts == 1 and parts.supervisor.rank_restarts == [0, 1]
    assert coordinator.latest()[0] == -1  # the rebuilt group publishes anew
    assert [len(r.runs) for r in group.ranks] == [1, 1]  # the new ranks run
    # With a checkpoint, the next rebuild starts from it.
    save_checkpoint(tmp_path / "checkpoints", 123, {"config": cfg.to_dict(), "learner": {}})
    group.ranks[0].runs[-1].how = RunEnded.TASK_FAILED
    parts.step(0.5)
    assert group.built_from[-1]["path"].endswith("ckpt-000000000123.pt")
    assert parts.supervisor.rank_restarts == [1, 1]
    assert actors.coordinator.status()["learner"]["group_rebuilds"] == 2


def test_the_run_stops_after_too_many_group_rebuilds(tmp_path: Path) -> None:
    parts, actors, _ = fake_parts(tmp_path)
    parts.step(0.5)
    limit = parts.supervisor.max_group_rebuilds
    for _ in range(limit):
        actors.group.ranks[0].runs[-1].how = RunEnded.PROCESS_DIED
        parts.step(0.5)
    assert parts.learner_restarts == limit
    actors.group.ranks[0].runs[-1].how = RunEnded.PROCESS_DIED
    with pytest.raises(GroupFailed, match=f"failed {limit} times"):
        parts.step(0.5)


def test_rebuilds_with_updates_between_them_never_stop_the_run(tmp_path: Path) -> None:
    """The limit is on rebuilds in a row: a group that took an update since its last
    rebuild starts the count again (a long run may lose ranks more often than the limit)."""
    parts, actors, _ = fake_parts(tmp_path)
    parts.step(0.5)
    limit = parts.supervisor.max_group_rebuilds
    for _ in range(2 * limit):
        actors.group.ranks[0].runs[-1].how = RunEnded.PROCESS_DIED
        parts.step(0.5)  # rebuilt; the new rank 0 takes an update at the next poll
        actors.group.ranks[0].reply = learner_drain(0, updates=1)
        parts.step(0.5)
    assert parts.learner_restarts == 2 * limit


def test_close_keeps_the_tables_with_the_run_and_ends_every_actor(tmp_path: Path) -> None:
    parts, actors, _ = fake_parts(tmp_path)
    actors.coordinator.report_worker(0, {"env_steps": 40, "pid": 1})
    parts.step(0.5)
    runs = [*parts.worker_runs.values(), *parts.learner_runs]
    parts.close()
    assert actors.coordinator.stopped and actors.cluster.waited_for == runs
    workers = json.loads((tmp_path / "workers.json").read_text())
    assert [w["worker"] for w in workers] == [0] and workers[0]["env_steps"] == 40
    learners = json.loads((tmp_path / "learners.json").read_text())
    assert [r["rank"] for r in learners["ranks"]] == [0] and learners["group_rebuilds"] == 0
    assert actors.group.kills == 1 and actors.coordinator.killed
    assert all(a.killed for a in [*actors.workers, *actors.shards])
    assert actors.cluster.shut_down


def test_the_chunk_ledger_counts_each_drain_once_across_a_shard_restart(tmp_path: Path) -> None:
    """Shard 0 takes 40 samples, dies, and its new incarnation restores a snapshot of 30 and
    takes 10 more: 10 were lost with it, and counted = in replay + evicted - restored at the
    start + lost. A drain that does not match the shard's own count breaks the identity."""
    parts, actors, _ = fake_parts(tmp_path)
    shard = actors.shards[0]
    shard.drains = [ShardDrain(env_steps=16, inserted=40, chunks=2)]
    shard.ledger_reply = {"pid": 11, "inserted": 40, "restored_inserted": 0, "ego": 40}
    parts.step(0.5)
    shard.drains = [ShardDrain(env_steps=4, inserted=10, chunks=1)]
    shard.ledger_reply = {"pid": 12, "inserted": 40, "restored_inserted": 30, "ego": 25}
    parts.step(0.5)
    acc = parts.account()
    assert acc["shards"][0]["restarts"] == [{"counted": 40, "restored": 30, "lost": 10}]
    assert (acc["accepted_samples"], acc["accepted_chunks"], acc["in_replay"]) == (50, 3, 25)
    assert (acc["evicted"], acc["lost_at_shard_restarts"], acc["shard_restarts"]) == (15, 10, 1)
    assert acc["identity_holds"] is True
    # The shard reports 5 more inserted than the driver drained: counted twice or half-applied.
    shard.ledger_reply = {"pid": 12, "inserted": 45, "restored_inserted": 30, "ego": 30}
    parts.step(0.5)
    assert parts.account()["identity_holds"] is False
    parts.close()
    saved = json.loads((tmp_path / "accounting.json").read_text())
    assert saved["accepted_samples"] == 50 and saved["identity_holds"] is False


def test_a_lost_node_and_a_joined_one_are_on_the_status(tmp_path: Path) -> None:
    parts, actors, _ = fake_parts(tmp_path)
    cluster = actors.cluster
    head = {"node": "aa" * 28, "address": "10.0.0.1", "alive": True, "cpus": 2.0}
    node2 = {"node": "bb" * 28, "address": "10.0.0.2", "alive": True, "cpus": 2.0}
    cluster.node_list = [head, node2]
    parts.step(0.5)
    assert actors.coordinator.cluster["alive"] == 2 and actors.coordinator.cluster["lost"] == 0
    cluster.node_list = [head, {**node2, "alive": False}]
    parts.step(0.5)
    seen = actors.coordinator.cluster
    assert (seen["alive"], seen["lost"], seen["joined"]) == (1, 1, 0)
    lost = next(n for n in seen["nodes"] if n["node"] == node2["node"])
    assert lost["alive"] is False and lost["lost_at_s"] is not None
    back = {**node2, "node": "cc" * 28}  # `ray start` again: a new node id at the same address
    cluster.node_list = [head, {**node2, "alive": False}, back]
    parts.step(0.5)
    seen = actors.coordinator.cluster
    assert (seen["alive"], seen["lost"], seen["joined"]) == (2, 1, 1)
    assert [sorted(e) for e in seen["events"]] == [["lost", "t_s"], ["joined", "t_s"]]


def test_a_group_that_no_longer_fits_stops_the_run_with_one_line(tmp_path: Path) -> None:
    from poaql_dist.runtime.supervisor import GroupUnplaced

    parts, actors, _ = fake_parts(tmp_path, learners=2)
    parts.step(0.5)
    group = actors.group

    def unplaced(state: dict[str, Any] | None, timeout_s: float = 300.0) -> None:
        raise GroupUnplaced("the 2 learner ranks could not be placed within 120 s")

    group.build = unplaced  # type: ignore[method-assign]
    parts.learner_runs[1].how = RunEnded.PROCESS_DIED
    with pytest.raises(GroupFailed) as failed:
        parts.step(0.5)
    line = str(failed.value)
    assert "\n" not in line and "cannot be rebuilt on the nodes left" in line
    assert f"poaql train --resume {tmp_path}` continues from the start" in line
    # The driver's final checkpoint asks for the learner state: the same line, no rank to ask.
    with pytest.raises(GroupFailed) as again:
        parts.learner_state()
    assert str(again.value) == line
