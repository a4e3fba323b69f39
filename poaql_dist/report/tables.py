"""RESULTS.md's tables as markdown: pure functions from rows to lines, no IO.

The report (results.py) reads its inputs (episode summaries, training rows, why-undone rows),
and `report_text` joins the blocks built here; a block is a list of lines, and blocks are
separated by one blank line. tests/test_results_md.py rebuilds the committed RESULTS.md's
tables from the committed docs/results/*.parquet with the same functions.
"""

from __future__ import annotations

import math
import posixpath
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import pyarrow as pa

from poaql_dist.evaluation.cases import (
    EvalCase,
    is_beyond_map,
    paper_cases,
    paper_figure,
    paper_name,
    table3_cases,
    train_case,
)
from poaql_dist.evaluation.goals import BEYOND_GOALS, beyond_goal_lines, goal_lines
from poaql_dist.evaluation.plan import BEYOND_COMPARISON
from poaql_dist.evaluation.unfinished import CIRCLING_CELLS, KINDS, summarize_unfinished

if TYPE_CHECKING:
    from poaql_dist.evaluation.plan import Plan

Summary = Mapping[tuple[str, str], Mapping[str, Any]]
Block = list[str]

# The inputs of the training and the why-undone tables, as the report writes them beside
# RESULTS.md (docs/results/training.parquet, unfinished.parquet). In both, `carried_over` names
# the source of a row that was carried over (`poaql experiment paper --stage carry-over`), and
# is null for a row computed from this experiment folder.
TRAINING_SCHEMA = pa.schema(
    [
        ("method", pa.string()),
        ("minutes", pa.float64()),
        ("env_steps", pa.int64()),
        ("updates", pa.int64()),
        ("env_steps_per_s", pa.float64()),
        ("updates_per_s", pa.float64()),
        ("eval_soc", pa.float64()),
        ("eval_complete_rate", pa.float64()),
        ("eval_success_rate", pa.float64()),
        ("carried_over", pa.string()),
    ]
)
"""One row per trained method or extra checkpoint: wall minutes, counters and rates, and its
run's last periodic evaluation (eval_*, null without one)."""
WHY_UNDONE_SCHEMA = pa.schema(
    [
        ("policy", pa.string()),
        ("case", pa.string()),
        ("episodes", pa.int64()),
        ("unfinished", pa.int64()),
        ("tasks", pa.int64()),
        *((k, pa.float64()) for k in KINDS),
        ("circling", pa.float64()),
        ("alone", pa.float64()),
        ("window", pa.string()),
        ("carried_over", pa.string()),
    ]
)
"""One row per (policy, case): episodes, unfinished and all tasks, the share of each kind and
of the circling and alone agents among the unfinished ones, and the trail window(s) as text
("100"; "" when no agent was left)."""


def fmt(value: Any, spec: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, spec)


def report_text(blocks: Sequence[Block]) -> str:
    """The markdown file: the blocks one blank line apart, ending in a newline."""
    return "\n".join(line for block in blocks for line in (*block, ""))


# ------------------------------------------------------------------------------ the header
def header_block(plan: Plan, generated: str, revision: str, hardware: str) -> Block:
    return [
        "# Results: the POAQL paper's experiments, reproduced on this machine",
        "",
        f"Generated {generated} by `poaql experiment paper` from `{plan.root}` at revision "
        f"{revision}.",
        f"Hardware: {hardware}.",
        f"Training budget: {plan.budget:g} x 120 min = **{plan.minutes:g} min of wall-clock per "
        f"method** ({'serial' if not plan.workers else f'{plan.workers} Ray rollout workers'}"
        "; the commands below say how many trainings shared the machine). "
        f"Episodes per case: {plan.episodes} "
        f"(other 100 x 100 cases than Table III's: {plan.episodes_100}; real maps: "
        f"{plan.episodes_maps}); the Table II / III tables and the goal checks give the count "
        "behind each row, files kept from runs with other counts included.",
    ]


def carried_block(
    evals: Mapping[str, Mapping[str, int]],
    training: Mapping[str, Sequence[str]],
    unfinished: Mapping[str, Mapping[str, int]],
) -> Block:
    """Which rows were carried over (`poaql experiment paper --stage carry-over`) rather
    than computed from this experiment folder, per source: the evaluations and the why-undone
    rows (policy -> number of cases) and the training rows (policy names). [] when none."""

    def cases(counts: Mapping[str, int]) -> str:
        return ", ".join(
            f"{paper_name(p)} ({n} case{'' if n == 1 else 's'})" for p, n in counts.items()
        )

    parts = [f"the evaluations of {cases(c)} from {source}" for source, c in evals.items()]
    for source, names in training.items():
        parts.append(f"the training rows of {', '.join(map(paper_name, names))} from {source}")
    for source, c in unfinished.items():
        parts.append(f"the why-undone rows of {cases(c)} from {source}")
    if not parts:
        return []
    return [
        "**Carried over:** these rows were not computed from the experiment folder's runs but "
        "carried over by `poaql experiment paper --stage carry-over` (see the commands), as "
        "measured then, on the hardware of that report: " + "; ".join(parts) + "."
    ]


def commands_block(commands: Sequence[str]) -> Block:
    return ["## Commands", "", "```", *commands, "```"]


# ------------------------------------------------------------------------------ training
def training_block(rows: Sequence[Mapping[str, Any]]) -> Block:
    lines = [
        "## Training (the paper's Table II fps column, on this machine)",
        "",
        "| method | wall min | env steps | updates | env steps/s | updates/s | last periodic eval "
        "(SoC / complete / success) |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in rows:
        last = (
            "-"
            if t.get("eval_complete_rate") is None
            else f"{t['eval_soc']:.1f} / {t['eval_complete_rate']:.3f} / "
            f"{t['eval_success_rate']:.2f}"
        )
        lines.append(
            f"| {paper_name(t['method'])} | {t['minutes']:.1f} | {t['env_steps']:,} | "
            f"{t['updates']:,} | {t['env_steps_per_s']:.0f} | {t['updates_per_s']:.1f} | {last} |"
        )
    return lines


# ------------------------------------------------------------------- Table II and Table III
def criteria_row(r: Mapping[str, Any] | None) -> list[str]:
    if r is None:
        return ["-"] * 6
    return [
        fmt(r["soc"], ".1f"),
        fmt(r["complete_rate"], ".3f"),
        fmt(r["success_rate"], ".2f"),
        fmt(r["soc_over_lb"], ".3f"),
        fmt(r["makespan"], ".1f"),
        fmt(1e3 * r["wall_s_per_step"], ".2f"),
    ]


def case_table(summary: Summary, case: EvalCase, policies: Sequence[str]) -> Block:
    """Ours beside the paper's (SoC, complete, success) where it reports the method."""
    head = (
        "| method | episodes | SoC | complete | success | SoC/LB (succ.) | makespan | ms/step "
        "| paper SoC | paper complete | paper success |"
    )
    lines = [head, "|---" * 11 + "|"]
    for p in policies:
        paper = paper_figure(case, p)
        row = summary.get((p, case.name))
        ours = [str(row["episodes"]) if row else "-", *criteria_row(row)]
        theirs = [f"{v:g}" for v in paper] if paper else ["", "", ""]
        lines.append(f"| {paper_name(p)} | " + " | ".join(ours + theirs) + " |")
    return lines


def table2_block(summary: Summary, policies: Sequence[str]) -> Block:
    train = train_case()
    return [
        f"## Table II: the training case ({train.name}), greedy policies on fixed instances",
        "",
        *case_table(summary, train, policies),
    ]


def table3_blocks(summary: Summary, policies: Sequence[str]) -> list[tuple[str, Block]]:
    """The Table III heading, then one (name, block) per case."""
    blocks = [
        ("table3", ["## Table III: more unobserved agents (density 0.2, one agent per map width)"])
    ]
    for case in table3_cases():
        lines = [f"### {case.name}", "", *case_table(summary, case, policies)]
        blocks.append((f"table3 {case.name}", lines))
    return blocks


# ------------------------------------------------------------------------ why tasks stay undone
def unfinished_row(
    policy: str, case: str, left: Sequence[dict[str, Any]], episodes: int, agents: int
) -> dict[str, Any]:
    """The why-undone row (WHY_UNDONE_SCHEMA) of one evaluation's unfinished agents
    (unfinished.UNFINISHED_SCHEMA rows) over `episodes` episodes of `agents` agents."""
    s = summarize_unfinished(left, episodes, agents)
    n = max(s["unfinished"], 1)
    return {
        "policy": policy,
        "case": case,
        "episodes": episodes,
        "unfinished": s["unfinished"],
        "tasks": s["tasks"],
        **{k: s["kinds"][k] / n for k in KINDS},
        "circling": s[f"circling (<= {CIRCLING_CELLS} cells)"] / n,
        "alone": s["alone in view"] / n,
        "window": "/".join(str(w) for w in sorted({int(r["window"]) for r in left})),
    }


def unfinished_block(
    rows: Mapping[tuple[str, str], Mapping[str, Any]], policies: Sequence[str]
) -> Block:
    """Why tasks stay undone on the Table III cases, from (policy, case) -> why-undone row;
    [] when there is none."""
    chosen = [rows[(p, c.name)] for c in table3_cases() for p in policies if (p, c.name) in rows]
    return undone_table(chosen, UNDONE_HEADING) if chosen else []


UNDONE_HEADING = "### Why tasks stay undone"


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


# -------------------------------------------------------------- the 27 cases and the real maps
def grid_policies(
    policies: Sequence[str], generalize: Sequence[str], extras: Sequence[str], summary: Summary
) -> list[str]:
    """The columns of the generalization tables: --generalize policies and the extra
    checkpoints, in the report's order, that have at least one of the 27 cases."""
    chosen = [p for p in policies if p in generalize or p in extras]
    return [p for p in chosen if any((p, c.name) in summary for c in paper_cases())]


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


def generalization_block(summary: Summary, grid: Sequence[str], figures: str) -> Block:
    """The 27 cases, one column per grid policy; `figures` is the folder of the Fig. 4 PNGs
    relative to the report."""
    lines = [
        "## Generalization: the 27 cases (the paper's Fig. 4)",
        "",
        GRID_LEGEND,
        "",
        f"![sum of costs]({figures}/fig4-soc.png)",
        f"![complete rate]({figures}/fig4-complete_rate.png)",
        f"![success rate]({figures}/fig4-success_rate.png)",
        "",
        "| case | " + " | ".join(paper_name(p) for p in grid) + " |",
        "|---" * (len(grid) + 1) + "|",
    ]
    return lines + grid_rows(summary, grid)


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


def real_maps_block(summary: Summary, grid: Sequence[str]) -> Block:
    """Every evaluated map case (by name) but the BEYOND_MAPS ones (shown in the beyond-the-paper
    section), one column per grid policy; [] when there is none."""
    cases = sorted(
        {c for (_, c), r in summary.items() if r["map_file"] and not is_beyond_map(r["map_file"])}
    )
    if not cases:
        return []
    lines = [
        "## Real maps (MovingAI, random starts and goals)",
        "",
        "| case | " + " | ".join(paper_name(p) for p in grid) + " |",
        "|---" * (len(grid) + 1) + "|",
    ]
    for c in cases:
        cells = []
        for p in grid:
            r = summary.get((p, c))
            cells.append(
                "-"
                if r is None
                else f"{r['soc']:.0f} / {r['complete_rate']:.3f} / {r['success_rate']:.2f} / "
                f"{fmt(r['soc_over_lb'], '.2f')}"
            )
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return lines


def goals_block(summary: Summary, extras: Sequence[str]) -> Block:
    return ["## Goals of the issue, as measured", "", *goal_lines(summary, extras)]


def table_blocks(
    summary: Summary,
    training: Sequence[Mapping[str, Any]],
    unfinished: Mapping[tuple[str, str], Mapping[str, Any]],
    policies: Sequence[str],
    generalize: Sequence[str],
    extras: Sequence[str],
    figures: str,
    beyond: Sequence[str] = (),
    links: str = ".",
) -> list[tuple[str, Block]]:
    """Every table of the report, in order, as (name, block); a section without rows (the
    why-undone rows, the real maps, the beyond-the-paper section) is left out. `policies` are
    the report's rows in order, `generalize`, `extras` and `beyond` the plan's: the beyond
    policies are left out of the paper's tables and have their section last (`links` is the
    repository's folder relative to the report)."""
    paper = paper_policies(policies, beyond)
    paper_extras = paper_policies(extras, beyond)
    grid = grid_policies(paper, generalize, paper_extras, summary)
    blocks = [
        ("training", training_block(training)),
        ("table2", table2_block(summary, paper)),
        *table3_blocks(summary, paper),
        ("unfinished", unfinished_block(unfinished, paper)),
        ("generalization", generalization_block(summary, grid, figures)),
        ("real maps", real_maps_block(summary, grid)),
        ("goals", goals_block(summary, paper_extras)),
        ("beyond", beyond_block(summary, unfinished, policies, beyond, links)),
    ]
    return [(name, block) for name, block in blocks if block]


def paper_policies(policies: Sequence[str], beyond: Sequence[str]) -> list[str]:
    """The policies of the paper's tables: all but the beyond ones."""
    return [p for p in policies if p not in beyond]


# ------------------------------------------------------------------------ beyond the paper
BEYOND_HEADING = "## Beyond the paper: POAQL with the cost-to-go heuristic"
BEYOND_UNDONE_HEADING = "### Why tasks stay undone beyond the paper"
CTG_CONFIG = "configs/ctg.yaml"
CTG_DOC = "docs/learning.md#the-cost-to-go-heuristic-modelheuristic-cost_to_go-beyond-the-paper"


def beyond_rows(policies: Sequence[str], beyond: Sequence[str]) -> list[str]:
    """The rows of the beyond-the-paper section: the beyond policies among the report's, then
    the policies they are compared with (plan.BEYOND_COMPARISON) among the report's."""
    chosen = [p for p in beyond if p in policies]
    return [*chosen, *(p for p in BEYOND_COMPARISON if p in policies and p not in chosen)]


def beyond_groups(summary: Summary, rows: Sequence[str]) -> list[tuple[str, list[str]]]:
    """(title, case names) of the section's row-per-policy tables, in order: the training case,
    Table III's larger cases, the dense cases of the 27 (goals.BEYOND_GOALS.dense), and every
    map case of the section's policies by name (den312d included). These are the cases of the
    section's why-undone rows; beyond_block puts the 27 cases' overview before the third."""
    train = train_case()
    maps = sorted({c for (p, c), r in summary.items() if p in rows and r["map_file"]})
    dense = BEYOND_GOALS.dense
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
        ("Real maps (MovingAI, random starts and goals; den312d only here)", maps),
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


def beyond_block(
    summary: Summary,
    unfinished: Mapping[tuple[str, str], Mapping[str, Any]],
    policies: Sequence[str],
    beyond: Sequence[str],
    links: str = ".",
) -> Block:
    """The section of the policies beyond the paper (`--beyond`) beside BEYOND_COMPARISON: the
    training case, Table III, the 27 cases (an overview, then the dense ones in full) and the
    real maps (den312d included), the goal checks (goals.beyond_goal_lines) and the why-undone
    rows of the beyond policies on those cases; [] when no beyond policy has a result. `links`
    is the repository's folder relative to the report."""
    mine = [p for p in beyond if p in policies]
    if not any(p in mine for p, _ in summary):
        return []
    rows = beyond_rows(policies, mine)
    others = [paper_name(p) for p in rows if p not in mine]
    names = _and([paper_name(p) for p in mine])
    config = posixpath.normpath(posixpath.join(links, CTG_CONFIG))
    doc = posixpath.normpath(posixpath.join(links, CTG_DOC.partition("#")[0]))
    doc += "#" + CTG_DOC.partition("#")[2]
    one = len(mine) == 1
    lines = [
        BEYOND_HEADING,
        "",
        f"This section goes beyond the paper: {names} {'is' if one else 'are'} POAQL with the "
        "cost-to-go heuristic (the BFS distance to the goal on the obstacle map in place of the "
        f"paper's Manhattan distance, [docs/learning.md]({doc})) trained on a mix of random "
        f"grids and real maps ([{CTG_CONFIG}]({config})) instead of the paper's training case "
        f"alone, so {'it is' if one else 'they are'} not the paper's method"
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
    for k, (title, group) in enumerate(beyond_groups(summary, rows)):
        if k == 2:  # after Table III: the 27 cases at a glance, then the dense ones in full
            lines += ["", "### The 27 cases (the paper's Fig. 4)", "", GRID_LEGEND, ""]
            lines += ["| case | " + " | ".join(paper_name(p) for p in rows) + " |"]
            lines += ["|---" * (len(rows) + 1) + "|", *grid_rows(summary, rows)]
        if group:
            lines += ["", f"### {title}", "", *beyond_case_table(summary, group, rows)]
            cases += group
    lines += ["", "### Goals beyond the paper, as measured", ""]
    for p in mine:
        lines += beyond_goal_lines(summary, p)
    chosen = [unfinished[(p, c)] for c in cases for p in mine if (p, c) in unfinished]
    if chosen:
        lines += ["", *undone_table(chosen, BEYOND_UNDONE_HEADING)]
    return lines


def beyond_cases(summary: Summary, policies: Sequence[str], beyond: Sequence[str]) -> list[str]:
    """The case names of the beyond-the-paper section's tables, in its order (the cases whose
    why-undone rows the report computes for the beyond policies)."""
    rows = beyond_rows(policies, [p for p in beyond if p in policies])
    return [c for _, group in beyond_groups(summary, rows) for c in group]


def incomplete_block(missing: Sequence[str]) -> Block:
    """The (policy/case) evaluations not run yet; [] when none."""
    if not missing:
        return []
    return [
        f"**Incomplete:** {len(missing)} (policy, case) evaluations have not run yet: "
        + ", ".join(missing[:12])
        + (" ..." if len(missing) > 12 else "")
    ]


def notes_block(notes: str) -> Block:
    return ["## Notes", "", notes.strip()] if notes else []
