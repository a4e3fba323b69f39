"""`poaql experiment paper --stage carry-over`: seed an experiment folder from the committed
report, so that RESULTS.md can be regenerated where the runs behind it are gone.

From the report's files (Plan.results and Plan.artifacts, by default RESULTS.md and
docs/results/) the stage writes into the experiment folder (Plan.root):

- eval/<policy>/<case>.parquet: the episodes of docs/results/episodes.parquet, one file per
  (policy, case), each marked in its parquet metadata (`CARRIED_KEY`) with its source; a file
  that exists is left alone;
- carried-over/training.parquet: the training table's rows, from docs/results/training.parquet;
- carried-over/unfinished.parquet: the why-undone rows, from docs/results/unfinished.parquet;
- commands.txt: RESULTS.md's command list (the commands behind the carried rows) before the
  commands already logged, once.

Every report writes both parquet files beside its figures, so a missing one is an error (one
line naming it), never a reason to read the rows back from RESULTS.md's tables.

The newer wins: a method that has a run of its own in the folder (a checkpoint under
train/<method>/) is "fresh", and none of its carried rows count, neither in the report nor as a
done evaluation job (`written`), so the eval stage evaluates its run and replaces its carried
files. Rows of the reference planners and of extra checkpoints stay carried until an eval job
writes the same file.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

from poaql_dist.errors import UserError
from poaql_dist.report.provenance import file_revision
from poaql_dist.report.tables import TRAINING_SCHEMA, WHY_UNDONE_SCHEMA
from poaql_dist.storage import write_parquet

if TYPE_CHECKING:
    from poaql_dist.report.plan import Plan

CARRIED_KEY = b"poaql.carried_over"
"""Parquet metadata key of a carried-over eval file: its source ("FILE at revision REV")."""
FOLDER = "carried-over"
HISTORY_MARK = ": the commands behind the carried-over rows"


# ----------------------------------------------------------------------------- reading
def carried_note(path: str | Path) -> str | None:
    """The source of a carried-over eval file, None for a file an eval job wrote."""
    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, pa.ArrowException):
        return None  # not a parquet file (yet): not one of ours
    note = meta.get(CARRIED_KEY)
    return note.decode() if note is not None else None


def fresh_run(plan: Plan, policy: str) -> bool:
    """Whether the folder holds a run of its own of `policy` (a checkpoint of it)."""
    return any((plan.run_dir(policy) / "checkpoints").glob("ckpt-*.pt"))


def written(plan: Plan, path: Path, policy: str) -> bool:
    """Whether an eval job's file counts as done: it exists, and it is not a carried-over
    file of a policy with a fresh run (which its own evaluation replaces)."""
    if not path.is_file():
        return False
    return carried_note(path) is None or not fresh_run(plan, policy)


def eval_files(plan: Plan) -> list[Path]:
    """The eval files the report reads, sorted: every eval/<policy>/<case>.parquet that counts
    as written."""
    files = sorted((plan.root / "eval").glob("*/*.parquet"))
    return [f for f in files if written(plan, f, f.parent.name)]


def _rows(path: Path, schema: pa.Schema) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return pq.read_table(path).select(schema.names).cast(schema).to_pylist()


def carried_training(plan: Plan) -> list[dict[str, Any]]:
    """The carried-over training rows of policies without a fresh run."""
    rows = _rows(plan.root / FOLDER / "training.parquet", TRAINING_SCHEMA)
    return [r for r in rows if not fresh_run(plan, r["method"])]


def carried_unfinished(plan: Plan) -> list[dict[str, Any]]:
    """The carried-over why-undone rows of policies without a fresh run."""
    rows = _rows(plan.root / FOLDER / "unfinished.parquet", WHY_UNDONE_SCHEMA)
    return [r for r in rows if not fresh_run(plan, r["policy"])]


# ------------------------------------------------------------- RESULTS.md's command list
def parse_commands(text: str) -> list[str]:
    """A report's command list without its last entry when that is the report itself."""
    lines = text.splitlines()
    try:
        k = lines.index("## Commands")
        start = lines.index("```", k) + 1
        end = lines.index("```", start)
    except ValueError:
        return []
    commands = lines[start:end]
    if len(commands) >= 2 and commands[-2].endswith("(this report)"):
        return commands[:-2]
    return commands


def report_command(text: str) -> str | None:
    """The command that wrote a report: the entry of its list marked "(this report)"."""
    lines = text.splitlines()
    for k, line in enumerate(lines[:-1]):
        if line.startswith("# ") and line.endswith("(this report)"):
            return lines[k + 1]
    return None


# ------------------------------------------------------------------------------ the stage
def _source(path: Path) -> str:
    return f"{path} at revision {file_revision(path)}"


# The files of the rows that RESULTS.md's training and why-undone tables show: (name under
# Plan.artifacts, what they hold, their schema).
_ROW_FILES = (
    ("training.parquet", "training rows", TRAINING_SCHEMA),
    ("unfinished.parquet", "why-undone rows", WHY_UNDONE_SCHEMA),
)


def _require_row_files(plan: Plan) -> None:
    """A UserError naming the first of the row files that is missing."""
    for name, what, _ in _ROW_FILES:
        committed = plan.artifacts / name
        if not committed.is_file():
            raise UserError(
                f"carry-over: {committed} is missing (the report's {what}, which every report "
                f"stage writes beside {plan.results}'s figures)"
            )


def _carry_rows(plan: Plan, name: str, schema: pa.Schema) -> tuple[int, str | None]:
    """Write carried-over/<name> from plan.artifacts/<name>; returns (rows, source), or
    (0, None) when the file has no rows."""
    committed = plan.artifacts / name
    source = _source(committed)
    rows = _rows(committed, schema)
    if not rows:
        return 0, None
    rows = [{**r, "carried_over": source} for r in rows]
    out = plan.root / FOLDER / name
    out.parent.mkdir(parents=True, exist_ok=True)
    write_parquet(pa.Table.from_pylist(rows, schema=schema), out)
    return len(rows), source


def carry_over(plan: Plan) -> list[str]:
    """Seed plan.root from the report's files (see the module docstring); returns one phrase
    per kind of carried rows, for the command log."""
    from poaql_dist.evaluation.runner import read_episodes

    _require_row_files(plan)  # before anything is written: a refused carry-over leaves nothing
    report = plan.results.read_text() if plan.results.is_file() else None
    notes = []
    episodes = plan.artifacts / "episodes.parquet"
    if episodes.is_file():
        source = _source(episodes)
        table = read_episodes([episodes])
        groups: dict[tuple[str, str], list[int]] = {}
        policies, cases = table.column("policy").to_pylist(), table.column("case").to_pylist()
        keys = zip(policies, cases, strict=True)
        for k, key in enumerate(keys):
            groups.setdefault(key, []).append(k)
        carried = 0
        for (policy, case), rows in groups.items():
            out = plan.root / "eval" / policy / f"{case}.parquet"
            if out.is_file():
                continue  # an eval job's file, or carried before
            part = table.take(pa.array(rows)).replace_schema_metadata({CARRIED_KEY: source})
            out.parent.mkdir(parents=True, exist_ok=True)
            write_parquet(part, out)
            carried += 1
        notes.append(f"{carried} of {len(groups)} (policy, case) evaluations from {source}")
    for name, what, schema in _ROW_FILES:
        count, origin = _carry_rows(plan, name, schema)
        if origin is not None:
            notes.append(f"{count} {what} from {origin}")
    if report is not None:
        _seed_history(plan, parse_commands(report), _source(plan.results))
    return notes


def _seed_history(plan: Plan, commands: Sequence[str], source: str) -> None:
    """Put the report's command list before the commands logged so far, once."""
    if not commands:
        return
    log = plan.root / "commands.txt"
    before = log.read_text() if log.is_file() else ""
    if HISTORY_MARK in before:
        return
    plan.root.mkdir(parents=True, exist_ok=True)
    head = f"# carried over from {source}{HISTORY_MARK}"
    log.write_text("\n".join([head, *commands]) + "\n" + before)
