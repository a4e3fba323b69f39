"""RESULTS.md's beyond-the-paper section: the `--beyond` checkpoints beside the policies the
story compares them with (`story.Beyond.compare`), on the training case, Table III, the 27
cases and the real maps (the story's own maps included), with their goal checks and their
why-undone rows. Pure: rows in, lines out; what the section is about (its title, the
checkpoints' description and links, whom they meet, their goals) is the story's
(configs/report/paper.yaml), not written here."""

from __future__ import annotations

import posixpath
from collections.abc import Mapping, Sequence
from typing import Any

from poaql_dist.evaluation.cases import map_stem, paper_cases, paper_name, table3_cases, train_case
from poaql_dist.report.goals import beyond_goal_lines
from poaql_dist.report.markdown import (
    GRID_LEGEND,
    Block,
    Summary,
    fmt,
    gap,
    grid_rows,
    undone_table,
)
from poaql_dist.report.story import Beyond

BEYOND_UNDONE_HEADING = "### Why tasks stay undone beyond the paper"


def beyond_rows(story: Beyond, policies: Sequence[str], beyond: Sequence[str]) -> list[str]:
    """The rows of the beyond-the-paper section: the beyond policies among the report's, then
    the policies they are compared with (`story.compare`) among the report's."""
    chosen = [p for p in beyond if p in policies]
    return [*chosen, *(p for p in story.compare if p in policies and p not in chosen)]


def beyond_groups(
    story: Beyond, summary: Summary, rows: Sequence[str]
) -> list[tuple[str, list[str]]]:
    """(title, case names) of the section's row-per-policy tables, in order: the training case,
    Table III's larger cases, the dense cases of the 27 (`story.goals.dense`), and every map
    case of the section's policies by name (the story's own maps included). These are the
    cases of the section's why-undone rows; beyond_block puts the 27 cases' overview before
    the third."""
    train = train_case()
    maps = sorted({c for (p, c), r in summary.items() if p in rows and r["map_file"]})
    dense = story.goals.dense
    own = ", ".join(map_stem(m) for m in story.maps)
    return [
        (f"The paper's training case ({train.name})", [train.name]),
        (
            "Table III's larger cases (density 0.2, one agent per map width)",
            [c.name for c in table3_cases() if c != train],
        ),
        (
            f"The density-{dense:g} cases of the 27",
            [c.name for c in paper_cases() if c.density == dense],
        ),
        (
            f"Real maps (MovingAI, random starts and goals{f'; {own} only here' if own else ''})",
            maps,
        ),
    ]


def beyond_case_table(summary: Summary, cases: Sequence[str], rows: Sequence[str]) -> Block:
    """One row per (case, policy): episodes, SoC, complete, success, SoC over PIBT's."""
    lines = [
        "| case | method | episodes | SoC | complete | success | SoC/PIBT |",
        "|---" * 7 + "|",
    ]
    for c in cases:
        for p in rows:
            r = summary.get((p, c))
            cells = (
                ["-"] * 5
                if r is None
                else [
                    str(r["episodes"]),
                    fmt(r["soc"], ".1f"),
                    fmt(r["complete_rate"], ".3f"),
                    fmt(r["success_rate"], ".2f"),
                    gap(summary, p, c),
                ]
            )
            lines.append(f"| {c} | {paper_name(p)} | " + " | ".join(cells) + " |")
    return lines


def _and(names: Sequence[str]) -> str:
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def _link(links: str, target: str) -> str:
    """A markdown link to a repository path (with an optional #anchor) from the report, whose
    folder is `links` away from the repository's."""
    path, sep, anchor = target.partition("#")
    return f"[{path}]({posixpath.normpath(posixpath.join(links, path))}{sep}{anchor})"


def beyond_block(
    story: Beyond,
    summary: Summary,
    unfinished: Mapping[tuple[str, str], Mapping[str, Any]],
    policies: Sequence[str],
    beyond: Sequence[str],
    links: str = ".",
) -> Block:
    """The section of the policies beyond the paper (`--beyond`) beside `story.compare`: the
    training case, Table III, the 27 cases (an overview, then the dense ones in full) and the
    real maps (the story's own maps included), the goal checks (goals.beyond_goal_lines) and
    the why-undone rows of the beyond policies on those cases; [] when no beyond policy has a
    result. `links` is the repository's folder relative to the report."""
    mine = [p for p in beyond if p in policies]
    if not any(p in mine for p, _ in summary):
        return []
    rows = beyond_rows(story, policies, mine)
    others = [paper_name(p) for p in rows if p not in mine]
    names = _and([paper_name(p) for p in mine])
    about = story.about.format(doc=_link(links, story.doc), recipe=_link(links, story.recipe))
    one = len(mine) == 1
    lines = [
        story.heading,
        "",
        f"This section goes beyond the paper: {names} {'is' if one else 'are'} {about}, so "
        f"{'it is' if one else 'they are'} not the paper's method"
        + (
            f"; beside {'it' if one else 'them'}, on the same instances: {_and(others)}."
            if others
            else "."
        ),
        "",
        "SoC/PIBT (`xPIBT` in the 27 cases' overview) is the policy's SoC over PIBT's on the "
        "same instances.",
    ]
    cases: list[str] = []
    for k, (title, group) in enumerate(beyond_groups(story, summary, rows)):
        if k == 2:  # after Table III: the 27 cases at a glance, then the dense ones in full
            lines += ["", "### The 27 cases (the paper's Fig. 4)", "", GRID_LEGEND, ""]
            lines += ["| case | " + " | ".join(paper_name(p) for p in rows) + " |"]
            lines += ["|---" * (len(rows) + 1) + "|", *grid_rows(summary, rows)]
        if group:
            lines += ["", f"### {title}", "", *beyond_case_table(summary, group, rows)]
            cases += group
    lines += ["", "### Goals beyond the paper, as measured", ""]
    for p in mine:
        lines += beyond_goal_lines(summary, p, story.goals)
    chosen = [unfinished[(p, c)] for c in cases for p in mine if (p, c) in unfinished]
    if chosen:
        lines += ["", *undone_table(chosen, BEYOND_UNDONE_HEADING)]
    return lines


def beyond_cases(
    story: Beyond, summary: Summary, policies: Sequence[str], beyond: Sequence[str]
) -> list[str]:
    """The case names of the beyond-the-paper section's tables, in its order (the cases whose
    why-undone rows the report computes for the beyond policies)."""
    rows = beyond_rows(story, policies, [p for p in beyond if p in policies])
    return [c for _, group in beyond_groups(story, summary, rows) for c in group]
