"""Figures: the paper's Fig. 4-style criteria comparison and a run's learning curves.

Matplotlib runs on the Agg backend, so plotting works on headless machines and inside Ray
workers; pyplot is imported inside the functions so that importing this module stays cheap.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

from poaql_dist import metric_names as mn
from poaql_dist.methods import POAQL

matplotlib.use("Agg")

CRITERIA = (
    ("soc", "sum of costs"),
    ("complete_rate", "complete rate"),
    ("success_rate", "success rate"),
)
LEARNING_METRICS = (
    mn.LOSS,
    mn.LOSS_EGO,
    mn.LOSS_ALT,
    mn.EPSILON,
    mn.EVAL_COMPLETE_RATE,
    mn.EVAL_SUCCESS_RATE,
    mn.EVAL_SOC,
    mn.EVAL_THROUGHPUT,  # lifelong runs only (null in one-shot ones, so skipped there)
    mn.WALL_S,
)
_PAPER_METHOD = POAQL.paper_label  # the paper's method drawn as markers beside our bars


def _group(row: dict[str, Any]) -> str:
    """Panel column of a case: its map size, or its map file for MovingAI cases."""
    path = row.get("scen_file") or row.get("map_file")
    return Path(path).stem if path else f"{row['height']}x{row['width']}"


def _tick(row: dict[str, Any]) -> str:
    if row.get("scen_file") or row.get("map_file"):
        return f"n{row['agents']}"
    return f"d{row['density']:g}\nn{row['agents']}"


def plot_criteria(summary_rows: list[dict[str, Any]], out_png: str | Path) -> Path:
    """A grid of criteria (rows) x map sizes (columns); each panel has grouped bars per case,
    one bar per policy, and the paper's POAQL figure as a marker where the paper reports it.
    """
    import matplotlib.pyplot as plt

    from poaql_dist.evaluation.cases import paper_figures_for

    if not summary_rows:
        raise ValueError("plot_criteria: no summary rows")
    policies = list(dict.fromkeys(r["policy"] for r in summary_rows))
    groups: dict[str, list[str]] = {}
    rows_by: dict[tuple[str, str], dict[str, Any]] = {}
    for r in summary_rows:
        cases = groups.setdefault(_group(r), [])
        if r["case"] not in cases:
            cases.append(r["case"])
        rows_by[(r["policy"], r["case"])] = r
    ncols = len(groups)
    widest = max(len(c) for c in groups.values())
    fig, axes = plt.subplots(
        len(CRITERIA),
        ncols,
        figsize=(max(4.0, 0.6 * widest * max(len(policies), 2) ** 0.5) * ncols, 8.0),
        squeeze=False,
    )
    width = 0.8 / len(policies)
    for col, (group, cases) in enumerate(groups.items()):
        first = {c: next(r for r in summary_rows if r["case"] == c) for c in cases}
        for row_i, (key, label) in enumerate(CRITERIA):
            ax = axes[row_i][col]
            for p_i, policy in enumerate(policies):
                xs = [x + (p_i - (len(policies) - 1) / 2) * width for x in range(len(cases))]
                ys = [rows_by.get((policy, c), {}).get(key, math.nan) for c in cases]
                ax.bar(xs, ys, width, label=policy)
            paper_i = {"soc": 0, "complete_rate": 1, "success_rate": 2}[key]
            for x, c in enumerate(cases):
                fig_vals = paper_figures_for(first[c]).get(_PAPER_METHOD)
                if fig_vals is not None:
                    ax.plot([x], [fig_vals[paper_i]], "k*", ms=10, label=f"paper {_PAPER_METHOD}")
            ax.set_xticks(range(len(cases)), [_tick(first[c]) for c in cases], fontsize=7)
            if key != "soc":
                ax.set_ylim(0, 1.05)
            if col == 0:
                ax.set_ylabel(label)
            if row_i == 0:
                ax.set_title(group)
            ax.grid(axis="y", alpha=0.3)
    handles: dict[str, Any] = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    # Wrap the legend so it fits a narrow (single-case) figure instead of being clipped.
    per_row = max(1, min(len(handles), int(fig.get_figwidth() // 1.3)))
    rows = -(-len(handles) // per_row)
    fig.legend(handles.values(), handles.keys(), loc="upper center", ncol=per_row, fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.035 * rows - 0.02))
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def plot_criterion_grid(summary_rows: list[dict[str, Any]], key: str, out_png: str | Path) -> Path:
    """The paper's Fig. 4 layout for one criterion: map size (rows) x density (columns), the
    agents-per-width ratio on the x axis, one line per policy; the paper's POAQL figure as a
    star where it reports the case. Rows that are not one of the 27 paper cases are ignored.
    """
    import matplotlib.pyplot as plt

    from poaql_dist.evaluation.cases import (
        PAPER_AGENT_RATIOS,
        PAPER_DENSITIES,
        PAPER_SIZES,
        paper_figures_for,
    )

    label = dict(CRITERIA)[key]
    rows = [
        r
        for r in summary_rows
        if not (r.get("map_file") or r.get("scen_file")) and r["height"] == r["width"]
    ]
    if not rows:
        raise ValueError("plot_criterion_grid: no summary rows of square random-map cases")
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    fig, axes = plt.subplots(len(PAPER_SIZES), len(PAPER_DENSITIES), figsize=(11, 9), squeeze=False)
    paper_i = {"soc": 0, "complete_rate": 1, "success_rate": 2}[key]
    for i, size in enumerate(PAPER_SIZES):
        for j, density in enumerate(PAPER_DENSITIES):
            ax = axes[i][j]
            cell = [r for r in rows if r["height"] == size and math.isclose(r["density"], density)]
            for policy in policies:
                pts = sorted((r["agents"] / size, r[key]) for r in cell if r["policy"] == policy)
                if pts:
                    ax.plot(*zip(*pts, strict=True), "o-", label=policy)
            for r in {r["case"]: r for r in cell}.values():  # each case once
                fig_vals = paper_figures_for(r).get(_PAPER_METHOD)
                if fig_vals is not None:
                    ax.plot(
                        [r["agents"] / size], [fig_vals[paper_i]], "k*", ms=11,
                        label=f"paper {_PAPER_METHOD}",
                    )  # fmt: skip
            ax.set_xticks(PAPER_AGENT_RATIOS)
            ax.set_title(f"{size}x{size}, density {density:g}", fontsize=9)
            if key == "soc":
                ax.set_yscale("log")
            else:
                ax.set_ylim(-0.02, 1.05)
            if i == len(PAPER_SIZES) - 1:
                ax.set_xlabel("agents / map width")
            if j == 0:
                ax.set_ylabel(label)
            ax.grid(alpha=0.3)
    handles: dict[str, Any] = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.legend(handles.values(), handles.keys(), loc="upper center", ncol=len(handles))
    fig.suptitle(f"{label} on the 27 cases", y=0.955)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def plot_learning_curves(metrics_parquet: str | Path, out_png: str | Path) -> Path:
    """One panel per metric of a run's metrics.parquet against env steps.

    Columns that are missing are skipped, and so are each column's NaN/null rows: eval
    metrics are logged only every few updates, so they are sparse beside the losses.
    """
    import matplotlib.pyplot as plt
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(metrics_parquet)
    if mn.ENV_STEPS not in table.column_names:
        raise ValueError(f"{metrics_parquet}: no {mn.ENV_STEPS!r} column")

    def column(name: str) -> np.ndarray:
        # Casting first turns nulls into NaN, whatever the column's stored type.
        return np.asarray(table.column(name).cast(pa.float64()).to_numpy(zero_copy_only=False))

    steps = column(mn.ENV_STEPS)
    series = []
    for name in LEARNING_METRICS:
        if name not in table.column_names:
            continue
        ys = column(name)
        keep = ~np.isnan(ys) & ~np.isnan(steps)
        if keep.any():
            series.append((name, steps[keep], ys[keep]))
    if not series:
        raise ValueError(
            f"{metrics_parquet}: none of the metric columns {', '.join(LEARNING_METRICS)} "
            "has a value"
        )
    ncols = min(3, len(series))
    nrows = math.ceil(len(series) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.5 * ncols, 3.0 * nrows), squeeze=False)
    for ax, (name, xs, ys) in zip(axes.flat, series, strict=False):
        ax.plot(xs, ys, marker="." if len(xs) < 50 else None, lw=1)
        ax.set_title(name)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(series) :]:
        ax.set_visible(False)
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
