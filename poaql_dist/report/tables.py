"""RESULTS.md's tables as markdown: pure functions from rows to lines, no IO.

The report (results.py) reads its inputs (episode summaries, training rows, why-undone rows),
and `markdown.report_text` joins the blocks built here and in beyond.py (the beyond-the-paper
section); a block is a list of lines, and blocks are separated by one blank line.
tests/test_results_md.py rebuilds the committed RESULTS.md's tables from the committed
docs/results/*.parquet with the same functions.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import pyarrow as pa

from poaql_dist import metric_names as mn
from poaql_dist.evaluation.cases import (
    EvalCase,
    paper_cases,
    paper_figure,
    paper_name,
    table3_cases,
    train_case,
)
from poaql_dist.evaluation.unfinished import CIRCLING_CELLS, KINDS, summarize_unfinished
from poaql_dist.report.beyond import beyond_block
from poaql_dist.report.goals import goal_lines
from poaql_dist.report.markdown import (
    GRID_LEGEND,
    Block,
    Summary,
    fmt,
    grid_rows,
    undone_table,
)
from poaql_dist.report.story import Story, paper_story

if TYPE_CHECKING:
    from poaql_dist.report.plan import Plan

# The inputs of the training and the why-undone tables, as the report writes them beside
# RESULTS.md (docs/results/training.parquet, unfinished.parquet). In both, `carried_over` names
# the source of a row that was carried over (`poaql experiment paper --stage carry-over`), and
# is null for a row computed from this experiment folder.
TRAINING_SCHEMA = pa.schema(
    [
        ("method", pa.string()),
        ("minutes", pa.float64()),
        (mn.ENV_STEPS, pa.int64()),
        (mn.UPDATES, pa.int64()),
        ("env_steps_per_s", pa.float64()),  # the run's means (metrics' are a window's)
        ("updates_per_s", pa.float64()),
        (mn.EVAL_SOC, pa.float64()),
        (mn.EVAL_COMPLETE_RATE, pa.float64()),
        (mn.EVAL_SUCCESS_RATE, pa.float64()),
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
TRAINING_HEADING = "## Training (the paper's Table II fps column, on this machine)"


def training_block(rows: Sequence[Mapping[str, Any]]) -> Block:
    lines = [
        TRAINING_HEADING,
        "",
        "| method | wall min | env steps | updates | env steps/s | updates/s | last periodic eval "
        "(SoC / complete / success) |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in rows:
        last = (
            "-"
            if t.get(mn.EVAL_COMPLETE_RATE) is None
            else f"{t[mn.EVAL_SOC]:.1f} / {t[mn.EVAL_COMPLETE_RATE]:.3f} / "
            f"{t[mn.EVAL_SUCCESS_RATE]:.2f}"
        )
        lines.append(
            f"| {paper_name(t['method'])} | {t['minutes']:.1f} | {t[mn.ENV_STEPS]:,} | "
            f"{t[mn.UPDATES]:,} | {t['env_steps_per_s']:.0f} | {t['updates_per_s']:.1f} | {last} |"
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


# -------------------------------------------------------------- the 27 cases and the real maps
def grid_policies(
    policies: Sequence[str], generalize: Sequence[str], extras: Sequence[str], summary: Summary
) -> list[str]:
    """The columns of the generalization tables: --generalize policies and the extra
    checkpoints, in the report's order, that have at least one of the 27 cases."""
    chosen = [p for p in policies if p in generalize or p in extras]
    return [p for p in chosen if any((p, c.name) in summary for c in paper_cases())]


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


def real_maps_block(summary: Summary, grid: Sequence[str], story: Story) -> Block:
    """Every evaluated map case (by name) but those of the story's own maps (shown in the
    beyond-the-paper section), one column per grid policy; [] when there is none."""
    own = story.beyond.is_own_map
    cases = sorted({c for (_, c), r in summary.items() if r["map_file"] and not own(r["map_file"])})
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
    story: Story | None = None,
) -> list[tuple[str, Block]]:
    """Every table of the report, in order, as (name, block); a section without rows (the
    why-undone rows, the real maps, the beyond-the-paper section) is left out. `policies` are
    the report's rows in order, `generalize`, `extras` and `beyond` the plan's: the beyond
    policies are left out of the paper's tables and have their section last (`links` is the
    repository's folder relative to the report); `story` is the plan's (by default the
    paper's, story.paper_story)."""
    story = paper_story() if story is None else story
    paper = paper_policies(policies, beyond)
    paper_extras = paper_policies(extras, beyond)
    grid = grid_policies(paper, generalize, paper_extras, summary)
    blocks = [
        ("training", training_block(training)),
        ("table2", table2_block(summary, paper)),
        *table3_blocks(summary, paper),
        ("unfinished", unfinished_block(unfinished, paper)),
        ("generalization", generalization_block(summary, grid, figures)),
        ("real maps", real_maps_block(summary, grid, story)),
        ("goals", goals_block(summary, paper_extras)),
        ("beyond", beyond_block(story.beyond, summary, unfinished, policies, beyond, links)),
    ]
    return [(name, block) for name, block in blocks if block]


def paper_policies(policies: Sequence[str], beyond: Sequence[str]) -> list[str]:
    """The policies of the paper's tables: all but the beyond ones."""
    return [p for p in policies if p not in beyond]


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
