"""The report of `poaql experiment crowds` (the jobs: evaluation/crowds.py): `docs/crowds.md`'s
tables with the goal checks of the learned plays, and RESULTS.md's crowd section.

The report reads only the jobs' files (`crowds.collect`) and writes the tables between the
markers of the report file (sections.py, shared with the lifelong and POGEMA reports);
`docs/results/crowds/` keeps the rows, so `tests/test_crowds_report.py` rebuilds the tables
from committed files.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from poaql_dist.evaluation.crowds import REFERENCE, CrowdPlan, collect
from poaql_dist.report import sections
from poaql_dist.report.markdown import Block, fmt
from poaql_dist.thresholds import at_least, at_most

COMPLETE_GOAL = 0.995
SOC_FACTOR = 1.15
PLACE = sections.Place("crowds", "Crowds", "## Crowds (beyond the paper)")
BEGIN, END = PLACE.tables
RESULTS_HEADING = PLACE.heading
RESULTS_BEGIN, RESULTS_END = PLACE.section


def tables_markdown(episodes: Any, unfinished: Any) -> str:
    """The report's tables from the two row tables: one per case (every play, with PIBT's
    figures as the yardstick), the goal checks of the learned plays, and why tasks stay
    undone."""
    from poaql_dist.evaluation.runner import summarize
    from poaql_dist.evaluation.unfinished import CIRCLING_CELLS, KINDS, summarize_unfinished

    summary = summarize(episodes)
    by_case: dict[str, list[dict[str, Any]]] = {}
    for row in summary:
        by_case.setdefault(row["case"], []).append(row)
    left_rows = unfinished.to_pylist()
    lines: list[str] = []
    goals: list[list[str]] = []
    for case, rows in by_case.items():
        ref = next((r for r in rows if r["policy"].startswith(f"{REFERENCE} / ")), None)
        first = rows[0]
        lines += [
            f"### {case}",
            "",
            f"{first['height']} x {first['width']}, {first['agents']} agents.",
            "",
            "| policy / conflicts | episodes | SoC | x PIBT | complete | success | makespan "
            "| ms/step |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            # The ratio only where both rows played the same instances (the same count).
            same = ref is not None and ref["episodes"] == r["episodes"]
            ratio = r["soc"] / ref["soc"] if ref is not None and same else None
            lines.append(
                f"| {r['policy']} | {r['episodes']} | {fmt(r['soc'], ',.1f')} | "
                f"{fmt(ratio, '.2f')} | "
                f"{fmt(r['complete_rate'], '.3f')} | {fmt(r['success_rate'], '.2f')} | "
                f"{fmt(r['makespan'], '.1f')} | {fmt(1000 * r['wall_s_per_step'], '.1f')} |"
            )
            if ref is None or not same or r["policy"].split(" / ")[0] in (REFERENCE, "greedy"):
                continue
            met = [
                at_least(r["complete_rate"], COMPLETE_GOAL),
                at_least(r["success_rate"], ref["success_rate"]),
                at_most(r["soc"], SOC_FACTOR * ref["soc"]),
            ]
            goals.append(
                [
                    case,
                    r["policy"],
                    *("met" if m else "**missed**" for m in met),
                ]
            )
        lines.append("")
    lines += [
        "### Goals of the learned plays",
        "",
        f"complete >= {COMPLETE_GOAL}, success >= PIBT's, SoC <= {SOC_FACTOR} x PIBT's, on the "
        "same instances (rows with PIBT's episode count only).",
        "",
        "| case | policy / conflicts | complete | success | SoC |",
        "|---|---|---|---|---|",
        *(f"| {' | '.join(g)} |" for g in goals),
        "",
        "### Why tasks stay undone",
        "",
        "Agents left undone at the horizon (still moving, or loading), as a share of all "
        "tasks of the case, and their counts by kind (evaluation/unfinished.py: a detour when "
        "the BFS way is longer than the Manhattan one; circling: at most "
        f"{CIRCLING_CELLS} cells visited in the last 100 steps).",
        "",
        f"| case | policy / conflicts | undone | {' | '.join(KINDS)} | circling | alone in view |",
        "|---|---|---|" + "---|" * len(KINDS) + "---|---|",
    ]
    for r in summary:
        mine = [u for u in left_rows if u["policy"] == r["policy"] and u["case"] == r["case"]]
        if not mine:
            continue
        why = summarize_unfinished(mine, r["episodes"], r["agents"])
        circling = why[f"circling (<= {CIRCLING_CELLS} cells)"]
        counts = " | ".join(str(why["kinds"][k]) for k in KINDS)
        lines.append(
            f"| {r['case']} | {r['policy']} | {why['unfinished_share']:.3f} | {counts} | "
            f"{circling} | {why['alone in view']} |"
        )
    return "\n".join(lines).rstrip() + "\n"


def write_report(plan: CrowdPlan) -> Path:
    """The tables into plan.report (between BEGIN and END; the text around them is kept) and
    the rows into plan.artifacts (episodes.parquet, unfinished.parquet)."""
    from poaql_dist.storage import write_parquet

    episodes, unfinished = collect(plan)
    plan.artifacts.mkdir(parents=True, exist_ok=True)
    write_parquet(episodes, plan.artifacts / "episodes.parquet", compression="zstd")
    write_parquet(unfinished, plan.artifacts / "unfinished.parquet", compression="zstd")
    sections.put_tables(plan.report, PLACE, tables_markdown(episodes, unfinished))
    return plan.report


def read_rows(artifacts: Path) -> tuple[Any, Any] | None:
    """(episode rows, unfinished rows) as `write_report` left them in `artifacts`; None when
    the folder holds none."""
    import pyarrow.parquet as pq

    from poaql_dist.evaluation.unfinished import UNFINISHED_SCHEMA

    episodes = sections.read_episodes(artifacts)
    if episodes is None:
        return None
    unfinished = pq.read_table(artifacts / "unfinished.parquet").cast(UNFINISHED_SCHEMA)
    return episodes, unfinished


def results_block(artifacts: Path, report: Path, results: Path) -> Block:
    """RESULTS.md's crowd section: the tables of `report` (docs/crowds.md), rebuilt from the
    rows in `artifacts`. [] when there are no rows."""
    rows = read_rows(artifacts)
    if rows is None:
        return []
    link, rel = sections.links(report, artifacts, results)
    made_by = (
        f"Made by `poaql experiment crowds` (issue 19); what the plays are and what the figures "
        f"say: [{report.as_posix()}]({link}); the rows: `{rel}/`. Every learned play is a shipped "
        "checkpoint in its own training env unless a `key=value` says otherwise; PIBT is the "
        "yardstick."
    )
    return sections.results_block(PLACE, made_by, tables_markdown(*rows))


def write_results_section(artifacts: Path, report: Path, results: Path) -> bool:
    """Replace the crowd section of `results` (RESULTS.md) in place, or add it before the
    notes; False when `results` does not exist or there are no rows."""
    return sections.put_section(results, results_block(artifacts, report, results))


def report_tables(report: Path) -> str:
    """The tables part of a written report (what `tables_markdown` wrote there)."""
    return sections.report_tables(report, PLACE)
