"""`poaql experiment paper --stage carry-over`: seed an experiment folder from the committed
report, so that RESULTS.md can be regenerated where the runs behind it are gone.

From the report's files (Plan.results and Plan.artifacts, by default RESULTS.md and
docs/results/) the stage writes into the experiment folder (Plan.root):

- eval/<policy>/<case>.parquet: the episodes of docs/results/episodes.parquet, one file per
  (policy, case), each marked in its parquet metadata (`CARRIED_KEY`) with its source; a file
  that exists is left alone;
- carried-over/training.parquet: the training table's rows, from docs/results/training.parquet,
  or where that file does not exist yet, parsed from RESULTS.md's training table;
- carried-over/unfinished.parquet: the why-undone rows, likewise from
  docs/results/unfinished.parquet or RESULTS.md;
- commands.txt: RESULTS.md's command list (the commands behind the carried rows) before the
  commands already logged, once.

The newer wins: a method that has a run of its own in the folder (a checkpoint under
train/<method>/) is "fresh", and none of its carried rows count, neither in the report nor as a
done evaluation job (`written`), so the eval stage evaluates its run and replaces its carried
files. Rows of the reference planners and of extra checkpoints stay carried until an eval job
writes the same file.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

from poaql_dist.errors import UserError
from poaql_dist.evaluation.provenance import file_revision
from poaql_dist.evaluation.tables import TRAINING_SCHEMA, WHY_UNDONE_SCHEMA
from poaql_dist.evaluation.unfinished import KINDS
from poaql_dist.methods import METHODS
from poaql_dist.storage import write_parquet

if TYPE_CHECKING:
    from poaql_dist.evaluation.plan import Plan

CARRIED_KEY = b"poaql.carried_over"
"""Parquet metadata key of a carried-over eval file: its source ("FILE at revision REV")."""
FOLDER = "carried-over"
TRAINING_HEADING = "## Training (the paper's Table II fps column, on this machine)"
UNDONE_HEADING = "### Why tasks stay undone"
HISTORY_MARK = ": the commands behind the carried-over rows"
_LABEL_TO_NAME = {m.paper_label: m.name for m in METHODS}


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


# ------------------------------------------------------------------- parsing RESULTS.md
def _name(label: str) -> str:
    return _LABEL_TO_NAME.get(label, label)


def _table(lines: list[str], heading: str, what: str) -> tuple[list[str], list[list[str]]]:
    """(header cells, row cells) of the first markdown table after `heading`."""
    try:
        k = lines.index(heading)
    except ValueError:
        raise UserError(f"{what}: no {heading!r} section") from None
    while k < len(lines) and not lines[k].startswith("|"):
        k += 1
    table = []
    while k < len(lines) and lines[k].startswith("|"):
        table.append([c.strip() for c in lines[k].strip().strip("|").split("|")])
        k += 1
    if len(table) < 2:
        raise UserError(f"{what}: no table under {heading!r}")
    return table[0], table[2:]


def parse_training(text: str, what: str = "RESULTS.md") -> list[dict[str, Any]]:
    """The rows of a report's training table (TRAINING_SCHEMA, without carried_over), as
    printed: re-printed with the same formats they give the same table."""
    head, rows = _table(text.splitlines(), TRAINING_HEADING, what)
    want = ["method", "wall min", "env steps", "updates", "env steps/s", "updates/s"]
    if head[:6] != want or len(head) != 7:
        raise UserError(f"{what}: the training table's columns are not {want} + last eval")
    out = []
    for cells in rows:
        label, minutes, steps, updates, steps_s, updates_s, last = cells
        evals: list[float | None] = [None, None, None]
        if last != "-":
            evals = [float(v) for v in last.split(" / ")]
        out.append(
            {
                "method": _name(label),
                "minutes": float(minutes),
                "env_steps": int(steps.replace(",", "")),
                "updates": int(updates.replace(",", "")),
                "env_steps_per_s": float(steps_s),
                "updates_per_s": float(updates_s),
                "eval_soc": evals[0],
                "eval_complete_rate": evals[1],
                "eval_success_rate": evals[2],
            }
        )
    return out


def parse_unfinished(text: str, what: str = "RESULTS.md") -> list[dict[str, Any]]:
    """The rows of a report's why-undone table (WHY_UNDONE_SCHEMA, without carried_over);
    [] when the report has none."""
    lines = text.splitlines()
    if UNDONE_HEADING not in lines:
        return []
    head, rows = _table(lines, UNDONE_HEADING, what)
    want = ["method", "case", "episodes", "unfinished tasks", *KINDS, "circling", "alone"]
    if head != want:
        raise UserError(f"{what}: the why-undone table's columns are not {want}")
    found = re.search(r"in its last ([0-9/]+) steps", text)
    window = found.group(1) if found else ""

    def share(cell: str) -> float:
        return int(cell.removesuffix("%")) / 100

    out = []
    for cells in rows:
        unfinished, _, tasks = cells[3].partition(" of ")
        shares = [share(c) for c in cells[4:]]
        out.append(
            {
                "policy": _name(cells[0]),
                "case": cells[1],
                "episodes": int(cells[2]),
                "unfinished": int(unfinished),
                "tasks": int(tasks),
                **dict(zip(KINDS, shares[: len(KINDS)], strict=True)),
                "circling": shares[-2],
                "alone": shares[-1],
                "window": window,
            }
        )
    return out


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


def _carry_rows(
    plan: Plan, name: str, schema: pa.Schema, parse: Any, report: str | None
) -> tuple[int, str | None]:
    """Write carried-over/<name> from plan.artifacts/<name>, else from the report's table;
    returns (rows, source) or (0, None) when neither has one."""
    committed = plan.artifacts / name
    if committed.is_file():
        source = _source(committed)
        rows = _rows(committed, schema)
    elif report is not None:
        source = _source(plan.results)
        rows = parse(report, str(plan.results))
    else:
        return 0, None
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
    for name, what, schema, parse in (
        ("training.parquet", "training rows", TRAINING_SCHEMA, parse_training),
        ("unfinished.parquet", "why-undone rows", WHY_UNDONE_SCHEMA, parse_unfinished),
    ):
        count, origin = _carry_rows(plan, name, schema, parse, report)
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
