"""The (play, case) jobs of `poaql experiment crowds` (issue 19) and `poaql experiment lifelong`
(lifelong.py): every policy under bans and under the PIBT shield, on a list of cases.

One job per (play, case), a play being a policy with a conflict mode (and env overrides, if
any): PIBT itself, greedy and each checkpoint under `bans` and `pibt`. Jobs write
`ROOT/eval/<play>/<case>.parquet` (episode rows, policy = the play's name) and the agents left
undone beside them (`.unfinished.parquet`), atomically; jobs whose file exists are skipped, so
the command continues where it stopped. `collect` reads the finished jobs' rows back; the
report that this repository writes from them (docs/crowds.md, its RESULTS.md section, with the
goal checks) is report/crowds.py.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from poaql_dist.env.config import ONE_SHOT, TaskMode
from poaql_dist.evaluation.cases import EvalCase, load_cases
from poaql_dist.evaluation.jobs import run_in_processes

CASES_FILE = Path("configs/cases/crowds.yaml")
MODES = ("bans", "pibt")
REFERENCE = "pibt"
"""The planner every learned row is measured against (success and SoC goals)."""


@dataclass(frozen=True)
class Play:
    """A policy under one conflict mode (and explicit env overrides)."""

    policy: str
    """A reference policy (`pibt`, `greedy`) or the name of a checkpoint."""
    mode: str
    checkpoint: str | None = None
    overrides: tuple[tuple[str, Any], ...] = ()

    @property
    def name(self) -> str:
        """The row name: `poaql-crowd / pibt`, `poaql-ctg / bans, max_neighbors=4`."""
        extra = "".join(f", {k}={v}" for k, v in self.overrides)
        return f"{self.policy} / {self.mode}{extra}"

    @property
    def key(self) -> str:
        """The folder name: `poaql-crowd@pibt`, `poaql-ctg@bans+max_neighbors=4`."""
        return f"{self.policy}@{self.mode}" + "".join(f"+{k}={v}" for k, v in self.overrides)


def plays(checkpoints: Sequence[tuple[str, str]], extra: Sequence[Play] = ()) -> list[Play]:
    """PIBT (its own moves are conflict-free: one mode), greedy under both modes, every
    checkpoint under both modes, then `extra`."""
    out = [Play(REFERENCE, "bans"), *(Play("greedy", m) for m in MODES)]
    out += [Play(name, m, path) for name, path in checkpoints for m in MODES]
    return list(dict.fromkeys([*out, *extra]))  # a play named twice runs (and counts) once


@dataclass(frozen=True)
class CrowdJob:
    play: Play
    case: EvalCase
    episodes: int
    out: Path
    tasks: TaskMode = ONE_SHOT
    """env.tasks of every play (the lifelong experiment's plans say `lifelong`)."""

    @property
    def unfinished_out(self) -> Path:
        return self.out.with_suffix(".unfinished.parquet")


@dataclass(frozen=True)
class CrowdPlan:
    root: Path = Path("runs/crowds")
    """The experiment folder: eval/<play>/<case>.parquet and commands.txt."""
    report: Path = Path("docs/crowds.md")
    artifacts: Path = Path("docs/results/crowds")
    """Where the report (report/crowds.py, report/lifelong.py) writes its tables and rows."""
    episodes: int = 25
    parallel: int = 1
    plays: tuple[Play, ...] = ()
    cases: tuple[EvalCase, ...] = field(default_factory=tuple)
    only: tuple[str, ...] = ()
    """Run only the jobs of these plays (keys or policy names); all when empty."""
    tasks: TaskMode = ONE_SHOT
    """env.tasks put into every play (lifelong.py: `lifelong`)."""

    def jobs(self, only: bool = True) -> list[CrowdJob]:
        """Every (play, case) job; with `only`, those of `self.only` (the eval stage's
        filter: the report always reads every play's files)."""
        out = []
        for play in self.plays:
            chosen = play.key in self.only or play.policy in self.only
            if only and self.only and not chosen:
                continue
            for case in self.cases:
                path = self.root / "eval" / play.key / f"{case.name}.parquet"
                out.append(CrowdJob(play, case, self.episodes, path, self.tasks))
        return out


def load_crowd_cases(path: Path = CASES_FILE) -> tuple[EvalCase, ...]:
    return tuple(load_cases(path))


# ---------------------------------------------------------------------------------- running
def run_job(job: CrowdJob) -> tuple[str, float]:
    """Evaluate one (play, case) and write its two files (unfinished first: the episode file's
    existence means the job is done)."""
    import pyarrow as pa

    from poaql_dist.evaluation.play import policy_from
    from poaql_dist.evaluation.runner import EPISODE_SCHEMA, evaluate_case
    from poaql_dist.evaluation.unfinished import UNFINISHED_SCHEMA
    from poaql_dist.storage import write_parquet

    start = time.perf_counter()
    p = job.play
    chosen = policy_from(
        None if p.checkpoint else p.policy,
        p.checkpoint,
        name=p.name,
        conflict_mode=p.mode,
        env_overrides={
            **dict(p.overrides),
            **({"tasks": job.tasks} if job.tasks != ONE_SHOT else {}),
        },
    )
    left: list[dict[str, Any]] = []
    rows = evaluate_case(
        chosen.policy,
        job.case,
        job.episodes,
        policy_name=p.name,
        unfinished=left,
        env=chosen.env,
        overrides=chosen.overrides,
    )
    job.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"poaql_env": json.dumps(chosen.env_record())}
    write_parquet(
        pa.Table.from_pylist(left, schema=UNFINISHED_SCHEMA).replace_schema_metadata(meta),
        job.unfinished_out,
    )
    table = pa.Table.from_pylist(rows, schema=EPISODE_SCHEMA).replace_schema_metadata(meta)
    write_parquet(table, job.out)
    return f"{p.name} {job.case.name}", time.perf_counter() - start


def run_all(plan: CrowdPlan) -> int:
    """Run the jobs whose file is missing, `plan.parallel` at a time; returns the failures."""
    todo = [j for j in plan.jobs() if not j.out.is_file()]
    # Costliest first (agents x horizon), so the long den312d jobs do not trail at the end.
    todo.sort(key=lambda j: -j.case.agents * j.case.width)
    print(f"crowds: {len(todo)} (play, case) jobs to run", file=sys.stderr)
    return run_in_processes(
        run_job, todo, plan.parallel, "crowds", lambda j: f"{j.play.name} {j.case.name}"
    )


# ---------------------------------------------------------------------------- reading back
def collect(plan: CrowdPlan) -> tuple[Any, Any]:
    """(episode rows, unfinished rows) of every finished job, in plan order, as two tables."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from poaql_dist.evaluation.runner import EPISODE_SCHEMA, in_episode_schema
    from poaql_dist.evaluation.unfinished import UNFINISHED_SCHEMA

    eps, left = [], []
    for job in plan.jobs(only=False):
        if job.out.is_file():
            eps.append(in_episode_schema(pq.read_table(job.out)))
            left.append(pq.read_table(job.unfinished_out).cast(UNFINISHED_SCHEMA))
    empty_e, empty_u = EPISODE_SCHEMA.empty_table(), UNFINISHED_SCHEMA.empty_table()
    return (
        pa.concat_tables(eps) if eps else empty_e,
        pa.concat_tables(left) if left else empty_u,
    )
