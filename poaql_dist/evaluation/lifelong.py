"""The jobs of `poaql experiment lifelong` (issue 22, env.tasks = lifelong): PIBT, greedy,
random and every checkpoint on the same instances and task streams.

The jobs, their files and their resumption are the crowd experiment's (`crowds.CrowdPlan`,
one file per (play, case) under ROOT/eval/), with `tasks = lifelong` put into every play's
env. The report written from them (docs/lifelong.md with its goal checks and throughput
curves, and its RESULTS.md section) is report/lifelong.py.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from poaql_dist.env.config import LIFELONG
from poaql_dist.evaluation import crowds
from poaql_dist.evaluation.crowds import Play

CASES_FILE = Path("configs/cases/lifelong.yaml")
REPORT = Path("docs/lifelong.md")
ARTIFACTS = Path("docs/results/lifelong")
"""Where the report (report/lifelong.py) goes by default, and its rows and curves."""
SHIELD = (("pibt_lead", True), ("pibt_swap", True))
"""The shield's rules every learned play and greedy get (docs/env.md, PIBT mode)."""


def plays(checkpoints: Sequence[tuple[str, str]], extra: Sequence[Play] = ()) -> list[Play]:
    """PIBT (its own moves; and its ranking under the shield with the swap), random, greedy
    under the shield, every checkpoint under the shield with both rules, then `extra`."""
    out = [
        Play("pibt", "bans"),
        Play("pibt", "pibt", None, (("pibt_swap", True),)),
        Play("random", "bans"),
        Play("greedy", "pibt", None, SHIELD),
    ]
    out += [Play(name, "pibt", path, SHIELD) for name, path in checkpoints]
    return list(dict.fromkeys([*out, *extra]))


def plan(**kw: Any) -> crowds.CrowdPlan:
    """A crowd plan for the lifelong cases: their defaults, tasks = lifelong."""
    kw.setdefault("root", Path("runs/lifelong-eval"))  # not runs/lifelong: the recipe's run
    kw.setdefault("report", REPORT)
    kw.setdefault("artifacts", ARTIFACTS)
    kw.setdefault("episodes", 10)
    return crowds.CrowdPlan(tasks=LIFELONG, **kw)
