"""RESULTS.md of `poaql experiment paper`: the paper's tables beside ours, and Fig. 4 plots.

The IO side of the report: `write_results` reads what the earlier stages wrote (the eval
files eval/<policy>/<case>.parquet, the unfinished agents unfinished/<policy>/<case>.parquet,
the training runs' metrics, and the rows carried over by `--stage carry-over`, carry.py),
builds the markdown with tables.py and beyond.py (pure) and goals.py (the goal checks), adds
the sections of the crowd and lifelong experiments that the plan's story names (crowds.py,
lifelong.py), takes the revision and hardware from provenance.py, and writes RESULTS.md, its
figures, and beside them the inputs of every table (Plan.artifacts: episodes.parquet,
training.parquet, unfinished.parquet).
The report can be regenerated at any time, from partial results too: a missing job shows as
"-" and the report says which jobs are missing.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from poaql_dist import metric_names as mn
from poaql_dist.evaluation.cases import table3_cases
from poaql_dist.evaluation.runner import read_episodes, summarize
from poaql_dist.report import carry, crowds, fleet, lifelong, pogema, provenance, tables
from poaql_dist.report.beyond import beyond_cases
from poaql_dist.report.experiment import REFERENCES, Plan, eval_jobs, trained_minutes
from poaql_dist.report.markdown import Block, report_text
from poaql_dist.report.story import Section
from poaql_dist.storage import write_parquet

Summary = dict[tuple[str, str], dict[str, Any]]


def load_episodes(plan: Plan) -> pa.Table | None:
    """Every episode of every eval file that counts (carry.eval_files; None when none)."""
    files = carry.eval_files(plan)
    return read_episodes(files) if files else None


def load_summary(plan: Plan, episodes: pa.Table | None = None) -> Summary:
    """(policy, case name) -> summary row, over every eval file written so far."""
    table = load_episodes(plan) if episodes is None else episodes
    return {} if table is None else {(r["policy"], r["case"]): r for r in summarize(table)}


def run_training_rows(plan: Plan) -> dict[str, dict[str, Any]]:
    """Name -> training row (tables.TRAINING_SCHEMA) of each method, and each --extra
    checkpoint, whose run folder holds its metrics: budget spent, steps, updates, rates,
    last periodic eval."""
    from poaql_dist.storage import run_dir_of

    runs = [(m, plan.run_dir(m)) for m in plan.methods]
    runs += [(name, run_dir_of(ckpt)) for name, ckpt in plan.extra]
    rows = {}
    for method, run_dir in runs:
        path = run_dir / "metrics.parquet"
        if not path.is_file():
            continue
        metrics = pq.read_table(path).to_pylist()
        last = metrics[-1]
        wall = trained_minutes(run_dir) * 60
        evals = [m for m in metrics if m.get(mn.EVAL_COMPLETE_RATE) is not None]
        ev = evals[-1] if evals else {}
        rows[method] = {  # tables.TRAINING_SCHEMA: its rates are the run's means
            "method": method,
            "minutes": wall / 60,
            mn.ENV_STEPS: last[mn.ENV_STEPS],
            mn.UPDATES: last[mn.UPDATES],
            "env_steps_per_s": last[mn.ENV_STEPS] / wall if wall else math.nan,
            "updates_per_s": last[mn.UPDATES] / wall if wall else math.nan,
            mn.EVAL_SOC: ev.get(mn.EVAL_SOC),
            mn.EVAL_COMPLETE_RATE: ev.get(mn.EVAL_COMPLETE_RATE),
            mn.EVAL_SUCCESS_RATE: ev.get(mn.EVAL_SUCCESS_RATE),
            "carried_over": None,
        }
    return rows


def training_rows(plan: Plan) -> list[dict[str, Any]]:
    """The training table's rows in the plan's order (methods, then extras). A method's
    carried-over row (carry.carried_training) stands until its run is fresh (carry.fresh_run,
    the rule of its carried evaluations too), then the run's own row; without a carried row, a
    run's own row as soon as it has metrics. An extra's row is its checkpoint's own, else a
    carried one."""
    own = run_training_rows(plan)
    carried: dict[str, dict[str, Any]] = {}
    for r in carry.carried_training(plan):
        carried.setdefault(r["method"], r)
    rows = []
    for n in plan.methods:
        if (row := carried.get(n) or own.get(n)) is not None:
            rows.append(row)
    for n, _ in plan.extra:
        if (row := own.get(n) or carried.get(n)) is not None:
            rows.append(row)
    return rows


def left_out_training(plan: Plan, shown: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The carried-over training rows the report does not show (of policies not in this plan):
    kept in training.parquet, so that a later carry-over restores them."""
    names = {r["method"] for r in shown}
    rows = [r for r in carry.carried_training(plan) if r["method"] not in names]
    _warn_left_out("training rows", {r["method"] for r in rows})
    return rows


def _warn_left_out(what: str, names: set[str]) -> None:
    if names:
        print(
            f"report: carried-over {what} of {', '.join(sorted(names))} are not in this plan "
            "(not among --methods or --extra): left out of the report, kept in its artifacts",
            file=sys.stderr,
        )


def unfinished_rows(
    plan: Plan, summary: Summary, policies: Sequence[str]
) -> dict[tuple[str, str], dict[str, Any]]:
    """(policy, case) -> why-undone row on the Table III cases, and for the beyond policies
    (plan.beyond) on every case of their section (beyond.beyond_cases): from the eval jobs'
    unfinished files (jobs written before those existed have none and are left out), else
    carried over."""
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    for r in carry.carried_unfinished(plan):
        rows.setdefault((r["policy"], r["case"]), r)
    wanted = [(p, c.name) for c in table3_cases() for p in policies]
    beyond = [p for p in plan.beyond if p in policies]
    cases = beyond_cases(plan.story.beyond, summary, policies, beyond)
    wanted += [(p, c) for c in cases for p in beyond]
    for policy, case in dict.fromkeys(wanted):
        path = plan.root / "unfinished" / policy / f"{case}.parquet"
        if not path.is_file() or (policy, case) not in summary:
            continue
        left = pq.read_table(path).to_pylist()
        s = summary[(policy, case)]
        row = tables.unfinished_row(policy, case, left, s["episodes"], s["agents"])
        rows[(policy, case)] = {**row, "carried_over": None}
    return rows


def undone_table_rows(
    plan: Plan,
    summary: Summary,
    undone: dict[tuple[str, str], dict[str, Any]],
    policies: Sequence[str],
) -> list[dict[str, Any]]:
    """The why-undone rows the report shows, first in unfinished.parquet: the Table III
    cases' (every policy), then the beyond policies' on the other cases of their section."""
    keys = [(p, c.name) for c in table3_cases() for p in policies]
    beyond = [p for p in plan.beyond if p in policies]
    cases = beyond_cases(plan.story.beyond, summary, policies, beyond)
    keys += [(p, c) for c in cases for p in beyond]
    return [undone[k] for k in dict.fromkeys(keys) if k in undone]


def left_out_undone(
    undone: dict[tuple[str, str], dict[str, Any]], shown: Sequence[dict[str, Any]]
) -> list[dict[str, Any]]:
    """The carried-over why-undone rows the report does not show (of policies not in this
    plan, or cases it does not show them on): kept in unfinished.parquet, so that a later
    carry-over restores them."""
    keys = {(r["policy"], r["case"]) for r in shown}
    rows = [r for k, r in undone.items() if k not in keys and r["carried_over"] is not None]
    _warn_left_out("why-undone rows", {r["policy"] for r in rows})
    return rows


def report_policies(plan: Plan, present: set[str]) -> list[str]:
    """The report's rows: the plan's methods that have a run folder or rows (`present`),
    the extra checkpoints, the reference planners."""
    trained = [m for m in plan.methods if plan.run_dir(m).is_dir() or m in present]
    return [*trained, *(n for n, _ in plan.extra), *REFERENCES]


def _carried_evals(plan: Plan, policies: Sequence[str]) -> dict[str, dict[str, int]]:
    """Source -> policy -> carried-over eval files that count, in the report's order."""
    out: dict[str, dict[str, int]] = {}
    files = carry.eval_files(plan)
    for policy in policies:
        for f in files:
            note = carry.carried_note(f) if f.parent.name == policy else None
            if note is not None:
                by_policy = out.setdefault(note, {})
                by_policy[policy] = by_policy.get(policy, 0) + 1
    return out


def _by_source(rows: Sequence[dict[str, Any]], key: str) -> dict[str, dict[str, int]]:
    """Source -> name -> carried-over rows."""
    out: dict[str, dict[str, int]] = {}
    for r in rows:
        if r["carried_over"] is not None:
            by_name = out.setdefault(r["carried_over"], {})
            by_name[r[key]] = by_name.get(r[key], 0) + 1
    return out


def paper_extras(plan: Plan) -> list[str]:
    """The extra checkpoints of the paper's tables: all but the beyond ones."""
    return tables.paper_policies([n for n, _ in plan.extra], plan.beyond)


def section_block(plan: Plan, section: Section) -> Block:
    """RESULTS.md's section of another experiment (the story's `sections`), rebuilt from its
    rows under plan.artifacts; [] when there are none."""
    writer = {
        "crowds": crowds.results_block,
        "lifelong": lifelong.results_block,
        "pogema": pogema.results_block,
        "fleet": fleet.results_block,
    }
    rows = plan.artifacts / section.rows
    return writer[section.experiment](rows, section.report, plan.results)


def outputs(plan: Plan) -> list[Path]:
    """What the report writes (and the folder it reads): a git tree changed only there is
    clean for the report (provenance.dirty_paths)."""
    return [plan.results, plan.artifacts, plan.root]


def write_results(plan: Plan, commands: Sequence[str], notes: str = "") -> Path:
    """Write plan.results, its figures and the inputs of its tables (plan.artifacts:
    episodes.parquet, training.parquet, unfinished.parquet) from what exists."""
    from poaql_dist.evaluation.plots import plot_criterion_grid

    episodes = load_episodes(plan)
    summary = load_summary(plan, episodes)
    training = training_rows(plan)
    present = {p for p, _ in summary} | {t["method"] for t in training}
    policies = report_policies(plan, present)
    undone = unfinished_rows(plan, summary, policies)
    undone_table = undone_table_rows(plan, summary, undone, policies)
    extras = [n for n, _ in plan.extra]
    figures = plan.artifacts
    out = plan.results
    rel = os.path.relpath(figures, out.parent)
    table_blocks = tables.table_blocks(
        summary,
        training,
        undone,
        policies,
        plan.generalize,
        extras,
        rel,
        beyond=plan.beyond,
        links=os.path.relpath(".", out.parent),
        story=plan.story,
    )
    blocks = [
        tables.header_block(
            plan,
            f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC",
            provenance.revision(exclude=outputs(plan)),
            provenance.hardware(),
        ),
        tables.carried_block(
            _carried_evals(plan, policies),
            {s: list(names) for s, names in _by_source(training, "method").items()},
            _by_source(undone_table, "policy"),
        ),
        tables.commands_block(commands),
        *(b for _, b in table_blocks),
        # Beyond the paper too: the story's sections of other experiments (crowds, lifelong,
        # pogema).
        *(section_block(plan, s) for s in plan.story.sections),
        tables.incomplete_block([f"{j.policy}/{j.case.name}" for j in eval_jobs(plan)]),
        tables.notes_block(notes),  # after the numbers: readers look at the tables first
    ]
    figures.mkdir(parents=True, exist_ok=True)
    if episodes is not None:
        write_parquet(episodes, figures / "episodes.parquet", compression="zstd")
    # Every carried row, shown or not: a later carry-over restores them all.
    write_parquet(
        pa.Table.from_pylist(
            [*training, *left_out_training(plan, training)], schema=tables.TRAINING_SCHEMA
        ),
        figures / "training.parquet",
    )
    write_parquet(
        pa.Table.from_pylist(
            [*undone_table, *left_out_undone(undone, undone_table)],
            schema=tables.WHY_UNDONE_SCHEMA,
        ),
        figures / "unfinished.parquet",
    )
    paper = tables.paper_policies(policies, plan.beyond)  # Fig. 4: the paper's policies
    grid = tables.grid_policies(paper, plan.generalize, paper_extras(plan), summary)
    grid_rows = [r for (p, c), r in summary.items() if p in grid]
    if grid_rows:
        for key in ("soc", "complete_rate", "success_rate"):
            plot_criterion_grid(grid_rows, key, figures / f"fig4-{key}.png")
    out.write_text(report_text([b for b in blocks if b]))
    return out
