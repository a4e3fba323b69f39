"""The distributed run's supervision policy as a plain class (issue 20): which rollout worker
to restart, when to rebuild the learner group and when to give up, decided from what the
actors report. `distributed.RayParts` asks it and carries out its answers through the actor
handles of `ray_actors`; `tests/test_supervisor.py` drives it with plain values, and
`RayParts` over fake handles, without Ray.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from poaql_dist.learning.rollout import chunk_worker_id

if TYPE_CHECKING:
    from poaql_dist.runtime.services import ShardStats


class RunEnded(enum.Enum):
    """How an actor's `run()` ended, as the Ray layer reads it (`ray_actors.RunCall.ended`)."""

    FINISHED = "finished"
    """It returned: the coordinator said stop."""
    PROCESS_DIED = "process died"
    """Its process died (Ray's RayActorError): Ray restarts the actor."""
    TASK_FAILED = "task failed"
    """It raised (Ray's RayTaskError), e.g. a collective whose peer died."""


class GroupFailed(RuntimeError):
    """The learner group failed more often than `Supervisor.max_group_rebuilds`, or cannot be
    rebuilt on the nodes left (the run stops with this one line; `--resume` continues)."""


class GroupUnplaced(RuntimeError):
    """The learner ranks could not be placed in time: the cluster lacks their resources
    (`ray_actors.LearnerGroup.build`)."""


@dataclass(frozen=True)
class Rebuild:
    """The answer to failed learner ranks: rebuild the group, counting a restart for `dead`."""

    dead: tuple[int, ...]


@dataclass
class Supervisor:
    """Restart and rebuild decisions with their counts (what the status page shows)."""

    workers: int
    ranks: int
    max_rejected_chunks: int
    max_group_rebuilds: int = 5
    rank_restarts: list[int] = field(default_factory=list)
    rejected: int = 0
    rejected_by_reason: dict[str, int] = field(default_factory=dict)
    rejection_restarts: int = 0
    worker_failures: int = 0
    _rejected_at_restart: dict[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.rank_restarts:
            self.rank_restarts = [0] * self.ranks

    # ------------------------------------------------------------------ rollout workers
    def worker_ended(self, worker: int, how: RunEnded) -> bool:
        """Start worker's `run()` again? Yes after a failure (Ray has restarted or is
        restarting its process), no when it finished."""
        if how is RunEnded.FINISHED:
            return False
        self.worker_failures += 1
        return True

    def rejected_workers(self, shard_stats: Sequence[ShardStats]) -> list[int]:
        """Workers to restart for their rejected chunks, from every replay shard's stats: a
        worker whose last `max_rejected_chunks` chunks were all rejected by every shard it sent
        to (its streak is > 0 on each and they add up to the limit), with that many rejected
        since its last restart (so one bad streak restarts it once). Also totals the
        rejections (`rejected`, `rejected_by_reason`)."""
        limit = self.max_rejected_chunks
        by_reason: dict[str, int] = {}
        for st in shard_stats:
            for reason, n in st.rejected_by_reason.items():
                by_reason[reason] = by_reason.get(reason, 0) + n
        self.rejected_by_reason = by_reason
        self.rejected = sum(st.rejected for st in shard_stats)
        out = []
        for w in range(self.workers):
            wid = chunk_worker_id(w)  # the shards count rejections by chunk worker id
            streaks = [st.rejection_streaks.get(wid, 0) for st in shard_stats]
            total = sum(st.rejected_by_worker.get(wid, 0) for st in shard_stats)
            fresh = total - self._rejected_at_restart.get(w, 0)
            if sum(streaks) >= limit and min(streaks, default=0) > 0 and fresh >= limit:
                self._rejected_at_restart[w] = total
                self.rejection_restarts += 1
                out.append(w)
        return out

    # ------------------------------------------------------------------ learner group
    def ranks_ended(self, ended: Sequence[tuple[int, RunEnded]], builds: int) -> Rebuild | None:
        """The learner ranks whose `run()` ended this poll, and how; `builds` is how often the
        group was built since it last took an update (`RayParts` counts). A failure of any rank rebuilds the whole group (a collective
        cannot go on without it): the ranks whose process died count a restart, or rank 0's
        if none died (one failure, one restart). More than `max_group_rebuilds` rebuilds
        raise `GroupFailed`. None: nothing to do (no failure)."""
        failed = [(rank, how) for rank, how in ended if how is not RunEnded.FINISHED]
        if not failed:
            return None
        if builds > self.max_group_rebuilds:
            raise GroupFailed(
                f"the learner group failed {self.max_group_rebuilds} times in a row (no update "
                "between); stopping the run"
            )
        dead = [rank for rank, how in failed if how is RunEnded.PROCESS_DIED] or [failed[0][0]]
        for rank in dead:
            self.rank_restarts[rank] += 1
        return Rebuild(tuple(dead))
