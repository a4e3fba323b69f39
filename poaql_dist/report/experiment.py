"""`poaql experiment paper`: train every compared method, evaluate, and write RESULTS.md.

The experiment is a set of idempotent stages over one folder (`runs/paper` by default), so
that it can be stopped at any point and run again to continue where it stopped:

- train: one `poaql train` subprocess per method (configs/paper/<method>.yaml) with a
  wall-clock budget of `budget x 120` minutes (the issue's 2-hour goal is budget 1). A run
  whose metrics show the budget spent is skipped, a partial one is resumed with --resume (the
  budget counts the wall time of all its pieces), a missing one is started.
- eval: one job per (policy, case), each written atomically to eval/<policy>/<case>.parquet;
  jobs whose file exists are skipped. Jobs run in `parallel` spawned processes.
- report: RESULTS.md and its figures from whatever eval files exist (results.py).
- carry-over (only when asked for): seed the folder from the committed report's files
  (carry.py), so that the report can be regenerated where the runs behind it are gone.

Subprocesses rather than in-process training keep one method's crash from taking the others
down and give each its own log (logs/train-<method>.log).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from poaql_dist.evaluation.cases import (
    REAL_MAP_AGENTS,
    REAL_MAPS,
    EvalCase,
    map_case,
    paper_cases,
    table3_cases,
    train_case,
)
from poaql_dist.evaluation.jobs import run_in_processes
from poaql_dist.methods import METHODS as ALL_METHODS
from poaql_dist.metric_names import WALL_S
from poaql_dist.report.plan import FULL_MINUTES, METHODS, REFERENCES, Plan

__all__ = [
    "FULL_MINUTES",
    "METHODS",
    "PAPER_NAME",
    "REAL_MAPS",
    "REAL_MAP_AGENTS",
    "REFERENCES",
    "EvalJob",
    "Plan",
]
# Names in the paper's tables.
PAPER_NAME = {m.name: m.paper_label for m in ALL_METHODS}
# A run counts as trained once its metrics reach this share of the budget: the trainer checks
# the clock between chunks, so it stops a little after the budget, never much before.
_DONE_SHARE = 0.99


# --------------------------------------------------------------------------------- training
def trained_minutes(run_dir: Path) -> float:
    """Wall-clock minutes a run has trained, from the last row of its metrics (0 if none)."""
    path = run_dir / "metrics.parquet"
    if not path.is_file():
        return 0.0
    import pyarrow.parquet as pq

    walls = pq.read_table(path, columns=[WALL_S]).column(WALL_S).to_pylist()
    walls = [w for w in walls if w is not None]
    return max(walls) / 60.0 if walls else 0.0


def training_state(plan: Plan, method: str) -> str:
    """'done', 'partial' (a checkpoint to resume from) or 'missing'."""
    run_dir = plan.run_dir(method)
    if not any((run_dir / "checkpoints").glob("ckpt-*.pt")):
        return "missing"
    return "done" if trained_minutes(run_dir) >= _DONE_SHARE * plan.minutes else "partial"


def train_command(plan: Plan, method: str) -> list[str]:
    """The `poaql train` command line of a method; `--resume` when the run is partial."""
    budget = [f"train.max_minutes={plan.minutes:g}", "train.total_env_steps=1000000000"]
    cmd = [sys.executable, "-m", "poaql_dist.cli", "train"]
    if training_state(plan, method) == "partial":
        cmd += ["--resume", str(plan.run_dir(method))]
    else:
        cmd += ["--config", str(plan.configs / f"{method}.yaml")]
        cmd += ["--runs", str(plan.root / "train"), "--set", f"name={method}"]
    for override in budget:
        cmd += ["--set", override]
    return cmd + (["--workers", str(plan.workers)] if plan.workers else ["--serial"])


def train_all(plan: Plan) -> dict[str, int]:
    """Train (or resume) every method not yet done, `plan.parallel` at a time."""
    todo = [m for m in plan.methods if training_state(plan, m) != "done"]
    for m in plan.methods:
        if m not in todo:
            print(f"train {m}: done ({trained_minutes(plan.run_dir(m)):.1f} min)", file=sys.stderr)
    logs = plan.root / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    running: dict[str, tuple[subprocess.Popen[bytes], float]] = {}
    codes: dict[str, int] = {}
    env = {**os.environ, **plan.env}
    while todo or running:
        while todo and len(running) < plan.parallel:
            method = todo.pop(0)
            cmd = train_command(plan, method)
            print(f"train {method}: {' '.join(cmd[1:])}", file=sys.stderr)
            with open(logs / f"train-{method}.log", "ab") as log:
                proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
            running[method] = (proc, time.perf_counter())
        time.sleep(2.0)
        for method, (proc, t0) in list(running.items()):
            if proc.poll() is None:
                continue
            del running[method]
            codes[method] = proc.returncode
            took = (time.perf_counter() - t0) / 60
            state = "ok" if proc.returncode == 0 else f"FAILED (exit {proc.returncode})"
            print(f"train {method}: {state} after {took:.1f} min; log {logs}", file=sys.stderr)
    return codes


# ------------------------------------------------------------------------------- evaluation
@dataclass(frozen=True)
class EvalJob:
    """One policy on one case; `checkpoint` is None for the reference planners."""

    policy: str
    case: EvalCase
    episodes: int
    checkpoint: str | None
    out: Path

    @property
    def unfinished_out(self) -> Path:
        """Where the job's unfinished agents go (evaluation/unfinished.py): a sibling folder
        of eval/, so that eval/*/*.parquet stays episode rows only."""
        return self.out.parent.parent.parent / "unfinished" / self.out.parent.name / self.out.name

    @property
    def cost(self) -> float:
        # Agent-steps of the horizon, a rough cost for scheduling the longest jobs first.
        return self.episodes * self.case.agents * 10 * self.case.width

    @property
    def tier(self) -> int:
        """Order of the report's sections: training case, Table III, the 27 cases, real maps.
        Jobs run tier by tier, so a stopped or time-boxed eval stage has the headline tables."""
        if self.case == train_case():
            return 0
        if self.case in table3_cases():
            return 1
        return 3 if self.case.map_file else 2


def _map_cases(plan: Plan, names: Sequence[str]) -> list[EvalCase]:
    """The cases of these maps in plan.maps_dir at REAL_MAP_AGENTS; a missing map is skipped
    with a message, all of them without a maps folder."""
    cases: list[EvalCase] = []
    if plan.maps_dir is None:
        return cases
    for name in names:
        path = plan.maps_dir / name
        if path.is_file():
            cases += [map_case(path, n) for n in REAL_MAP_AGENTS]
        else:
            print(f"eval: {path} not found; its cases are skipped", file=sys.stderr)
    return cases


def _checkpoints(plan: Plan) -> dict[str, str]:
    # Only finished runs: a run still training (or stopped early) would be evaluated on a
    # checkpoint that the next `train` stage replaces, and its results would not be redone.
    done = {m: str(plan.run_dir(m)) for m in plan.methods if training_state(plan, m) == "done"}
    return {**done, **dict(plan.extra)}


def eval_jobs(plan: Plan) -> list[EvalJob]:
    """Every (policy, case) of the plan by tier, costliest first within a tier, skipping those
    already written: the training case and Table III for every policy, the 27 cases and the
    real maps for the --generalize and --beyond policies, and the story's own maps
    (`plan.story.beyond.maps`: den312d) for the --beyond policies and, when there are any, the
    policies they are compared with (`plan.story.beyond.compare`) in --generalize."""
    checkpoints = _checkpoints(plan)
    policies = [*checkpoints, *REFERENCES]
    grid = paper_cases()
    table3 = table3_cases()
    maps = _map_cases(plan, REAL_MAPS)
    # The story's own maps only where there is a policy beyond the paper to evaluate on them.
    story = plan.story.beyond
    beyond_maps = _map_cases(plan, story.maps) if plan.beyond else []
    jobs: list[EvalJob] = []
    for policy in policies:
        cases = [train_case(), *table3]
        if policy in plan.generalize or policy in plan.beyond:
            cases += grid + maps
        if policy in plan.beyond or (policy in story.compare and policy in plan.generalize):
            cases += beyond_maps  # the beyond policies and what they are compared with
        for case in dict.fromkeys(cases):  # one job per case, first-seen order
            if case.map_file:
                episodes = plan.episodes_maps
            elif case.height == 100 and case not in table3:
                episodes = plan.episodes_100  # Table III's 100 x 100 case is a goal: full count
            elif case.height == 100:
                episodes = plan.episodes_table3_100 or plan.episodes
            else:
                episodes = plan.episodes
            out = plan.root / "eval" / policy / f"{case.name}.parquet"
            jobs.append(EvalJob(policy, case, episodes, checkpoints.get(policy), out))
    from poaql_dist.report.carry import written

    # A carried-over file counts as written unless its policy has a run here (carry.py).
    todo = [j for j in jobs if not written(plan, j.out, j.policy)]
    todo = [j for j in todo if not plan.only or j.policy in plan.only]
    return sorted(todo, key=lambda j: (j.tier, -j.cost))


def _take(lock: Path) -> bool:
    """Claim a job for this process with an exclusive lock file ("host pid"); a lock left by a
    dead process on this host is taken over, so a killed eval stage loses nothing."""
    me = f"{socket.gethostname()} {os.getpid()}"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            host, _, pid = lock.read_text().partition(" ")
            if host != socket.gethostname() or not pid.isdigit() or _alive(int(pid)):
                return False
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(me)
        return True
    return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def run_eval_job(job: EvalJob) -> tuple[str, float]:
    """Evaluate one job and write its parquet atomically; returns (summary line, seconds).

    Several processes (or machines sharing the folder) may run the same eval stage: a job that
    is written, or claimed by a live process, is skipped."""
    start = time.perf_counter()
    job.out.parent.mkdir(parents=True, exist_ok=True)
    lock = job.out.with_suffix(".lock")
    from poaql_dist.report.carry import carried_note

    # A carried-over file is there to be replaced: eval_jobs lists it only when it is stale.
    if job.out.is_file() and carried_note(job.out) is None:
        return f"{job.policy} {job.case.name}: already written", 0.0
    if not _take(lock):
        return f"{job.policy} {job.case.name}: taken by another process", 0.0
    try:
        return _evaluate_job(job, start)
    finally:
        lock.unlink(missing_ok=True)


def _evaluate_job(job: EvalJob, start: float) -> tuple[str, float]:
    import pyarrow as pa

    from poaql_dist.evaluation.play import policy_from
    from poaql_dist.evaluation.runner import EPISODE_SCHEMA, evaluate_case
    from poaql_dist.evaluation.unfinished import UNFINISHED_SCHEMA
    from poaql_dist.storage import write_parquet

    # A reference policy in the default env, a checkpoint in its own training env.
    chosen = (
        policy_from(job.policy)
        if job.checkpoint is None
        else policy_from(checkpoint=job.checkpoint, name=job.policy)
    )
    left: list[dict] = []
    rows = evaluate_case(
        chosen.policy,
        job.case,
        job.episodes,
        policy_name=chosen.name,
        unfinished=left,
        env=chosen.env,
        overrides=chosen.overrides,
    )
    # The unfinished agents first: the episode file's existence means the job is done.
    for out, table in (
        (job.unfinished_out, pa.Table.from_pylist(left, schema=UNFINISHED_SCHEMA)),
        (job.out, pa.Table.from_pylist(rows, schema=EPISODE_SCHEMA)),
    ):
        out.parent.mkdir(parents=True, exist_ok=True)
        write_parquet(table, out)  # atomic: a crash never leaves a half-written case behind
    complete = sum(r["complete_rate"] for r in rows) / len(rows)
    success = sum(r["success"] for r in rows) / len(rows)
    took = time.perf_counter() - start
    return f"{job.policy} {job.case.name}: complete {complete:.3f} success {success:.2f}", took


def eval_all(plan: Plan, jobs: Sequence[EvalJob] | None = None) -> int:
    """Run the missing evaluation jobs; returns how many failed."""
    todo = list(eval_jobs(plan) if jobs is None else jobs)
    print(f"eval: {len(todo)} (policy, case) jobs to run", file=sys.stderr)
    return run_in_processes(
        run_eval_job, todo, plan.parallel, "eval", lambda j: f"{j.policy} {j.case.name}"
    )
