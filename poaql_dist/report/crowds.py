"""The report of `poaql experiment crowds` (the jobs: evaluation/crowds.py): `docs/crowds.md`'s
tables with the goal checks of the learned plays, and RESULTS.md's crowd section.

The report reads only the jobs' files (`crowds.collect`) and writes the tables between the
markers of the report file; `docs/results/crowds/` keeps the rows, so
`tests/test_crowds_report.py` rebuilds the tables from committed files. `put_tables`,
`marked_text` and `put_section` are shared with the lifelong report (lifelong.py).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from poaql_dist.evaluation.crowds import REFERENCE, CrowdPlan, collect
from poaql_dist.thresholds import at_least, at_most

COMPLETE_GOAL = 0.995
SOC_FACTOR = 1.15
BEGIN, END = "<!-- crowds tables: begin -->", "<!-- crowds tables: end -->"
RESULTS_HEADING = "## Crowds (beyond the paper)"
RESULTS_BEGIN, RESULTS_END = "<!-- crowds section: begin -->", "<!-- crowds section: end -->"


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None or value != value else format(value, spec)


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
                f"| {r['policy']} | {r['episodes']} | {_fmt(r['soc'], ',.1f')} | "
                f"{_fmt(ratio, '.2f')} | "
                f"{_fmt(r['complete_rate'], '.3f')} | {_fmt(r['success_rate'], '.2f')} | "
                f"{_fmt(r['makespan'], '.1f')} | {_fmt(1000 * r['wall_s_per_step'], '.1f')} |"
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
    put_tables(plan.report, "Crowds", BEGIN, END, tables_markdown(episodes, unfinished))
    return plan.report


def put_tables(report: Path, title: str, begin: str, end: str, tables: str) -> None:
    """Write `tables` between the markers of `report`, keeping the text around them (a new
    report is `# title` and the markers; markers missing are added at its end)."""
    text = report.read_text() if report.is_file() else f"# {title}\n\n{begin}\n{end}\n"
    if begin not in text or end not in text:
        text = text.rstrip() + f"\n\n{begin}\n{end}\n"
    report.write_text(_replace_marked(text, begin, end, f"\n{tables}"))


def marked_text(path: Path, begin: str, end: str) -> str:
    """What stands between the markers of `path` (the tables `put_tables` wrote)."""
    return path.read_text().split(begin, 1)[1].split(end, 1)[0].lstrip("\n")


def _replace_marked(text: str, begin: str, end: str, inner: str) -> str:
    """`text` with what stands between the markers `begin` and `end` replaced by `inner`."""
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{begin}{inner}{end}{tail}"


def read_rows(artifacts: Path) -> tuple[Any, Any] | None:
    """(episode rows, unfinished rows) as `write_report` left them in `artifacts`; None when
    the folder holds none."""
    import pyarrow.parquet as pq

    from poaql_dist.evaluation.runner import in_episode_schema
    from poaql_dist.evaluation.unfinished import UNFINISHED_SCHEMA

    if not (artifacts / "episodes.parquet").is_file():
        return None
    episodes = in_episode_schema(pq.read_table(artifacts / "episodes.parquet"))
    unfinished = pq.read_table(artifacts / "unfinished.parquet").cast(UNFINISHED_SCHEMA)
    return episodes, unfinished


def results_block(artifacts: Path, report: Path, results: Path) -> list[str]:
    """RESULTS.md's crowd section: the tables of `report` (docs/crowds.md), rebuilt from the
    rows in `artifacts`, between markers, so both `poaql experiment paper` (which writes
    RESULTS.md whole) and `poaql experiment crowds` (which replaces only this section) write
    the same lines. [] when there are no rows."""
    rows = read_rows(artifacts)
    if rows is None:
        return []
    link = os.path.relpath(report, results.parent)
    rel = os.path.relpath(artifacts, results.parent)
    return [
        RESULTS_BEGIN,
        RESULTS_HEADING,
        "",
        f"Made by `poaql experiment crowds` (issue 19); what the plays are and what the figures "
        f"say: [{report.as_posix()}]({link}); the rows: `{rel}/`. Every learned play is a shipped "
        "checkpoint in its own training env unless a `key=value` says otherwise; PIBT is the "
        "yardstick.",
        "",
        *tables_markdown(*rows).rstrip("\n").splitlines(),
        RESULTS_END,
    ]


def write_results_section(artifacts: Path, report: Path, results: Path) -> bool:
    """Replace the crowd section of `results` (RESULTS.md) in place, or add it before the
    notes; False when `results` does not exist or there are no rows."""
    return put_section(results, results_block(artifacts, report, results))


def put_section(results: Path, block: list[str]) -> bool:
    """Put `block` (its first and last lines are its markers) into `results`: in place of the
    section between the same markers, else before the notes, else at the end. False when
    `results` does not exist or the block is empty."""
    if not block or not results.is_file():
        return False
    begin, end = block[0], block[-1]
    text = results.read_text()
    section = "\n".join(block) + "\n"
    if begin in text and end in text:
        inner = "\n" + "\n".join(block[1:-1]) + "\n"  # the block without its markers
        text = _replace_marked(text, begin, end, inner)
    elif "\n## Notes\n" in text:
        head, tail = text.split("\n## Notes\n", 1)
        text = head + "\n" + section + "\n## Notes\n" + tail
    else:
        text = text.rstrip("\n") + "\n\n" + section
    results.write_text(text)
    return True


def report_tables(report: Path) -> str:
    """The tables part of a written report (what `tables_markdown` wrote there)."""
    return marked_text(report, BEGIN, END)
