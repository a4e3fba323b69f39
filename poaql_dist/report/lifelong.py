"""The report of `poaql experiment lifelong` (the jobs: evaluation/lifelong.py):
`docs/lifelong.md`'s tables with the goal checks of the learned plays and throughput curves,
and RESULTS.md's lifelong section.

The report reads only the jobs' files (`crowds.collect`); `docs/results/lifelong/` keeps the
rows, so `tests/test_lifelong_report.py` rebuilds the tables from committed files.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from poaql_dist.evaluation.crowds import CrowdPlan, collect
from poaql_dist.report import sections
from poaql_dist.report.markdown import Block, fmt
from poaql_dist.thresholds import at_least

REFERENCE = "pibt / bans"
"""The row every learned play is measured against: PIBT as published, its own moves."""
PLACE = sections.Place("lifelong", "Lifelong", "## Lifelong (beyond the paper)")
BEGIN, END = PLACE.tables
RESULTS_HEADING = PLACE.heading
RESULTS_BEGIN, RESULTS_END = PLACE.section


def _map_of(row: dict[str, Any]) -> str:
    return Path(row["map_file"]).stem if row.get("map_file") else row["case"]


def tables_markdown(episodes: Any) -> str:
    """One table per map (every play at every agent count: throughput, its ratio to PIBT's,
    tasks per agent, the share of agents with a task, episodes where all had one), then the
    goal checks of the learned plays."""
    from poaql_dist.evaluation.runner import summarize

    summary = summarize(episodes)
    by_map: dict[str, list[dict[str, Any]]] = {}
    for row in summary:
        by_map.setdefault(_map_of(row), []).append(row)
    horizon: dict[str, int] = {}
    for e in episodes.to_pylist():
        horizon[_map_of(e)] = max(horizon.get(_map_of(e), 0), int(e["length"]))
    lines: list[str] = []
    goals: list[str] = []
    for name, rows in by_map.items():
        counts = sorted({r["agents"] for r in rows})
        first = rows[0]
        lines += [
            f"### {name}",
            "",
            f"{first['height']} x {first['width']}, horizon {horizon[name]} steps, "
            f"{first['episodes']} episodes per agent count; throughput = tasks completed per "
            "step (x PIBT: over PIBT's on the same instances and task streams).",
            "",
            "| policy / conflicts | agents | throughput | x PIBT | tasks / agent "
            "| agents with a task | all agents | ms/step |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for n in counts:
            at_n = [r for r in rows if r["agents"] == n]
            ref = next((r for r in at_n if r["policy"] == REFERENCE), None)
            for r in at_n:
                ratio = r["throughput"] / ref["throughput"] if ref and ref["throughput"] else None
                lines.append(
                    f"| {r['policy']} | {n} | {fmt(r['throughput'], '.3f')} | "
                    f"{fmt(ratio, '.2f')} | {fmt(r['tasks_per_agent'], '.2f')} | "
                    f"{fmt(r['complete_rate'], '.3f')} | {fmt(r['success_rate'], '.2f')} | "
                    f"{fmt(1000 * r['wall_s_per_step'], '.1f')} |"
                )
                learned = r["policy"].split(" / ")[0] not in ("pibt", "greedy", "random")
                if ref is None or not learned:
                    continue
                met = [
                    at_least(r["throughput"], ref["throughput"]),
                    at_least(r["success_rate"], 1.0),
                ]
                goals.append(
                    f"| {name} | {n} | {r['policy']} | "
                    + " | ".join("met" if m else "**missed**" for m in met)
                    + " |"
                )
        lines.append("")
    lines += [
        "### Goals of the learned plays",
        "",
        "Throughput >= PIBT's on the same instances and task streams, and no agent frozen "
        "(every agent completes a task in every episode: 'all agents' = 1).",
        "",
        "| map | agents | policy / conflicts | throughput | no agent frozen |",
        "|---|---|---|---|---|",
        *goals,
    ]
    return "\n".join(lines).rstrip() + "\n"


def plot_throughput(episodes: Any, out: Path) -> Path:
    """Throughput against the agent count, one panel per map, one line per play."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from poaql_dist.evaluation.runner import summarize

    summary = summarize(episodes)
    maps = list(dict.fromkeys(_map_of(r) for r in summary)) or ["(no rows)"]
    fig, axes = plt.subplots(1, len(maps), figsize=(5.5 * len(maps), 4.2), squeeze=False)
    for ax, name in zip(axes[0], maps, strict=True):
        rows = [r for r in summary if _map_of(r) == name]
        for policy in dict.fromkeys(r["policy"] for r in rows):
            mine = sorted((r for r in rows if r["policy"] == policy), key=lambda r: r["agents"])
            ax.plot(
                [r["agents"] for r in mine],
                [r["throughput"] for r in mine],
                marker="o",
                label=policy,
            )
        ax.set_title(name)
        ax.set_xlabel("agents")
        ax.set_ylabel("throughput (tasks completed per step)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Lifelong tasks: throughput (mean over episodes)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def write_report(p: CrowdPlan) -> Path:
    """The tables into p.report (between BEGIN and END; the text around them is kept), the
    rows into p.artifacts/episodes.parquet and the curves into p.artifacts/throughput.png."""
    from poaql_dist.storage import write_parquet

    episodes, _ = collect(p)
    p.artifacts.mkdir(parents=True, exist_ok=True)
    write_parquet(episodes, p.artifacts / "episodes.parquet", compression="zstd")
    plot_throughput(episodes, p.artifacts / "throughput.png")
    sections.put_tables(p.report, PLACE, tables_markdown(episodes))
    return p.report


def read_rows(artifacts: Path) -> Any | None:
    """The episode rows as `write_report` left them in `artifacts`; None without them."""
    return sections.read_episodes(artifacts)


def results_block(artifacts: Path, report: Path, results: Path) -> Block:
    """RESULTS.md's lifelong section, rebuilt from the rows in `artifacts`; [] without rows."""
    rows = read_rows(artifacts)
    if rows is None:
        return []
    link, rel = sections.links(report, artifacts, results)
    made_by = (
        f"Made by `poaql experiment lifelong` (issue 22); what the plays are and what the "
        f"figures say: [{report.as_posix()}]({link}); the rows and the curves "
        f"([throughput.png]({rel}/throughput.png)): `{rel}/`."
    )
    return sections.results_block(PLACE, made_by, tables_markdown(rows))


def write_results_section(artifacts: Path, report: Path, results: Path) -> bool:
    """Replace the lifelong section of `results` in place, or add it before the notes."""
    return sections.put_section(results, results_block(artifacts, report, results))


def report_tables(report: Path) -> str:
    return sections.report_tables(report, PLACE)
