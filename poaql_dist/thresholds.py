"""The one rule for "a measured figure meets a threshold", used by the quality target of a
training run (`QualityTarget.met`), the goal checks of RESULTS.md (report/goals.py) and
those of the crowd and lifelong reports (report/crowds.py, report/lifelong.py).

Means of per-episode rates carry float rounding: 3,960 of 4,000 tasks averages to
0.98999999999999988, which is the 0.99 of a goal. Thresholds are compared with this slack,
far below any difference one more episode or task makes."""

from __future__ import annotations

SLACK = 1e-9


def at_least(value: float, threshold: float) -> bool:
    return value >= threshold - SLACK


def at_most(value: float, threshold: float) -> bool:
    return value <= threshold + SLACK
