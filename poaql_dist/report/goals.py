"""The issue's goals, each checked against the measured numbers (RESULTS.md's goal section).

Pure: (policy, case) summary rows in, markdown lines out. Every threshold of the paper's goals
is one of the paper's figures, read from `cases.PAPER_FIGURES` (through `cases.paper_figure`):
the POAQL row of Table II on the training case, and POAQL's complete rate on the larger Table
III cases. The goals of the policies beyond the paper (`--beyond`, checked in their own
section) are not the paper's: their thresholds are the story's (`story.BeyondGoals`, typed
once in configs/report/paper.yaml).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from poaql_dist.evaluation.cases import (
    map_stem,
    paper_cases,
    paper_figure,
    paper_name,
    table3_cases,
    train_case,
)
from poaql_dist.methods import IQL_TEAM, POAQL
from poaql_dist.report.story import BeyondGoals, paper_story
from poaql_dist.thresholds import SLACK, at_least, at_most

Summary = Mapping[tuple[str, str], Mapping[str, Any]]

RIVALS = ("greedy", IQL_TEAM.name)
"""Whom POAQL must beat on every criterion of the training case."""


def table2_goal() -> tuple[float, float, float]:
    """The paper's Table II POAQL row, (SoC, complete, success): the training-case goal."""
    goal = paper_figure(train_case(), POAQL.name)
    assert goal is not None, "cases.PAPER_FIGURES lacks POAQL's Table II row"
    return goal


def complete_goals() -> list[tuple[str, float, float]]:
    """(case name, the paper's POAQL complete rate: the goal, its success rate) per Table III
    case beyond the training case that the paper reports."""
    out = []
    for case in table3_cases():
        figure = paper_figure(case, POAQL.name)
        if case != train_case() and figure is not None:
            out.append((case.name, figure[1], figure[2]))
    return out


def goal_lines(summary: Summary, extras: Sequence[str] = ()) -> list[str]:
    """One line per goal: POAQL (and each extra checkpoint) at or beyond the paper's Table II
    row, POAQL ahead of the rivals on the training case, and the complete-rate goals of the
    larger Table III cases; "not measured" where an evaluation is missing."""
    train = train_case().name
    lines = []

    def check(label: str, ok: bool | None, detail: str) -> None:
        mark = "not measured" if ok is None else ("met" if ok else "NOT met")
        lines.append(f"- {label}: **{mark}** ({detail})")

    soc, complete, success = table2_goal()
    for p in (POAQL.name, *extras):
        r = summary.get((p, train))
        if r is None:
            check(f"{paper_name(p)} at or beyond Table II", None, "no evaluation")
            continue
        ok = (
            at_most(r["soc"], soc)
            and at_least(r["complete_rate"], complete)
            and at_least(r["success_rate"], success)
        )
        check(
            f"{paper_name(p)} at or beyond the paper's Table II row (SoC <= {soc:g}, complete "
            f">= {complete:g}, success >= {success:g})",
            ok,
            f"SoC {r['soc']:.1f}, complete {r['complete_rate']:.3f}, success "
            f"{r['success_rate']:.2f}",
        )
    poaql = summary.get((POAQL.name, train))
    for rival in RIVALS:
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
            f"POAQL ahead of {paper_name(rival)} on every criterion (training case)",
            ok,
            f"SoC {poaql['soc']:.1f} vs {r['soc']:.1f}, complete {poaql['complete_rate']:.3f} "
            f"vs {r['complete_rate']:.3f}, success {poaql['success_rate']:.2f} vs "
            f"{r['success_rate']:.2f}",
        )
    for case, goal, paper_success in complete_goals():
        for p in (POAQL.name, *extras):
            r = summary.get((p, case))
            if r is None:
                continue
            check(
                f"{paper_name(p)} complete rate >= {goal:g} on {case}",
                at_least(r["complete_rate"], goal),
                f"{r['complete_rate']:.4f} over {r['episodes']} episodes; success "
                f"{r['success_rate']:.2f} (paper {paper_success:g})",
            )
    return lines


# ------------------------------------------------------------------------ beyond the paper
def _cases_goal(
    check: Callable[[str, bool | None, str], None],
    label: str,
    figures: Sequence[tuple[str, float | None]],
    ok: Callable[[float], bool],
    show: Callable[[float], str],
    worst: Callable[[Sequence[float]], float],
) -> None:
    """One goal over several cases, from (case, figure or None when not measured): NOT met
    when a measured case misses it, not measured when a case is missing (or all are), else
    met; the detail gives the measured count, the cases that miss it, the missing ones and
    the worst figure."""
    measured = [(c, v) for c, v in figures if v is not None]
    missing = [c for c, v in figures if v is None]
    short = [(c, v) for c, v in measured if not ok(v)]
    if not measured:
        check(label, None, "no evaluation")
        return
    parts = [f"{len(measured)} of {len(figures)} cases measured"]
    if short:
        parts.append("missed on " + ", ".join(f"{c} {show(v)}" for c, v in short))
    if missing:
        parts.append("missing " + ", ".join(missing))
    bad = worst([v for _, v in measured])
    parts.append("worst " + next(f"{c} {show(v)}" for c, v in measured if v == bad))
    check(label, False if short else None if missing else True, "; ".join(parts))


def beyond_goal_lines(summary: Summary, policy: str, goals: BeyondGoals | None = None) -> list[str]:
    """The four goals of a policy beyond the paper (`goals`, by default the paper story's): the
    training case no worse than `goals.train_reference`, `goals.maps` complete at every agent
    count evaluated, every dense case of the 27 complete, and SoC within `goals.soc_over_pibt`
    of PIBT's on every sparse case of the 27; "met", "NOT met" or "not measured" with the
    figures."""
    goals = paper_story().beyond.goals if goals is None else goals
    lines: list[str] = []
    name = paper_name(policy)

    def check(label: str, ok: bool | None, detail: str) -> None:
        mark = "not measured" if ok is None else ("met" if ok else "NOT met")
        lines.append(f"- {name}: {label}: **{mark}** ({detail})")

    train = train_case().name
    label = (
        f"the paper's training case no worse than {paper_name(goals.train_reference)} (SoC <= "
        f"{goals.train_soc:g}, complete >= {goals.train_complete:g}, success >= "
        f"{goals.train_success:g})"
    )
    r = summary.get((policy, train))
    if r is None:
        check(label, None, "no evaluation")
    else:
        ok = (
            at_most(r["soc"], goals.train_soc)
            and at_least(r["complete_rate"], goals.train_complete)
            and at_least(r["success_rate"], goals.train_success)
        )
        detail = (
            f"SoC {r['soc']:.1f}, complete {r['complete_rate']:.3f}, success "
            f"{r['success_rate']:.2f} over {r['episodes']} episodes"
        )
        ref = summary.get((goals.train_reference, train))
        if ref is not None and goals.train_reference != policy:
            detail += (
                f"; {paper_name(goals.train_reference)} SoC {ref['soc']:.1f}, complete "
                f"{ref['complete_rate']:.3f}, success {ref['success_rate']:.2f}"
            )
        check(label, ok, detail)

    maps = sorted(
        c
        for (p, c), row in summary.items()
        if p == policy and row.get("map_file") and map_stem(row["map_file"]) in goals.maps
    )
    _cases_goal(
        check,
        f"complete >= {goals.maps_complete:g} on {' and '.join(goals.maps)} at every agent count "
        "evaluated",
        [(c, summary[(policy, c)]["complete_rate"]) for c in maps],
        lambda v: at_least(v, goals.maps_complete),
        "{:.3f}".format,
        min,
    )

    def complete(case: str) -> float | None:
        row = summary.get((policy, case))
        return None if row is None else row["complete_rate"]

    dense = [c.name for c in paper_cases() if c.density == goals.dense]
    _cases_goal(
        check,
        f"complete >= {goals.dense_complete:g} on every density-{goals.dense:g} case of the 27",
        [(c, complete(c)) for c in dense],
        lambda v: at_least(v, goals.dense_complete),
        "{:.3f}".format,
        min,
    )

    def over_pibt(case: str) -> float | None:
        ours, ref = summary.get((policy, case)), summary.get(("pibt", case))
        if ours is None or ref is None or not ref["soc"]:
            return None
        return float(ours["soc"] / ref["soc"])

    sparse = [c.name for c in paper_cases() if c.density <= goals.sparse + SLACK]
    _cases_goal(
        check,
        f"SoC <= {goals.soc_over_pibt:g} x PIBT's on every density <= {goals.sparse:g} case of "
        "the 27",
        [(c, over_pibt(c)) for c in sparse],
        lambda v: at_most(v, goals.soc_over_pibt),
        "x{:.2f}".format,
        max,
    )
    return lines
