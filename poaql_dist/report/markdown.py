"""RESULTS.md's shared markdown pieces: the cell format, the file's joining of blocks, and the
tables that both the paper's sections (tables.py) and the beyond-the-paper section (beyond.py)
print. Pure: rows in, lines out."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from poaql_dist.evaluation.cases import paper_cases, paper_name
from poaql_dist.evaluation.unfinished import CIRCLING_CELLS, KINDS

Summary = Mapping[tuple[str, str], Mapping[str, Any]]
"""(policy, case name) -> the summary row of its episodes (evaluation.runner.summarize)."""
Block = list[str]
"""A block of the report: its lines; blocks are one blank line apart."""


def fmt(value: Any, spec: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, spec)


def report_text(blocks: Sequence[Block]) -> str:
    """The markdown file: the blocks one blank line apart, ending in a newline."""
    return "\n".join(line for block in blocks for line in (*block, ""))


def gap(summary: Summary, policy: str, case: str) -> str:
    """The policy's SoC over PIBT's on the same instances."""
    ours, ref = summary.get((policy, case)), summary.get(("pibt", case))
    if ours is None or ref is None or not ref["soc"]:
        return "-"
    return f"{ours['soc'] / ref['soc']:.2f}"


GRID_LEGEND = (
    "SoC / complete / success / SoC-over-LB (successful episodes) per policy; `xPIBT` is the "
    "policy's SoC over PIBT's on the same instances."
)


def grid_rows(summary: Summary, grid: Sequence[str]) -> Block:
    """One row per case of the 27, one cell per policy: SoC / complete / success / SoC-over-LB
    and, but for PIBT's, xPIBT."""
    lines = []
    for case in paper_cases():
        cells = []
        for p in grid:
            r = summary.get((p, case.name))
            if r is None:
                cells.append("-")
                continue
            ratio = "" if p == "pibt" else f" x{gap(summary, p, case.name)}PIBT"
            cells.append(
                f"{r['soc']:.0f} / {r['complete_rate']:.3f} / {r['success_rate']:.2f} / "
                f"{fmt(r['soc_over_lb'], '.2f')}{ratio}"
            )
        lines.append(f"| {case.name} | " + " | ".join(cells) + " |")
    return lines


def undone_table(chosen: Sequence[Mapping[str, Any]], heading: str) -> Block:
    """The why-undone table of these rows under `heading`, with its legend."""
    windows = {int(w) for r in chosen for w in str(r["window"] or "").split("/") if w}
    window = "/".join(str(w) for w in sorted(windows)) or "100"
    lines = [
        heading,
        "",
        "Agents whose task was not done at truncation (`poaql eval --diagnose`, "
        "evaluation/unfinished.py): the share whose way to the goal is a detour (BFS distance "
        "> Manhattan distance, so the Manhattan heuristic H_e points into obstacles) or "
        "straight, with the goal inside or beyond the 9 x 9 view, or still loading; circling "
        f"= at most {CIRCLING_CELLS} distinct cells in its last {window} steps; alone = no "
        "other agent in view.",
        "",
        "| method | case | episodes | unfinished tasks | "
        + " | ".join(KINDS)
        + " | circling | alone |",
        "|---" * (6 + len(KINDS)) + "|",
    ]
    for r in chosen:
        lines.append(
            f"| {paper_name(r['policy'])} | {r['case']} | {r['episodes']} | {r['unfinished']} "
            f"of {r['tasks']} | "
            + " | ".join(f"{r[k]:.0%}" for k in KINDS)
            + f" | {r['circling']:.0%} | {r['alone']:.0%} |"
        )
    return lines
