"""RESULTS.md of `poaql experiment paper`: the paper's tables beside ours, and Fig. 4 plots.

Everything here reads what the earlier stages wrote (eval/<policy>/<case>.parquet and the
training runs' metrics), so the report can be regenerated at any time, from partial results
too: a missing job shows as "-" and the report says which jobs are missing.
"""

from __future__ import annotations

import math
import os
import platform
import subprocess
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from poaql_dist.config import PAPER_TABLE_II
from poaql_dist.evaluation.cases import PAPER_FIGURES, paper_cases, train_case
from poaql_dist.evaluation.experiment import (
    PAPER_NAME,
    REFERENCES,
    Plan,
    eval_jobs,
    table3_cases,
    trained_minutes,
)
from poaql_dist.evaluation.runner import read_episodes, summarize
from poaql_dist.methods import IQL_TEAM, POAQL
from poaql_dist.storage import write_parquet


def _fmt(value: Any, spec: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, spec)


def load_episodes(plan: Plan) -> pa.Table | None:
    """Every episode of every eval file written so far (None when there is none)."""
    files = sorted((plan.root / "eval").glob("*/*.parquet"))
    return read_episodes(files) if files else None


def unfinished_lines(plan: Plan, summary: dict[tuple[str, str], dict[str, Any]]) -> list[str]:
    """Table of why tasks stay undone on the training and Table III cases, from the eval jobs'
    unfinished files (jobs written before those existed have none and are left out)."""
    from poaql_dist.evaluation.unfinished import CIRCLING_CELLS, KINDS

    rows = []
    windows = set()
    policies = _policies(plan)
    for c in table3_cases():
        for policy in policies:
            path = plan.root / "unfinished" / policy / f"{c.name}.parquet"
            if not path.is_file() or (policy, c.name) not in summary:
                continue
            left = pq.read_table(path).to_pylist()
            windows |= {r["window"] for r in left}
            rows.append(_unfinished_row(policy, c.name, left, summary[(policy, c.name)], c.agents))
    if not rows:
        return []
    window = "/".join(str(w) for w in sorted(windows)) or "100"
    return [
        "### Why tasks stay undone",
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
        *rows,
        "",
    ]


def _unfinished_row(
    policy: str, case: str, left: list[dict[str, Any]], summary: dict[str, Any], agents: int
) -> str:
    from poaql_dist.evaluation.unfinished import CIRCLING_CELLS, KINDS, summarize_unfinished

    s = summarize_unfinished(left, summary["episodes"], agents)
    n = max(s["unfinished"], 1)
    share = [f"{s['kinds'][k] / n:.0%}" for k in KINDS]
    return (
        f"| {_label(policy)} | {case} | {summary['episodes']} | {s['unfinished']} of "
        f"{s['tasks']} | " + " | ".join(share) + f" | "
        f"{s[f'circling (<= {CIRCLING_CELLS} cells)'] / n:.0%} | {s['alone in view'] / n:.0%} |"
    )


def load_summary(
    plan: Plan, episodes: pa.Table | None = None
) -> dict[tuple[str, str], dict[str, Any]]:
    """(policy, case name) -> summary row, over every eval file written so far."""
    table = load_episodes(plan) if episodes is None else episodes
    return {} if table is None else {(r["policy"], r["case"]): r for r in summarize(table)}


def training_rows(plan: Plan) -> list[dict[str, Any]]:
    """One row per trained method, and per --extra checkpoint whose folder holds its run's
    metrics: budget spent, steps, updates, rates, last periodic eval."""
    rows = []
    from poaql_dist.runtime.checkpoint import run_dir_of

    runs = [(m, plan.run_dir(m)) for m in plan.methods]
    runs += [(name, run_dir_of(ckpt)) for name, ckpt in plan.extra]
    for method, run_dir in runs:
        path = run_dir / "metrics.parquet"
        if not path.is_file():
            continue
        metrics = pq.read_table(path).to_pylist()
        last = metrics[-1]
        wall = trained_minutes(run_dir) * 60
        evals = [m for m in metrics if m.get("eval_complete_rate") is not None]
        rows.append(
            {
                "method": method,
                "minutes": wall / 60,
                "env_steps": last["env_steps"],
                "updates": last["updates"],
                "env_steps_per_s": last["env_steps"] / wall if wall else math.nan,
                "updates_per_s": last["updates"] / wall if wall else math.nan,
                "eval": evals[-1] if evals else None,
            }
        )
    return rows


def _revision() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        )
        dirty = subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True)
        return out.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _hardware() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return f"{cpu}, {os.cpu_count()} cores, {gpu}, Python {platform.python_version()}, torch {torch.__version__}"


def _criteria_row(r: dict[str, Any] | None) -> list[str]:
    if r is None:
        return ["-"] * 6
    return [
        _fmt(r["soc"], ".1f"),
        _fmt(r["complete_rate"], ".3f"),
        _fmt(r["success_rate"], ".2f"),
        _fmt(r["soc_over_lb"], ".3f"),
        _fmt(r["makespan"], ".1f"),
        _fmt(1e3 * r["wall_s_per_step"], ".2f"),
    ]


def _label(policy: str) -> str:
    return PAPER_NAME.get(policy, policy)


def _policies(plan: Plan) -> list[str]:
    trained = [m for m in plan.methods if plan.run_dir(m).is_dir()]
    return [*trained, *(n for n, _ in plan.extra), *REFERENCES]


def _case_table(
    summary: dict[tuple[str, str], dict[str, Any]], case_name: str, key: tuple, policies: list[str]
) -> list[str]:
    head = (
        "| method | episodes | SoC | complete | success | SoC/LB (succ.) | makespan | ms/step "
        "| paper SoC | paper complete | paper success |"
    )
    lines = [head, "|---" * 11 + "|"]
    for p in policies:
        paper = PAPER_FIGURES.get((*key, _label(p)))
        row = summary.get((p, case_name))
        ours = [str(row["episodes"]) if row else "-", *_criteria_row(row)]
        theirs = [f"{v:g}" for v in paper] if paper else ["", "", ""]
        lines.append(f"| {_label(p)} | " + " | ".join(ours + theirs) + " |")
    return lines


def _gap(summary: dict, policy: str, case: str) -> str:
    ours, ref = summary.get((policy, case)), summary.get(("pibt", case))
    if ours is None or ref is None or not ref["soc"]:
        return "-"
    return f"{ours['soc'] / ref['soc']:.2f}"


# Means of per-episode rates carry float rounding: 3,960 of 4,000 tasks averages to
# 0.98999999999999988, which is the 0.99 of the goal. Thresholds are compared with this slack.
_SLACK = 1e-9


def _at_least(value: float, threshold: float) -> bool:
    return value >= threshold - _SLACK


def _at_most(value: float, threshold: float) -> bool:
    return value <= threshold + _SLACK


def goal_lines(plan: Plan, summary: dict[tuple[str, str], dict[str, Any]]) -> list[str]:
    """The issue's goals, each checked against the measured numbers."""
    train = train_case().name
    lines = []

    def check(label: str, ok: bool | None, detail: str) -> None:
        mark = "not measured" if ok is None else ("met" if ok else "NOT met")
        lines.append(f"- {label}: **{mark}** ({detail})")

    goal = PAPER_TABLE_II[POAQL.name]  # the paper's Table II row: SoC, complete, success
    for p in (POAQL.name, *(n for n, _ in plan.extra)):
        r = summary.get((p, train))
        if r is None:
            check(f"{_label(p)} at or beyond Table II", None, "no evaluation")
            continue
        ok = (
            _at_most(r["soc"], goal[0])
            and _at_least(r["complete_rate"], goal[1])
            and _at_least(r["success_rate"], goal[2])
        )
        check(
            f"{_label(p)} at or beyond the paper's Table II row (SoC <= {goal[0]:g}, complete "
            f">= {goal[1]:g}, success >= {goal[2]:g})",
            ok,
            f"SoC {r['soc']:.1f}, complete {r['complete_rate']:.3f}, success "
            f"{r['success_rate']:.2f}",
        )
    poaql = summary.get((POAQL.name, train))
    for rival in ("greedy", IQL_TEAM.name):
        r = summary.get((rival, train))
        if poaql is None or r is None:
            check(f"POAQL ahead of {rival}", None, "missing evaluation")
            continue
        ok = (
            poaql["soc"] < r["soc"]
            and poaql["complete_rate"] > r["complete_rate"]
            and poaql["success_rate"] > r["success_rate"]
        )
        check(
            f"POAQL ahead of {_label(rival)} on every criterion (training case)",
            ok,
            f"SoC {poaql['soc']:.1f} vs {r['soc']:.1f}, complete {poaql['complete_rate']:.3f} "
            f"vs {r['complete_rate']:.3f}, success {poaql['success_rate']:.2f} vs "
            f"{r['success_rate']:.2f}",
        )
    for case in table3_cases()[1:]:
        for p in (POAQL.name, *(n for n, _ in plan.extra)):
            r = summary.get((p, case.name))
            if r is None:
                continue
            paper = PAPER_FIGURES[(case.height, case.density, case.agents, POAQL.paper_label)]
            check(
                f"{_label(p)} complete rate >= 0.99 on {case.name}",
                _at_least(r["complete_rate"], 0.99),
                f"{r['complete_rate']:.4f} over {r['episodes']} episodes; success "
                f"{r['success_rate']:.2f} (paper {paper[2]:g})",
            )
    return lines


def write_results(plan: Plan, commands: Sequence[str], notes: str = "") -> Path:
    """Write plan.results, its figures and episodes.parquet (plan.artifacts) from what exists."""
    from poaql_dist.evaluation.plots import plot_criterion_grid

    episodes = load_episodes(plan)
    summary = load_summary(plan, episodes)
    policies = _policies(plan)
    figures = plan.artifacts
    out = plan.results
    rel = os.path.relpath(figures, out.parent)
    lines = [
        "# Results: the POAQL paper's experiments, reproduced on this machine",
        "",
        f"Generated {datetime.now(UTC):%Y-%m-%d %H:%M} UTC by `poaql experiment paper` from "
        f"`{plan.root}` at revision {_revision()}.",
        f"Hardware: {_hardware()}.",
        f"Training budget: {plan.budget:g} x 120 min = **{plan.minutes:g} min of wall-clock per "
        f"method** ({'serial' if not plan.workers else f'{plan.workers} Ray rollout workers'}"
        "; the commands below say how many trainings shared the machine). "
        f"Episodes per case: {plan.episodes} "
        f"(other 100 x 100 cases than Table III's: {plan.episodes_100}; real maps: "
        f"{plan.episodes_maps}); the Table II / III tables and the goal checks give the count "
        "behind each row, files kept from runs with other counts included.",
        "",
        "## Commands",
        "",
        "```",
        *commands,
        "```",
        "",
    ]
    lines += [
        "## Training (the paper's Table II fps column, on this machine)",
        "",
        "| method | wall min | env steps | updates | env steps/s | updates/s | last periodic eval "
        "(SoC / complete / success) |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in training_rows(plan):
        ev = t["eval"]
        last = (
            f"{ev['eval_soc']:.1f} / {ev['eval_complete_rate']:.3f} / {ev['eval_success_rate']:.2f}"
            if ev
            else "-"
        )
        lines.append(
            f"| {_label(t['method'])} | {t['minutes']:.1f} | {t['env_steps']:,} | "
            f"{t['updates']:,} | {t['env_steps_per_s']:.0f} | {t['updates_per_s']:.1f} | {last} |"
        )
    train = train_case()
    lines += [
        "",
        f"## Table II: the training case ({train.name}), greedy policies on fixed instances",
        "",
        *_case_table(summary, train.name, (10, 0.2, 10), policies),
        "",
        "## Table III: more unobserved agents (density 0.2, one agent per map width)",
        "",
    ]
    for case in table3_cases():
        lines += [
            f"### {case.name}",
            "",
            *_case_table(summary, case.name, (case.height, case.density, case.agents), policies),
            "",
        ]
    lines += unfinished_lines(plan, summary)
    grid_policies = [p for p in policies if p in plan.generalize or p in dict(plan.extra)]
    grid_policies = [p for p in grid_policies if any((p, c.name) in summary for c in paper_cases())]
    lines += [
        "## Generalization: the 27 cases (the paper's Fig. 4)",
        "",
        "SoC / complete / success / SoC-over-LB (successful episodes) per policy; `xPIBT` is the "
        "policy's SoC over PIBT's on the same instances.",
        "",
        f"![sum of costs]({rel}/fig4-soc.png)",
        f"![complete rate]({rel}/fig4-complete_rate.png)",
        f"![success rate]({rel}/fig4-success_rate.png)",
        "",
        "| case | " + " | ".join(_label(p) for p in grid_policies) + " |",
        "|---" * (len(grid_policies) + 1) + "|",
    ]
    for case in paper_cases():
        cells = []
        for p in grid_policies:
            r = summary.get((p, case.name))
            if r is None:
                cells.append("-")
                continue
            gap = "" if p == "pibt" else f" x{_gap(summary, p, case.name)}PIBT"
            cells.append(
                f"{r['soc']:.0f} / {r['complete_rate']:.3f} / {r['success_rate']:.2f} / "
                f"{_fmt(r['soc_over_lb'], '.2f')}{gap}"
            )
        lines.append(f"| {case.name} | " + " | ".join(cells) + " |")
    map_rows = sorted({c for (_, c), r in summary.items() if r["map_file"]})
    if map_rows:
        lines += [
            "",
            "## Real maps (MovingAI, random starts and goals)",
            "",
            "| case | " + " | ".join(_label(p) for p in grid_policies) + " |",
            "|---" * (len(grid_policies) + 1) + "|",
        ]
        for c in map_rows:
            cells = []
            for p in grid_policies:
                r = summary.get((p, c))
                cells.append(
                    "-"
                    if r is None
                    else f"{r['soc']:.0f} / {r['complete_rate']:.3f} / {r['success_rate']:.2f} / "
                    f"{_fmt(r['soc_over_lb'], '.2f')}"
                )
            lines.append(f"| {c} | " + " | ".join(cells) + " |")
    lines += ["", "## Goals of the issue, as measured", "", *goal_lines(plan, summary), ""]
    missing = eval_jobs(plan)
    if missing:
        lines += [
            f"**Incomplete:** {len(missing)} (policy, case) evaluations have not run yet: "
            + ", ".join(f"{j.policy}/{j.case.name}" for j in missing[:12])
            + (" ..." if len(missing) > 12 else ""),
            "",
        ]
    if episodes is not None:
        figures.mkdir(parents=True, exist_ok=True)
        write_parquet(episodes, figures / "episodes.parquet", compression="zstd")
    if notes:  # after the numbers: readers look at the tables first
        lines += ["## Notes", "", notes.strip(), ""]
    grid_rows = [r for (p, c), r in summary.items() if p in grid_policies]
    if grid_rows:
        for key in ("soc", "complete_rate", "success_rate"):
            plot_criterion_grid(grid_rows, key, figures / f"fig4-{key}.png")
    out.write_text("\n".join(lines))
    return out
